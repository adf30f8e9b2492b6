"""The stabilizer: the one place that knows the order of the stages.

frame -> analysis copy -> motion estimate -> raw path -> smoother (with its
declared look-ahead) -> correction limited by the crop budget -> warp.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from .config import StabilizerConfig
from .geometry import limit_correction
from .motion import MotionEstimate, MotionEstimator, analysis_gray
from .picture import YUV420
from .render import Renderer
from .render.budget import BudgetLimiter
from .smoothing import Smoothed, is_offline, make_smoother
from .trace import FrameRecord, RunStats


class Stabilizer:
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
    plan : stabcli.twopass.Plan, optional
        The second pass of a two-pass run: motion, smooth path and zoom of
        every frame are already known (from :func:`stabcli.twopass.plan_path`),
        so each frame is only warped, with no look-ahead.

    Examples
    --------
    >>> stab = Stabilizer(StabilizerConfig(), fps=30)
    >>> for frame in camera_frames():          # doctest: +SKIP
    ...     steady = stab.process(frame)       # same size, BGR, frame by frame
    ...     show(steady)

    With the default causal smoother every call returns the stabilized
    version of the frame it was given. A look-ahead smoother (``lag_frames``
    > 0) returns the frame from ``lag_frames`` calls ago, ``None`` until it has
    one, and :meth:`flush` gives the rest at the end.
    """

    def __init__(self, config: StabilizerConfig | None = None, fps: float = 30.0,
                 on_frame: Callable[[FrameRecord], None] | None = None, record_tracks: bool = False,
                 on_output: Callable[[FrameRecord, np.ndarray, np.ndarray], None] | None = None,
                 plan=None):
        self.config = config or StabilizerConfig()
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be a positive number, not {fps!r}")
        self.fps = float(fps)
        self.on_frame = on_frame
        self.record_tracks = record_tracks
        self.on_output = on_output
        self.plan = plan
        self.stats = RunStats()
        self.estimator = MotionEstimator(self.config.features, self.config.motion)
        self._smoother = None
        self._renderer: Renderer | None = None
        self._size: tuple[int, int] | None = None
        self._raw = np.zeros(4)
        self._last_time: float | None = None
        self._n_in = 0
        #: frames finished so far; output k is input k
        self.frames_out = 0
        # Frames waiting for the smoother's look-ahead: (index, time, frame, estimate, raw path)
        self._pending: deque = deque()

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) of the stream, once the first frame is in."""
        return self._size

    @property
    def lag_frames(self) -> int:
        """Frames held back before output (0 for the live smoothers and for a planned second pass)."""
        if self.plan is not None:
            return 0
        if self._smoother is None and self._size is None:
            # Not built yet: ask a throwaway one, so the real one is sized from the first frame.
            return make_smoother(self.config.smoothing, self.fps, zoom=self.config.render.zoom).lag_frames
        return self._get_smoother().lag_frames

    def _get_smoother(self):
        if self._smoother is None:
            self._smoother = make_smoother(self.config.smoothing, self.fps, self._size or (640, 480),
                                           self.config.render.zoom)
            if is_offline(self._smoother) and self.plan is None:
                raise ValueError(f"the {self.config.smoothing.method} smoother needs the whole motion path "
                                 f"first: run it in two passes (stabcli.twopass.stabilize_two_pass, or "
                                 f"Stabilizer(plan=stabcli.twopass.plan_path(...)))")
        return self._smoother

    def process(self, frame: np.ndarray, time_s: float | None = None,
                luma: np.ndarray | None = None) -> np.ndarray | None:
        """Stabilize one frame (H x W x 3 uint8 BGR, H x W gray, or a :class:`~stabcli.picture.YUV420`);
        returns a frame of the same size and kind.

        ``luma`` (H x W uint8) is the picture the motion is measured on; by default the
        Y plane of a YUV420 frame, else the gray of a BGR one. A caller that decodes YUV
        and renders BGR passes the decoded Y plane, so the analysis is the same either way.
        """
        out = self.push(frame, time_s, luma)
        return out[-1] if out else None

    def push(self, frame: np.ndarray, time_s: float | None = None,
             luma: np.ndarray | None = None) -> list[np.ndarray]:
        """Feed one frame (see :meth:`process`); return every frame that is now final, in order."""
        idx, time_s, dt, gray_scale = self._accept(frame, time_s, luma)
        if self.plan is not None:
            if idx >= len(self.plan):
                raise ValueError(f"the plan covers {len(self.plan)} frames; frame {idx} is beyond it")
            est, raw, path = self.plan.estimates[idx], self.plan.raw[idx], self.plan.path[idx]
            self._pending.append((idx, time_s, frame, est, raw, None))
            return [self._finish(Smoothed(idx, path))]
        est, tracks = self._estimate(gray_scale)
        smoother = self._get_smoother()
        if est.scene_cut:
            smoother.reset(self._raw)
        self._raw = self._raw + est.params
        self._pending.append((idx, time_s, frame, est, self._raw.copy(), tracks))
        return [self._finish(s) for s in smoother.push(self._raw, dt)]

    def analyze(self, frame: np.ndarray, time_s: float | None = None,
                luma: np.ndarray | None = None) -> tuple[MotionEstimate, float]:
        """First pass of a two-pass run: the motion into this frame and the time step, no picture out."""
        _, _, dt, gray_scale = self._accept(frame, time_s, luma)
        est, _ = self._estimate(gray_scale)
        return est, dt

    def _accept(self, frame: np.ndarray, time_s: float | None, luma: np.ndarray | None = None):
        """Check a frame, size the stages on the first one; (index, time, dt, analysis copy)."""
        if isinstance(frame, YUV420):
            default_luma = frame.y
        else:
            default_luma = frame = np.asarray(frame)
            if frame.ndim not in (2, 3) or frame.dtype != np.uint8:
                raise ValueError(f"expected an HxW or HxWxC uint8 frame, got {frame.dtype} {frame.shape}")
        h, w = frame.shape[:2]
        if luma is None:
            luma = default_luma
        elif luma.shape[:2] != (h, w):
            raise ValueError(f"luma is {luma.shape[1]}x{luma.shape[0]}, the frame {w}x{h}")
        if self._size is None:
            self._size = (w, h)
            self._renderer = Renderer(self.config.render, self._size)
            zoom = self.plan.zoom if self.plan is not None else self._renderer.zoom
            self._limiter = BudgetLimiter(zoom, self._size, self.fps,
                                          max_zoom=None if self.plan is not None else self.config.render.max_zoom)
        elif (w, h) != self._size:
            raise ValueError(f"frame size changed from {self._size[0]}x{self._size[1]} to {w}x{h}")
        idx = self._n_in
        self._n_in += 1
        if time_s is None:
            time_s = idx / self.fps
        dt = (time_s - self._last_time) if self._last_time is not None else 1.0 / self.fps
        if not (0 < dt < 10):
            dt = 1.0 / self.fps
        self._last_time = time_s
        if self.plan is not None:
            return idx, time_s, dt, None
        return idx, time_s, dt, analysis_gray(luma, self.config.features.analysis_width)

    def _estimate(self, gray_scale) -> tuple[MotionEstimate, tuple | None]:
        gray, scale = gray_scale
        est = self.estimator.estimate(gray, scale)
        tracks = None
        if self.record_tracks and self.estimator.last_tracks is not None:
            a, b, inl = self.estimator.last_tracks
            tracks = (a * scale, b * scale, inl.copy())
        return est, tracks

    def flush(self) -> list[np.ndarray]:
        """End of stream: the frames a look-ahead smoother still holds."""
        if self._smoother is None or self.plan is not None:
            return []
        return [self._finish(s) for s in self._smoother.flush()]

    def _finish(self, sm: Smoothed) -> np.ndarray:
        # Counted as soon as taken, so an interrupt inside the warp below still leaves
        # frames_out = the index of the next output (run.py maps outputs to pts by it).
        while self._pending and self._pending[0][0] < sm.index:
            # Released by the smoother inside a push() an interrupt cut short: lost, skipped.
            self._pending.popleft()
            self.frames_out += 1
        idx, time_s, frame, est, raw, tracks = self._pending.popleft()
        self.frames_out += 1
        assert idx == sm.index, "smoother broke its ordering contract"
        wanted = sm.path - raw
        if self.plan is not None:
            # The plan was limited to its zoom with the whole clip in view; only
            # the exact geometry check is left (the plan's is linearised).
            corr, factor = limit_correction(wanted, self.plan.zoom, self._size)
            factor *= self.plan.factor[idx]
        else:
            corr, factor, usage = self._limiter.apply(wanted)
            self._smoother.applied(idx, raw + corr, usage)
        out = self._renderer.warp(frame, corr, zoom=self._limiter.zoom)
        rec = FrameRecord(idx, time_s, est.params, raw, sm.path, corr, factor, sm.gain, sm.innovation,
                          est.features, est.tracked, est.inliers, est.method, est.failure, est.scene_cut, tracks,
                          zoom=self._limiter.zoom)
        self.stats.add(rec)
        if self.on_frame is not None:
            self.on_frame(rec)
        if self.on_output is not None:
            self.on_output(rec, frame, out)
        return out


def stabilize_frames(frames, config: StabilizerConfig | None = None, fps: float = 30.0, on_frame=None):
    """Generator: stabilize an iterable of frames, yielding as many as it gets."""
    stab = Stabilizer(config, fps, on_frame)
    for f in frames:
        yield from stab.push(f)
    yield from stab.flush()


__all__ = ["Stabilizer", "stabilize_frames", "MotionEstimate"]
