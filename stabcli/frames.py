"""What every stabilizer does to a frame around its own work: check it, count it, time it, hand it on.

Both stabilizers (the one-pass :class:`~stabcli.pipeline.Stabilizer` and the
planned second pass, :class:`~stabcli.offline.PlannedStabilizer`) take frames
the same way and give back :class:`Output` objects the same way, so the frame
loop (:mod:`stabcli.stream`) drives either without knowing which it has.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .picture import YUV420
from .trace import FrameRecord, RunStats


@dataclass(frozen=True)
class Output:
    """One finished frame: the picture, what was done to it, and the tag its input came with.

    The tag is the caller's (the frame loop passes the frame's pts and read
    time): outputs may come later than their input (a look-ahead smoother) or
    be lost inside an interrupted call, and the tag travels with the frame
    instead of being matched back by counting.
    """

    image: np.ndarray
    record: FrameRecord
    tag: object = None


class PlanMismatch(ValueError):
    """A planned stabilizer was given a frame its plan does not have at that place.

    The second pass of an offline run met a frame the first pass did not see
    there (the file decoded otherwise, or is longer): it would get another
    frame's correction, so the run stops before it.

    ``ran_out`` says the frame is past the plan's last one (``covers`` frames):
    the input goes on where the motion ends, which is no decoding fault.
    """

    def __init__(self, message: str, covers: int = 0, ran_out: bool = False):
        super().__init__(message)
        self.covers = covers
        self.ran_out = ran_out



class Accepted(NamedTuple):
    """A frame :meth:`FrameClock.check` found good, with the place it takes in the stream."""

    frame: object
    luma: np.ndarray
    index: int
    time_s: float
    dt: float
    size: tuple[int, int]


class FrameClock:
    """Index, time and time step of each frame; every frame must have the first one's size.

    ``time_s`` None means the frame has no timestamp: it is taken as
    ``index / fps``. A step that is not a plausible frame period (a jump, a
    reset, a repeated timestamp) counts as ``1 / fps``.
    """

    def __init__(self, fps: float):
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be a positive number, not {fps!r}")
        self.fps = float(fps)
        self.size: tuple[int, int] | None = None
        self.count = 0
        self._last: float | None = None

    def check(self, frame, time_s: float | None, luma: np.ndarray | None) -> Accepted:
        """Check one frame and work out its place, changing nothing: a frame refused here
        (``ValueError``) leaves the clock as if it had never been given.

        ``luma`` (H x W uint8) is the picture the motion is measured on; by
        default the Y plane of a :class:`~stabcli.picture.YUV420`, else the
        frame itself (a BGR or BGRA frame is converted by the analysis).
        """
        if isinstance(frame, YUV420):
            default_luma = frame.y
        else:
            default_luma = frame = np.asarray(frame)
            if frame.dtype != np.uint8 or not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] in (3, 4))):
                raise ValueError(f"expected an HxW (gray), HxWx3 (BGR) or HxWx4 (BGRA) uint8 frame, "
                                 f"got {frame.dtype} {frame.shape}")
        h, w = frame.shape[:2]
        if h < 1 or w < 1:
            raise ValueError(f"the frame is empty ({w}x{h})")
        if luma is None:
            luma = default_luma
        else:
            luma = np.asarray(luma)
            if luma.ndim != 2 or luma.shape != (h, w):
                raise ValueError(f"luma must be an HxW array of the frame's size ({w}x{h}), got {luma.shape}")
        if luma.dtype != np.uint8:
            raise ValueError(f"luma must be uint8, got {luma.dtype}")
        if self.size is not None and (w, h) != self.size:
            raise ValueError(f"frame size changed from {self.size[0]}x{self.size[1]} to {w}x{h}")
        idx = self.count
        if time_s is not None:
            try:
                time_s = float(time_s)
            except (TypeError, ValueError):
                raise ValueError(f"time_s must be a number of seconds or None, not {time_s!r}") from None
        if time_s is None or not math.isfinite(time_s):
            time_s = idx / self.fps
        dt = (time_s - self._last) if self._last is not None else 1.0 / self.fps
        if not (0 < dt < 10):
            dt = 1.0 / self.fps
        return Accepted(frame, luma, idx, time_s, dt, (w, h))

    def commit(self, frame: Accepted) -> None:
        """Count a frame :meth:`check` accepted: the next one comes after it."""
        assert frame.index == self.count, "a checked frame committed out of turn"
        if self.size is None:
            self.size = frame.size
        self.count += 1
        self._last = frame.time_s

    def accept(self, frame, time_s: float | None, luma: np.ndarray | None):
        """:meth:`check` and :meth:`commit` one frame; ``(frame, luma, index, time_s, dt_s)``."""
        a = self.check(frame, time_s, luma)
        self.commit(a)
        return a.frame, a.luma, a.index, a.time_s, a.dt


class Delivery:
    """Where a finished frame goes: the run's totals, the record callback, the picture callback."""

    def __init__(self, on_frame: Callable[[FrameRecord], None] | None = None,
                 on_output: Callable[[FrameRecord, np.ndarray, np.ndarray], None] | None = None):
        self.stats = RunStats()
        self.on_frame = on_frame
        self.on_output = on_output

    def __call__(self, rec: FrameRecord, source, image, tag) -> Output:
        self.stats.add(rec)
        if self.on_frame is not None:
            self.on_frame(rec)
        if self.on_output is not None:
            self.on_output(rec, source, image)
        return Output(image, rec, tag)


