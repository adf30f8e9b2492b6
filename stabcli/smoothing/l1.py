"""``l1``: the offline optimal camera path of Grundmann, Kwatra & Essa (CVPR 2011).

The smooth path ``p`` minimises ``w1 |D p|_1 + w2 |D^2 p|_1 + w3 |D^3 p|_1``
(first, second and third differences, every axis in pixels of apparent
motion) subject to the crop window staying inside every frame. An L1 norm,
unlike the L2 of a Gaussian or Kalman smoother, is minimised by paths whose
derivatives are exactly zero almost everywhere: the camera holds still,
pans at constant speed, or eases between the two, which is what a camera
operator on a tripod or a dolly would do. The hard crop constraint means no
frame ever needs its correction cut back.

The problem is a linear program, solved with scipy's HiGHS. Long clips are
solved in overlapping windows: each window starts from the last frames of
the previous one (held fixed, so the path and its first two derivatives are
continuous), and keeps only the frames before the overlap, so time and
memory grow linearly with the length.

The crop constraint is linearised in the angle and the scale (a few
hundredths of a radian at most); the warp's exact check
(:func:`stabcli.geometry.limit_correction`) catches the remainder.
"""

from __future__ import annotations

import numpy as np

from ..config import SmoothingConfig
from .base import WHOLE_STREAM, Smoothed, Stream, register

#: Weights of the first, second and third difference. Grundmann et al. use
#: (10, 1, 100): stillness first. Acceleration weighted 10x more and speed
#: 10x less keeps the moves as gentle but lets a walk or a pan flow instead of
#: stopping and starting: the output's stability score rose on each of seven
#: shared real clips (first 300 frames; median 0.70 -> 0.73).
WEIGHTS = (1.0, 10.0, 100.0)
#: Cost per pixel of correction per frame: tiny beside the weights above, it
#: only picks, among equally smooth paths, the one nearest the camera's own
#: ("return to centre": a correction is not held for nothing).
CENTRE_WEIGHT = 1e-3
#: Window and overlap of the windowed solve, in frames.
WINDOW = 360
OVERLAP = 60
#: Frames of the previous window held fixed at the start of the next one:
#: three pin the position and the first two differences.
HEAD = 3
#: Kept free of the linearised constraint for its second-order terms (rotation,
#: scale): 1 % of each half side, but never more than a tenth of the crop's margin,
#: so that a small crop keeps most of its budget (and a zero correction stays feasible).
SAFETY = 0.01
SAFETY_OF_MARGIN = 0.1
#: Largest angle (rad) and log-scale correction. The linearised crop
#: constraint would otherwise buy translation with zoom (a zoomed-in frame
#: "fits" whatever its offset); these also keep its error inside ``SAFETY``.
MAX_CORRECTION = np.array([np.inf, np.inf, 0.1, 0.01])


