"""Pure functions between 2x3 matrices and motion parameters.

Conventions, stated once:

* Coordinates are *centred*: the origin is the image centre, x right, y down,
  so an angle or scale change turns about the middle of the picture and does
  not leak into dx/dy.
* A *motion* ``(dx_px, dy_px, da_rad, ds_log)`` maps points of frame t-1 to
  where they appear in frame t. ``ds_log`` is the natural log of the scale
  change, so motions add along a path and 0 means "no zoom".
* The *path* (pose) of frame t is the running sum of motions up to t; the
  *correction* for frame t is ``smoothed_path - raw_path``, i.e. the motion
  that moves frame t's content to where the smooth camera would have put it.
"""

from __future__ import annotations

import math

import numpy as np

#: Parameter order used in every array of poses/motions: x, y, angle, log-scale.
PARAMS = ("x_px", "y_px", "angle_rad", "log_scale")


def params_to_matrix(p: np.ndarray) -> np.ndarray:
    """Similarity ``[dx, dy, da, ds]`` -> 2x3 matrix in centred coordinates."""
    dx, dy, da, ds = (float(v) for v in p[:4])
    s = math.exp(ds)
    c, n = s * math.cos(da), s * math.sin(da)
    return np.array([[c, -n, dx], [n, c, dy]], dtype=np.float64)


def matrix_to_params(m: np.ndarray) -> np.ndarray:
    """2x3 matrix (centred coordinates) -> ``[dx, dy, da, ds]``.

    For an affine matrix the rotation and scale are taken from its first
    column's similarity part; shear is dropped (see :func:`shear`).
    """
    a, b = m[0, 0], m[1, 0]
    return np.array([m[0, 2], m[1, 2], math.atan2(b, a), math.log(max(math.hypot(a, b), 1e-9))])


def shear(m: np.ndarray) -> float:
    """How far a 2x3 matrix is from a similarity (0 for a similarity)."""
    a, b, c, d = m[0, 0], m[1, 0], m[0, 1], m[1, 1]
    s = max(math.hypot(a, b), 1e-9)
    return float(math.hypot(a - d, b + c) / s)


def to_h(m: np.ndarray) -> np.ndarray:
    """2x3 -> 3x3 homogeneous."""
    return np.vstack([m, [0.0, 0.0, 1.0]])


def translation(tx: float, ty: float) -> np.ndarray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def frame_warp(correction: np.ndarray, zoom: float, size: tuple[int, int]) -> np.ndarray:
    """Pixel-coordinate 2x3 matrix that applies ``correction`` then zooms about the centre.

    ``correction`` is ``[dx, dy, da, ds]`` in full-resolution pixels (centred);
    ``size`` is ``(width, height)`` of both source and output.
    """
    w, h = size
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    corr = to_h(params_to_matrix(correction))
    z = np.diag([zoom, zoom, 1.0])
    full = translation(cx, cy) @ z @ corr @ translation(-cx, -cy)
    return full[:2]


def window_inside(warp: np.ndarray, size: tuple[int, int], margin_px: float = 0.0) -> bool:
    """True when every output pixel of ``warp`` samples inside the source frame."""
    w, h = size
    inv = np.linalg.inv(to_h(warp))
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], dtype=np.float64).T
    src = inv @ corners
    x, y = src[0], src[1]
    return bool(
        (x >= -margin_px).all() and (x <= w - 1 + margin_px).all()
        and (y >= -margin_px).all() and (y <= h - 1 + margin_px).all()
    )


def limit_correction(correction: np.ndarray, zoom: float, size: tuple[int, int],
                     steps: int = 14) -> tuple[np.ndarray, float]:
    """Scale ``correction`` down until the zoomed crop window stays inside the frame.

    Returns the limited correction and the factor applied (1.0 = untouched).
    With ``zoom <= 1`` there is no budget and the correction is returned as is
    (the border policy fills what is uncovered).
    """
    if zoom <= 1.0 or _inside_many(correction, (1.0,), zoom, size)[0]:
        return correction, 1.0
    lo = _largest_inside(correction, zoom, size, 1.0, steps)
    return correction * lo, lo


def _inside_many(correction: np.ndarray, alphas: np.ndarray, zoom: float, size: tuple[int, int]) -> np.ndarray:
    """For each ``alpha``: does ``alpha * correction``, zoomed, sample only inside the frame?

    :func:`window_inside` of :func:`frame_warp` for many scalings at once, in closed
    form: an output corner ``q`` samples ``c + e^-ds R(-da) ((q - c) / zoom - t)``.
    """
    w, h = size
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    dx, dy, da, ds = (float(v) for v in correction[:4])
    a = np.asarray(alphas, np.float64)[:, None]
    ux = (np.array([0.0, w - 1, 0.0, w - 1]) - cx) / zoom - a * dx
    uy = (np.array([0.0, 0.0, h - 1, h - 1]) - cy) / zoom - a * dy
    s = np.exp(-a * ds)
    c, n = s * np.cos(-a * da), s * np.sin(-a * da)
    x, y = c * ux - n * uy + cx, n * ux + c * uy + cy
    return ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).all(axis=1)


def _leading(ok: np.ndarray) -> int:
    """How many of ``ok`` are true before the first false."""
    return len(ok) if ok.all() else int(np.argmin(ok))


def _largest_inside(correction: np.ndarray, zoom: float, size: tuple[int, int], hi: float, steps: int) -> float:
    """Largest ``alpha`` in ``[0, hi]`` (to ``hi / 2**steps``) keeping ``alpha * correction`` inside.

    0 is always feasible: no correction with ``zoom >= 1`` samples inside the frame. Two
    vectorised passes over a coarse and a fine grid (``2**steps`` points in all) find what
    a bisection of ``steps`` steps would, for a tenth of its cost: this runs every frame.
    """
    n1 = 2 ** (steps // 2)
    n2 = 2 ** (steps - steps // 2)
    k = _leading(_inside_many(correction, hi * np.arange(1, n1 + 1) / n1, zoom, size))
    lo = hi * k / n1
    if k == n1:
        return lo
    fine = lo + hi / n1 * np.arange(1, n2 + 1) / n2
    return lo + hi / n1 * _leading(_inside_many(correction, fine, zoom, size)) / n2


def budget_usage(correction: np.ndarray, zoom: float, size: tuple[int, int], steps: int = 12) -> float:
    """Share of the crop budget a correction uses: 0 = none, 1 = at the edge, > 1 = beyond.

    Found as ``1 / alpha`` for the largest ``alpha`` in ``(0, 4]`` that keeps
    ``alpha * correction`` inside the frame.
    """
    if zoom <= 1.0:
        return 0.0
    if not np.any(correction):
        return 0.0
    if _inside_many(correction, (4.0,), zoom, size)[0]:
        return 0.25
    return 1.0 / max(_largest_inside(correction, zoom, size, 4.0, steps), 1e-6)