def frame_record(index: int, time_s: float, estimate, raw: np.ndarray, path: np.ndarray, correction: np.ndarray,
                 factor: float, zoom: float, smoothed=None, tracks: tuple | None = None) -> FrameRecord:
    """The record of one output frame: what was measured (``estimate``), wanted (``path``) and done.

    ``smoothed`` is the smoother's :class:`~stabcli.smoothing.Smoothed` (its
    gain, innovation and model trust), None where no smoother ran (a planned pass).
    """
    filter_view = {} if smoothed is None else {"gain": smoothed.gain, "innovation": smoothed.innovation,
                                               "trust": smoothed.trust}
    return FrameRecord(index, time_s, estimate.params, raw, path, correction, factor, estimate.features,
                       estimate.tracked, estimate.inliers, estimate.method, estimate.failure, estimate.scene_cut,
                       tracks=tracks, zoom=zoom, fixed_share=estimate.fixed_share,
                       fixed_rects=estimate.fixed_rects, **filter_view)


class StabilizerBase:
    """What both stabilizers share: config, clock, delivery of finished frames, and the frame-level API.

    A subclass provides ``push_tagged`` (and ``flush_tagged`` if it holds frames back);
    ``process``, ``push`` and ``flush`` are defined here in terms of them.
    """

    lag_frames = 0

    def __init__(self, config, fps: float, on_frame: Callable[[FrameRecord], None] | None = None,
                 on_output: Callable[[FrameRecord, np.ndarray, np.ndarray], None] | None = None):
        self.config = config
        self.clock = FrameClock(fps)
        self.fps = self.clock.fps
        self._deliver = Delivery(on_frame, on_output)
        self.stats = self._deliver.stats

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) of the stream, once the first frame is in."""
        return self.clock.size

    def push_tagged(self, frame, time_s=None, luma=None, tag=None) -> list[Output]:
        raise NotImplementedError

    def flush_tagged(self) -> list[Output]:
        return []
    def process(self, frame, time_s: float | None = None, luma: np.ndarray | None = None):
        """Stabilize one frame (H x W x 3 uint8 BGR, H x W x 4 BGRA, H x W gray, or a
        :class:`~stabcli.picture.YUV420`); returns a frame of the same size and kind (``None``
        while a look-ahead fills). Any other frame, or a bad ``luma``, raises ``ValueError``
        and changes nothing: the next good frame goes on as if it had never been given.

        ``luma`` (H x W uint8) is the picture the motion is measured on; by default the
        Y plane of a YUV420 frame, else the gray of a BGR one. A caller that decodes YUV
        and renders BGR passes the decoded Y plane, so the analysis is the same either way.
        """
        out = self.push_tagged(frame, time_s, luma)
        return out[-1].image if out else None

    def push(self, frame, time_s: float | None = None, luma: np.ndarray | None = None) -> list:
        """Feed one frame (see :meth:`process`); return every frame that is now final, in order."""
        return [o.image for o in self.push_tagged(frame, time_s, luma)]

    def flush(self) -> list:
        """End of stream: the frames a look-ahead smoother still holds."""
        return [o.image for o in self.flush_tagged()]
