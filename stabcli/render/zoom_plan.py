"""The offline zoom plan: one zoom for the whole clip, and the share of each correction it can keep.

The live counterpart is :mod:`stabcli.render.budget` (a limiter that reacts
frame by frame). With the whole clip's corrections in view, the plan picks
the zoom once (``--crop auto``: the smallest that holds 99 % of the frames in
full) and eases off what still does not fit, the kept share dipping smoothly
*before* the frame that needs it and recovering after, where a live run can
only react once the frame is there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import RenderConfig
from ..geometry import frame_warp, limit_correction, window_inside

#: Easing of the offline limiter: the kept share of a correction moves over this long.
EASE_S = 0.25
#: The automatic crop holds this share of the frames' corrections in full; the few
#: beyond it (a jolt, a bump) are eased off instead of setting the crop for the whole
#: clip. On the first 300 frames of 11 real clips l1's median crop went 0.907 -> 0.909
#: for a stability change of -0.001.
AUTO_CROP_QUANTILE = 0.99
#: The largest zoom --crop auto may be allowed (--max-zoom 2: a 50 % crop).
AUTO_ZOOM_MAX = 2.0


@dataclass(frozen=True)
class ZoomPlan:
    """The clip's zoom and, per frame, the share of the wanted correction that is kept."""

    zoom: float
    factor: np.ndarray  # n: share of each frame's correction kept (1 = all)
    #: zoom the whole clip would have needed with nothing eased off (>= ``zoom`` when eased)
    needed: float
    #: --crop auto held at its bound: the zoom (up to 2) that would have held 99 % of the frames
    #: (what --max-zoom would need); 0 when the bound was not reached
    wanted: float = 0.0


def zoom_needed(correction: np.ndarray, size: tuple[int, int], hi: float, steps: int = 16) -> float:
    """Smallest zoom in ``[1, hi]`` that keeps the crop of ``correction`` inside the frame (``hi`` if none does)."""
    def fits(z: float) -> bool:
        return window_inside(frame_warp(correction, z, size), size)

    if fits(1.0):
        return 1.0
    if not fits(hi):
        return hi
    lo = 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return hi


def ease_factors(need: np.ndarray, fps: float, ease_s: float = EASE_S) -> np.ndarray:
    """Per-frame kept share ``<= need`` everywhere, changing smoothly.

    A running minimum over ``+-k`` frames followed by a running mean over the
    same ``+-k``: every frame's mean window lies inside the minimum windows of
    its neighbours, so the result never exceeds ``need`` where it matters, and
    it ramps down over ``k`` frames before a dip instead of stepping.
    """
    need = np.asarray(need, float)
    n = len(need)
    if n == 0 or need.min() >= 1.0:
        return np.ones(n)
    k = max(1, round(ease_s * fps))
    pad = np.pad(need, k, mode="edge")
    eroded = np.array([pad[i:i + 2 * k + 1].min() for i in range(n)])  # min of need[i - k .. i + k]
    pad = np.pad(eroded, k, mode="edge")
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    eased = np.convolve(pad, kernel, mode="valid")
    return np.minimum(eased, need)


def plan_zoom(wanted: np.ndarray, size: tuple[int, int], render: RenderConfig, fps: float) -> ZoomPlan:
    """Choose the clip's zoom for the corrections ``wanted`` (``n x 4``) and ease off what does not fit it.

    The budget is the crop asked for; with ``--crop auto``, its upper bound.
    """
    n = len(wanted)
    budget = render.zoom
    per_frame = np.array([zoom_needed(c, size, budget) for c in wanted]) if n else np.ones(1)
    zoom = float(np.quantile(per_frame, AUTO_CROP_QUANTILE)) if render.auto_crop else render.zoom
    # Share of each frame's correction that fits the chosen zoom (1 for nearly every frame).
    # A frame whose own zoom is below the chosen one keeps all of its correction; only
    # the few beyond it need the (bisecting) limit.
    need = np.ones(n)
    for i in np.flatnonzero(per_frame[:n] >= zoom):  # ">=": zoom_needed says hi also when nothing fits
        need[i] = limit_correction(wanted[i], zoom, size)[1]
    wanted_zoom = 0.0
    if render.auto_crop and n and zoom >= budget - 1e-9 and budget < AUTO_ZOOM_MAX:
        # At its bound: what it would have chosen with room (computed for the frames at the bound only).
        beyond = per_frame.copy()
        for i in np.flatnonzero(per_frame >= budget):
            beyond[i] = zoom_needed(wanted[i], size, AUTO_ZOOM_MAX)
        wanted_zoom = float(np.quantile(beyond, AUTO_CROP_QUANTILE))
    return ZoomPlan(float(zoom), ease_factors(need, fps), float(per_frame.max()), wanted_zoom)