def crop_constraints(size: tuple[int, int], zoom: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``A`` and bounds ``b`` with ``A @ [dx, dy, da, |ds|] <= b`` keeping the crop inside the frame.

    ``[dx, dy, da, ds]`` is a correction (centred pixels, radians, log
    scale). The crop window's corners ``q`` (output corners divided by the
    zoom) sample the source at about ``q - d - da J q - ds q`` (``J`` the
    90 degree rotation); that must lie within the frame's half sides. The
    scale term is counted against the budget whatever its sign: a zoom-in
    would otherwise "fit" any offset by magnifying the picture, which is
    extra cropping, not stabilization.
    """
    w, h = size
    hw, hh = (w - 1) / 2.0, (h - 1) / 2.0
    reserve = min(SAFETY, SAFETY_OF_MARGIN * (1 - 1 / zoom))
    mx, my = hw * (1 - reserve), hh * (1 - reserve)
    rows, bounds = [], []
    for qx0, qy0 in ((-hw, -hh), (hw, -hh), (-hw, hh), (hw, hh)):
        qx, qy = qx0 / zoom, qy0 / zoom
        # source x = qx - dx + da qy - ds qx ; source y = qy - dy - da qx - ds qy
        ax = np.array([-1.0, 0.0, qy, 0.0])
        ay = np.array([0.0, -1.0, -qx, 0.0])
        rows += [ax, -ax, ay, -ay]
        for r, q in ((rows[-4], qx), (rows[-3], qx), (rows[-2], qy), (rows[-1], qy)):
            r[3] = abs(q)
        bounds += [mx - qx, mx + qx, my - qy, my + qy]
    return np.array(rows), np.array(bounds)


def _diff_matrix(n: int, order: int):
    from scipy import sparse

    d = sparse.eye(n, format="csr")
    for _ in range(order):
        d = (d[1:] - d[:-1]).tocsr()
    return d


def solve_window(raw: np.ndarray, stream: Stream, head: np.ndarray | None = None,
                 weights: tuple[float, float, float] = WEIGHTS) -> np.ndarray:
    """The L1-optimal path over one window of raw poses (``n x 4``).

    ``head`` (``k x 4``) pins the first ``k`` frames of the solution (the
    end of the previous window). Returns ``n x 4``.
    """
    from scipy import sparse
    from scipy.optimize import linprog

    n = len(raw)
    if n < 4:
        return raw.copy() if head is None else np.vstack([head, raw[len(head):]])[:n]
    axes = 4
    scale = stream.axis_px  # unknowns in pixels: one weight means the same on every axis
    raw_px = raw * scale
    npv = n * axes  # path unknowns, frame-major: p[t * 4 + a]
    blocks, costs, sizes = [], [], []
    for order, w in zip((1, 2, 3), weights):
        d = sparse.kron(_diff_matrix(n, order), sparse.eye(axes), format="csr")
        blocks.append(d)
        sizes.append(d.shape[0])
        costs.append(np.full(d.shape[0], w))
    nslack = sum(sizes)
    nvar = 2 * npv + nslack  # path, |correction| per frame and axis, difference slacks
    c = np.concatenate([np.zeros(npv), np.full(npv, CENTRE_WEIGHT)] + costs)
    eye_p = sparse.eye(npv, nvar, format="csr")
    eye_f = sparse.eye(npv, nvar, k=npv, format="csr")
    # |D p| <= e  as  D p - e <= 0  and  -D p - e <= 0
    rows = []
    off = 2 * npv
    for d, m in zip(blocks, sizes):
        sel = sparse.csr_matrix((np.ones(m), (np.arange(m), off + np.arange(m))), shape=(m, nvar))
        dp = sparse.hstack([d, sparse.csr_matrix((m, nvar - npv))])
        rows += [dp - sel, -dp - sel]
        off += m
    b = [np.zeros(2 * nslack)]
    # |p - raw| <= f:  p - f <= raw  and  -p - f <= -raw
    rows += [eye_p - eye_f, -eye_p - eye_f]
    b += [raw_px.ravel(), -raw_px.ravel()]
    # Crop window: A [corr_x, corr_y, corr_a, |corr_s|] <= bounds (|corr_s| from f), in pixel units.
    a, bounds = crop_constraints(stream.size, stream.zoom)
    a_px = a / scale  # the rows take corrections in native units
    a_p, a_f = a_px.copy(), np.zeros_like(a_px)
    a_p[:, 3], a_f[:, 3] = 0.0, a_px[:, 3]
    crop_p = sparse.kron(sparse.eye(n), sparse.csr_matrix(a_p), format="csr")
    crop_f = sparse.kron(sparse.eye(n), sparse.csr_matrix(a_f), format="csr")
    rows.append(sparse.hstack([crop_p, crop_f, sparse.csr_matrix((crop_p.shape[0], nslack))]))
    b.append(np.tile(bounds, n) + crop_p @ raw_px.ravel())
    a_ub = sparse.vstack(rows, format="csr")
    b_ub = np.concatenate(b)
    lo = np.full(nvar, -np.inf)
    hi = np.full(nvar, np.inf)
    lo[npv:] = 0.0
    lo[:npv] = (raw_px - MAX_CORRECTION * scale).ravel()
    hi[:npv] = (raw_px + MAX_CORRECTION * scale).ravel()
    if head is not None and len(head):
        k = min(len(head), n)
        lo[:k * axes] = hi[:k * axes] = (head[:k] * scale).ravel()
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=np.column_stack([lo, hi]), method="highs")
    if res.status != 0 or res.x is None:
        # Cannot happen for a consistent problem (the raw path itself is feasible);
        # a numerical failure falls back to no correction rather than a wrong one.
        out = raw.copy()
        if head is not None:
            out[:len(head)] = head[:n]
        return out
    return res.x[:npv].reshape(n, axes) / scale


def solve_path(raw: np.ndarray, stream: Stream, window: int = WINDOW, overlap: int = OVERLAP) -> np.ndarray:
    """L1-optimal path for one shot of any length, in overlapping windows."""
    n = len(raw)
    out = np.empty_like(raw, dtype=float)
    start, head = 0, None
    while True:
        end = min(n, start + window)
        sol = solve_window(raw[start:end], stream, head)
        if end == n:
            out[start:] = sol
            return out
        keep = end - overlap
        out[start:keep] = sol[:keep - start]
        head = out[keep - HEAD:keep].copy()
        start = keep - HEAD


class L1Smoother:
    """Collects the raw path; at ``flush`` solves it shot by shot and returns every frame."""

    lag_frames = WHOLE_STREAM

    def __init__(self, stream: Stream):
        self.stream = stream
        self._raw: list[np.ndarray] = []
        self._cuts: list[int] = []  # index of the first frame of every shot after the first

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        self._raw.append(np.asarray(raw, float).copy())
        return []

    def reset(self, raw: np.ndarray) -> None:
        self._cuts.append(len(self._raw))

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        pass

    def flush(self) -> list[Smoothed]:
        if not self._raw:
            return []
        raw = np.array(self._raw)
        edges = [0] + sorted(set(c for c in self._cuts if 0 < c < len(raw))) + [len(raw)]
        path = np.vstack([solve_path(raw[a:b], self.stream) for a, b in zip(edges[:-1], edges[1:])])
        self._raw.clear()
        return [Smoothed(i, p) for i, p in enumerate(path)]


@register("l1", "offline L1-optimal path (Grundmann et al. 2011) with the crop as a hard constraint; two passes",
          offline=True)
def _l1(cfg: SmoothingConfig, stream: Stream) -> L1Smoother:
    if stream.zoom <= 1.0:
        # Without a crop window nothing ties the path to the camera: a constant would be "optimal".
        raise ValueError("the l1 smoother needs a crop budget: --crop above 0, or --crop auto")
    return L1Smoother(stream)
