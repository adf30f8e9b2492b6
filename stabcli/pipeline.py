"""The one-pass stabilizer: the one place that knows the order of the stages.

frame -> analysis picture -> motion estimate -> raw path -> smoother (with its
declared look-ahead) -> correction limited by the crop budget -> warp.

The planned second pass of the offline modes is another, smaller class
(:class:`stabcli.offline.PlannedStabilizer`): its path is already known, so
it has no estimator, smoother or limiter.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .config import StabilizerConfig
from .frames import Output, PlanMismatch, StabilizerBase, frame_record
from .modes import look_ahead
from .motion import MotionEstimate, MotionEstimator, analysis_gray
from .motionfile import MotionPass
from .render import Renderer
from .render.budget import BudgetLimiter
from .smoothing import Smoothed, is_offline, make_smoother
from .trace import FrameRecord


@dataclass
class _Held:
    """A frame inside the stabilizer, waiting for the smoother's answer."""

    index: int
    time_s: float
    frame: object
    estimate: MotionEstimate
    raw: np.ndarray
    tracks: tuple | None
    tag: object


class Stabilizer(StabilizerBase):
    """Frame-by-frame video stabilizer.

    Parameters
    ----------
    config : StabilizerConfig, optional
        All parameters; defaults stabilize a hand-held or vehicle feed live.
    fps : float
        Frame rate, used when :meth:`process` is not given timestamps.
    on_frame : callable, optional
        Called with a :class:`~stabcli.trace.FrameRecord` for each output frame
        (for dumps and plots); the stabilizer itself keeps only totals.
    record_tracks : bool
        Put the tracked points of each frame in its record (for overlays).
    on_output : callable, optional
        Called as ``on_output(record, source_frame, stabilized_frame)`` for each
        output frame (side-by-side and track overlays).

    Examples
    --------
    >>> stab = Stabilizer(StabilizerConfig(), fps=30)
    >>> for frame in camera_frames():          # doctest: +SKIP
    ...     steady = stab.process(frame)       # same size, BGR, frame by frame
    ...     show(steady)

    With the default causal smoother every call returns the stabilized
    version of the frame it was given. A look-ahead smoother (``lag_frames``
    > 0) returns the frame from ``lag_frames`` calls ago, ``None`` until it has
    one, and :meth:`flush` gives the rest at the end. :meth:`push_tagged`
    returns :class:`~stabcli.frames.Output` objects that carry a tag of the
    caller's with each frame (the frame loop tags frames with their pts).
    The offline smoothers (``l1``) need the whole path first: see
    :mod:`stabcli.offline`.
    """

    def __init__(self, config: StabilizerConfig | None = None, fps: float = 30.0,
                 on_frame: Callable[[FrameRecord], None] | None = None, record_tracks: bool = False,
                 on_output: Callable[[FrameRecord, np.ndarray, np.ndarray], None] | None = None,
                 motion: MotionPass | None = None):
        super().__init__(config or StabilizerConfig(), fps, on_frame, on_output)
        self.record_tracks = record_tracks
        #: The motion measured before (``--motion-file``): each frame's estimate is taken from it, not
        #: measured again, and the rest of the run is this one's, so the result is the one-pass result.
        self.motion = motion
        self.estimator = MotionEstimator(self.config.features, self.config.motion)
        self._smoother = None
        self._renderer: Renderer | None = None
        self._limiter: BudgetLimiter | None = None
        self._raw = np.zeros(4)
        self._held: deque[_Held] = deque()

    @property
    def lag_frames(self) -> int:
        """Frames held back before output (0 for the live smoothers)."""
        if self._smoother is None:
            return look_ahead(self.config.smoothing, self.fps)
        return self._smoother.lag_frames

    def _start(self, size: tuple[int, int]) -> None:
        """Size the stages on the first frame."""
        render = self.config.render
        smoother = make_smoother(self.config.smoothing, self.fps, size, render.zoom)
        if is_offline(smoother):
            raise ValueError(f"the {self.config.smoothing.method} smoother needs the whole motion path first: "
                             f"run it in two passes (stabcli.offline.stabilize_two_pass, or "
                             f"PlannedStabilizer(stabcli.offline.plan_path(...)))")
        renderer = Renderer(render, size)
        limiter = BudgetLimiter(renderer.zoom, size, self.fps, max_zoom=render.max_zoom)
        self._smoother, self._renderer, self._limiter = smoother, renderer, limiter

    def push_tagged(self, frame, time_s: float | None = None, luma: np.ndarray | None = None,
                    tag=None) -> list[Output]:
        """Feed one frame with the caller's ``tag``; every :class:`~stabcli.frames.Output` now final, in order."""
        if self.motion is not None and not self.motion.matches(self.clock.count, time_s):
            raise PlanMismatch(f"frame {self.clock.count} is not the frame the motion file has there (it covers "
                               f"{len(self.motion)} frames)", len(self.motion), self.clock.count >= len(self.motion))
        # Everything that can refuse the frame or fail on it runs before any state changes (the
        # clock, the raw path, the frames held): a refused frame, or an estimator that raised,
        # leaves the stabilizer as if the frame had never been given.
        got = self.clock.check(frame, time_s, luma)
        frame, luma, idx, time_s, dt = got.frame, got.luma, got.index, got.time_s, got.dt
        first = self._smoother is None
        if first:
            self._start(got.size)
        saved = self.estimator.snapshot()
        try:
            if self.motion is not None:
                est = self.motion.estimates[idx]
            else:
                gray, scale = analysis_gray(luma, self.config.features.analysis_width)
                est = self.estimator.estimate(gray, scale, keep_tracks=self.record_tracks)
        except BaseException:
            self.estimator.restore(saved)
            if first:  # sized on a frame that is not in: the next frame sizes them
                self._smoother = self._renderer = self._limiter = None
            raise
        self.clock.commit(got)
        tracks = est.tracks
        if est.scene_cut:
            self._smoother.reset(self._raw)
        self._raw = self._raw + est.params
        self._held.append(_Held(idx, time_s, frame, est, self._raw.copy(), tracks, tag))
        return [self._finish(s) for s in self._smoother.push(self._raw, dt)]

    def flush_tagged(self) -> list[Output]:
        """End of stream: the frames a look-ahead smoother still holds, as outputs."""
        if self._smoother is None:
            return []
        return [self._finish(s) for s in self._smoother.flush()]

    def _finish(self, sm: Smoothed) -> Output:
        while self._held and self._held[0].index < sm.index:
            # Released by the smoother inside a push() an interrupt cut short: lost, skipped
            # (its tag goes with it, so the frames after it keep theirs).
            self._held.popleft()
        held = self._held.popleft()
        assert held.index == sm.index, "smoother broke its ordering contract"
        corr, factor, usage = self._limiter.apply(sm.path - held.raw)
        factor *= sm.kept
        self._smoother.applied(held.index, held.raw + corr, usage)
        zoom = self._limiter.zoom
        follow_zoom = getattr(self._smoother, "follow_zoom", None)
        if follow_zoom is not None:
            follow_zoom(zoom)
        out = self._renderer.warp(held.frame, corr, zoom=zoom)
        rec = frame_record(held.index, held.time_s, held.estimate, held.raw, sm.path, corr, factor, zoom,
                           smoothed=sm, tracks=held.tracks)
        return self._deliver(rec, held.frame, out, held.tag)


def stabilize_frames(frames, config: StabilizerConfig | None = None, fps: float = 30.0, on_frame=None):
    """Generator: stabilize an iterable of frames, yielding as many as it gets."""
    stab = Stabilizer(config, fps, on_frame)
    for f in frames:
        yield from stab.push(f)
    yield from stab.flush()


__all__ = ["Stabilizer", "stabilize_frames", "MotionEstimate", "Output"]
