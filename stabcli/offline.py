"""Two passes over a file: motion first, then the pictures.

vid.stab's split between detection and transformation: the first pass
reads the whole clip once and keeps only the motion of each frame (a few
numbers a frame, never a picture; :mod:`stabcli.motionfile` saves it, which
is what ``stabcli detect`` writes), the camera path is then planned with the
whole clip in view, and the second pass warps each frame as it is decoded
again (:class:`PlannedStabilizer`). This is what the offline modes need:

* the ``l1`` smoother, whose optimal path depends on every frame;
* the automatic crop (``--crop auto``): the zoom is chosen once for the clip
  (:mod:`stabcli.render.zoom_plan`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from . import motionfile
from .config import StabilizerConfig
from .errors import SettingError, StabError
from .frames import FrameClock, Output, PlanMismatch, StabilizerBase, frame_record
from .geometry import limit_correction
from .modes import one_pass_smoothers
from .motion import MotionEstimate, MotionEstimator, analysis_gray
from .motionfile import MotionPass
from .render import Renderer
from .render.zoom_plan import plan_zoom
from .smoothing import Smoother, is_offline, make_smoother
from .trace import FrameRecord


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
        return motionfile.frame_matches(self.times, index, time_s)


def detect_motion(frames: Iterable[tuple[np.ndarray, float | None]], config: StabilizerConfig, fps: float,
                  progress: Callable[[int], None] | None = None) -> MotionPass:
    """Pass 1 over ``(image, time_s)`` pairs (BGR or gray; time ``None`` = from ``fps``).

    The same clock and estimator as the one-pass :class:`~stabcli.pipeline.Stabilizer`,
    so a frame's motion is the same number whichever mode measured it.
    """
    clock = FrameClock(fps)
    estimator = MotionEstimator(config.features, config.motion)
    estimates, dts, times = [], [], []
    try:
        for image, t in frames:
            _, luma, _, _, dt = clock.accept(image, t, None)
            estimates.append(estimator.estimate(*analysis_gray(luma, config.features.analysis_width)))
            dts.append(dt)
            times.append(t)
            if progress:
                progress(len(estimates))
    except KeyboardInterrupt as stop:
        # What was measured goes with the stop (``stop.motion``): `stabcli detect` keeps it.
        n = min(len(estimates), len(dts), len(times))  # the stop may fall between two appends
        stop.motion = MotionPass(fps, clock.size or (0, 0), estimates[:n], dts[:n], times[:n])
        raise
    return MotionPass(fps, clock.size or (0, 0), estimates, dts, times)


def detect_file(input_spec: str, config: StabilizerConfig | None = None, source_opts=None,
                max_frames: int | None = None, progress: Callable[[int], None] | None = None) -> MotionPass:
    """The first pass on its own: the motion into every frame of ``input_spec`` (``stabcli detect``).

    Only the luma is decoded, and only each frame's motion is kept (a few
    numbers a frame, never a picture). :mod:`stabcli.motionfile` writes it.
    """
    from itertools import islice

    from .io.sources import SourceOptions, open_source

    config = config or StabilizerConfig()
    src = open_source(input_spec, replace(source_opts or SourceOptions(), copy_audio=False, picture="gray"))
    try:
        frames = ((f.image, f.time_s) for f in src)
        if max_frames is not None:
            frames = islice(frames, max_frames)
        return detect_motion(frames, config, src.info.fps, progress)
    finally:
        src.close()


def smooth_path(smoother: Smoother, motion: MotionPass) -> np.ndarray:
    """The smoother's path for every frame of ``motion`` (``n x 4``), restarted at each scene cut."""
    raw = motion.raw
    out = []
    for i, (est, dt) in enumerate(zip(motion.estimates, motion.dts)):
        if est.scene_cut and i:
            smoother.reset(raw[i - 1])
        out += smoother.push(raw[i], dt)
    out += smoother.flush()
    return np.array([s.path for s in out]).reshape(len(motion), 4)


def plan_path(motion: MotionPass, config: StabilizerConfig) -> Plan:
    """Smooth the whole raw path, choose the zoom, and ease off what still does not fit."""
    raw = motion.raw
    # The automatic crop is chosen from the correction the smoother wants: a planner, which plans
    # inside the crop it is given, is given none, so that it says what it would need.
    zoom = 1.0 if config.render.auto_crop and not is_offline(config.smoothing.method) else config.render.zoom
    smoother = make_smoother(config.smoothing, motion.fps, motion.size, zoom)
    wanted = smooth_path(smoother, motion) - raw
    zp = plan_zoom(wanted, motion.size, config.render, motion.fps)
    path = raw + zp.factor[:, None] * wanted
    return Plan(motion.estimates, raw, path, zp.factor, zp.zoom, zp.needed, list(motion.times), zp.wanted)


