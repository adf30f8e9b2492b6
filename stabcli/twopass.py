"""Two passes over a file: motion first, then the pictures.

vid.stab's split between detection and transformation: the first pass
reads the whole clip once and keeps only the motion of each frame (a few
numbers a frame, never a picture), the camera path is then planned with
the whole clip in view, and the second pass warps each frame as it is
decoded again. This is what the offline modes need:

* the ``l1`` smoother, whose optimal path depends on every frame;
* the automatic crop (``--crop auto``): the smallest zoom that holds the
  corrections of 99 % of the frames in full (the rest are eased off, so every
  frame stays border-free), known only once every correction is.

A correction that does not fit even the largest zoom allowed is eased off
with the whole clip in view: the share of it that is kept dips smoothly
*before* the frame that needs it and recovers after, where a live run can
only react once the frame is there.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from .config import StabilizerConfig
from .geometry import frame_warp, limit_correction, window_inside
from .motion import MotionEstimate
from .smoothing import is_offline, make_smoother

#: Easing of the offline limiter: the kept share of a correction moves over this long.
EASE_S = 0.25
#: The automatic crop holds this share of the frames' corrections in full; the few
#: beyond it (a jolt, a bump) are eased off instead of setting the crop for the whole
#: clip. On the first 300 frames of 11 real clips l1's median crop went 0.907 -> 0.909
#: for a stability change of -0.001.
AUTO_CROP_QUANTILE = 0.99
#: The largest zoom --crop auto may be allowed (--max-zoom 2: a 50 % crop).
AUTO_ZOOM_MAX = 2.0


@dataclass
class MotionPass:
    """Pass 1: the motion into every frame of a clip, and nothing else."""

    fps: float
    size: tuple[int, int]
    estimates: list[MotionEstimate]
    dts: list[float]
    times: list[float | None]  # each frame's timestamp (s) as pass 1 read it

    def __len__(self) -> int:
        return len(self.estimates)

    @property
    def raw(self) -> np.ndarray:
        """The raw camera path: the running sum of the motions (``n x 4``)."""
        if not self.estimates:
            return np.zeros((0, 4))
        return np.cumsum([e.params for e in self.estimates], axis=0)


@dataclass
class Plan:
    """Pass 2's instructions: for every frame its motion, raw and final path, and one zoom."""

    estimates: list[MotionEstimate]
    raw: np.ndarray  # n x 4
    path: np.ndarray  # n x 4: raw + factor * (smooth - raw)
    factor: np.ndarray  # n: share of the smoother's correction kept (1 = all)
    zoom: float
    #: zoom the whole clip would have needed with nothing eased off (>= ``zoom`` when eased)
    zoom_needed: float
    times: list[float | None]  # pass 1's timestamps, to check pass 2 reads the same frames
    #: --crop auto held at its bound: the zoom (up to 2) that would have held 99 % of the frames
    #: (what --max-zoom would need); 0 when the bound was not reached
    zoom_wanted: float = 0.0

    def __len__(self) -> int:
        return len(self.estimates)

    def matches(self, index: int, time_s: float | None) -> bool:
        """Is frame ``index`` of pass 2 (at ``time_s``) the frame pass 1 saw there?"""
        if index >= len(self.estimates):
            return False
        t = self.times[index]
        seen = t is not None and t == t
        now = time_s is not None and time_s == time_s
        return (not seen and not now) or (seen and now and abs(t - time_s) < 1e-6)


def needs_two_passes(config: StabilizerConfig) -> bool:
    """True for the offline modes: the ``l1`` smoother, or the automatic crop."""
    return config.render.auto_crop or is_offline(config.smoothing.method)


def detect_motion(frames: Iterable[tuple[np.ndarray, float | None]], config: StabilizerConfig, fps: float,
                  progress: Callable[[int], None] | None = None) -> MotionPass:
    """Pass 1 over ``(image, time_s)`` pairs (BGR or gray; time ``None`` = from ``fps``)."""
    from .pipeline import Stabilizer

    stab = Stabilizer(config, fps)
    estimates, dts, times = [], [], []
    for image, t in frames:
        est, dt = stab.analyze(image, t)
        estimates.append(est)
        dts.append(dt)
        times.append(t)
        if progress:
            progress(len(estimates))
    size = stab.frame_size or (0, 0)
    return MotionPass(fps, size, estimates, dts, times)


def stabilize_two_pass(read: Callable[[], Iterable[np.ndarray]], config: StabilizerConfig | None = None,
                       fps: float = 30.0, on_frame=None) -> Iterator[np.ndarray]:
    """Library form of an offline run: ``read()`` must give the same frames twice.

    Examples
    --------
    >>> cfg = StabilizerConfig().with_(smoothing=SmoothingConfig(method="l1"))   # doctest: +SKIP
    >>> steady = list(stabilize_two_pass(lambda: read_frames("clip.mp4"), cfg, fps=30))
    """
    from .pipeline import Stabilizer

    config = config or StabilizerConfig()
    plan = plan_path(detect_motion(((f, None) for f in read()), config, fps), config)
    stab = Stabilizer(config, fps, on_frame=on_frame, plan=plan)
    for f in read():
        yield from stab.push(f)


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


def plan_path(motion: MotionPass, config: StabilizerConfig) -> Plan:
    """Smooth the whole raw path, choose the zoom, and ease off what still does not fit."""
    n = len(motion)
    raw = motion.raw
    render = config.render
    # The budget: the crop asked for; with --crop auto, its upper bound.
    budget = render.zoom
    smoother = make_smoother(config.smoothing, motion.fps, motion.size, budget)
    out = []
    for i, (est, dt) in enumerate(zip(motion.estimates, motion.dts)):
        if est.scene_cut and i:
            smoother.reset(raw[i - 1])
        out += smoother.push(raw[i], dt)
    out += smoother.flush()
    smooth = np.array([s.path for s in out]).reshape(n, 4)
    wanted = smooth - raw
    per_frame = np.array([zoom_needed(c, motion.size, budget) for c in wanted]) if n else np.ones(1)
    needed = float(per_frame.max())
    zoom = float(np.quantile(per_frame, AUTO_CROP_QUANTILE)) if render.auto_crop else render.zoom
    # Share of each frame's correction that fits the chosen zoom (1 for nearly every frame).
    # A frame whose own zoom is below the chosen one keeps all of its correction; only
    # the few beyond it need the (bisecting) limit.
    need = np.ones(n)
    for i in np.flatnonzero(per_frame[:n] >= zoom):  # ">=": zoom_needed says hi also when nothing fits
        need[i] = limit_correction(wanted[i], zoom, motion.size)[1]
    factor = ease_factors(need, motion.fps)
    path = raw + factor[:, None] * wanted
    wanted_zoom = 0.0
    if render.auto_crop and n and zoom >= budget - 1e-9 and budget < AUTO_ZOOM_MAX:
        # At its bound: what it would have chosen with room (computed for the frames at the bound only).
        beyond = per_frame.copy()
        for i in np.flatnonzero(per_frame >= budget):
            beyond[i] = zoom_needed(wanted[i], motion.size, AUTO_ZOOM_MAX)
        wanted_zoom = float(np.quantile(beyond, AUTO_CROP_QUANTILE))
    return Plan(motion.estimates, raw, path, factor, float(zoom), float(needed), list(motion.times), wanted_zoom)