def first_pass(input_spec: str, info, config: StabilizerConfig, source_opts, live: bool, max_frames: int | None,
               progress: Callable[[int], None] | None = None, motion_file: str | None = None) -> Plan:
    """The plan of an offline run: the motion of the whole file (measured now, or read from ``motion_file``)."""
    mode = f"the {config.smoothing.method} smoother" if is_offline(config.smoothing.method) else "--crop auto"
    try:  # a bad setting (l1 without a crop) fails now, not after a pass over the whole file
        make_smoother(config.smoothing, info.fps, (info.width, info.height), config.render.zoom)
    except ValueError as e:
        raise StabError(str(e)) from None
    if motion_file is not None:  # the first pass was run before (stabcli detect): the input is read once
        return plan_path(motionfile.read_motion(motion_file, config, info, max_frames), config)
    if live or input_spec == "-" or not os.path.isfile(input_spec):
        raise SettingError(f"{info.name or input_spec}: {mode} reads the input twice; give it a file "
                           f"(not a pipe, camera or stream), a --motion-file from `stabcli detect`, or use a "
                           f"one-pass smoother ({', '.join(one_pass_smoothers())})")
    motion = detect_file(input_spec, config, source_opts, max_frames, progress)
    # Through the motion file's own format, so this run and `stabcli detect` + --motion-file
    # plan from the very same numbers.
    motion, _ = motionfile.loads(motionfile.dumps(motion, config, info.name or input_spec))
    return plan_path(motion, config)


class PlannedStabilizer(StabilizerBase):
    """Pass 2: every frame's path and the zoom come from a :class:`Plan`; each frame is only warped.

    Same interface as :class:`~stabcli.pipeline.Stabilizer` (``process``,
    ``push``, ``push_tagged``, ``flush``), no look-ahead. A frame that is not
    the one the plan has at its place (another timestamp, or past the plan's
    end) raises :class:`PlanMismatch`: it would get another frame's correction.
    """

    def __init__(self, plan: Plan, config: StabilizerConfig | None = None, fps: float = 30.0,
                 on_frame: Callable[[FrameRecord], None] | None = None,
                 on_output: Callable[[FrameRecord, np.ndarray, np.ndarray], None] | None = None):
        super().__init__(config or StabilizerConfig(), fps, on_frame, on_output)
        self.plan = plan
        self._renderer: Renderer | None = None

    def push_tagged(self, frame, time_s: float | None = None, luma: np.ndarray | None = None,
                    tag=None) -> list[Output]:
        idx = self.clock.count
        if not self.plan.matches(idx, time_s):
            raise PlanMismatch(f"frame {idx} is not the frame the first pass saw there (the plan covers "
                               f"{len(self.plan)} frames)", len(self.plan), idx >= len(self.plan))
        got = self.clock.check(frame, time_s, luma)  # a refused frame changes nothing
        frame, idx, time_s = got.frame, got.index, got.time_s
        if self._renderer is None:
            self._renderer = Renderer(self.config.render, got.size)
        plan = self.plan
        est, raw, path = plan.estimates[idx], plan.raw[idx], plan.path[idx]
        # The plan was limited to its zoom with the whole clip in view; only the exact
        # geometry check is left (the plan's is linearised).
        corr, factor = limit_correction(path - raw, plan.zoom, got.size)
        out = self._renderer.warp(frame, corr, zoom=plan.zoom)
        self.clock.commit(got)
        rec = frame_record(idx, time_s, est, raw, path, corr, factor * plan.factor[idx], plan.zoom)
        return [self._deliver(rec, frame, out, tag)]


def stabilize_two_pass(read: Callable[[], Iterable[np.ndarray]], config: StabilizerConfig | None = None,
                       fps: float = 30.0, on_frame=None) -> Iterator[np.ndarray]:
    """Library form of an offline run: ``read()`` must give the same frames twice.

    Examples
    --------
    >>> cfg = StabilizerConfig().with_(smoothing=SmoothingConfig(method="l1"))   # doctest: +SKIP
    >>> steady = list(stabilize_two_pass(lambda: read_frames("clip.mp4"), cfg, fps=30))
    """
    config = config or StabilizerConfig()
    plan = plan_path(detect_motion(((f, None) for f in read()), config, fps), config)
    stab = PlannedStabilizer(plan, config, fps, on_frame=on_frame)
    for f in read():
        yield from stab.push(f)


__all__ = ["MotionPass", "Plan", "PlanMismatch", "PlannedStabilizer", "detect_motion", "detect_file",
           "first_pass", "plan_path", "smooth_path", "stabilize_two_pass"]
