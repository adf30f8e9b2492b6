"""The smoother contract and its registry."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..config import SmoothingConfig


@dataclass
class Smoothed:
    """Smoothed pose of one frame, with the filter's view of it for the trace."""

    index: int
    path: np.ndarray  # [x_px, y_px, angle_rad, log_scale], the smooth camera
    gain: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))  # position gain per axis
    innovation: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))  # measurement - prediction
    # Share of its own wanted correction (x, y) the smoother kept inside the crop: < 1 when a
    # planner's crop bound held the frame (the limiter behind it reports its own cut the same way).
    kept: float = 1.0
    # Per axis, how far the planned frames followed the smoother's motion model rather than a held
    # pose (0..1; planner-hp's forecast, x, y and the roll): NaN for a smoother with no model.
    trust: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))


class Smoother(Protocol):
    """What every registered smoother provides.

    ``push`` takes the raw path of the next frame (index ``n``, counting from
    0) and returns the frames now final, oldest first: always frame
    ``n - lag_frames`` once the first ``lag_frames`` frames are in.
    ``flush`` returns the rest at end of stream. ``reset`` starts a new shot
    (scene cut) at the given raw pose. ``applied`` tells a causal smoother
    which pose was really shown after the crop budget limited the
    correction, so its state does not run away from the picture. A smoother
    that plans inside the crop itself (the planners) may also have
    ``follow_zoom(zoom)``: the pipeline calls it with the limiter's zoom after
    every frame, so ``--max-zoom`` widens the planner's bound as it grows.
    """

    lag_frames: int

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]: ...

    def flush(self) -> list[Smoothed]: ...

    def reset(self, raw: np.ndarray) -> None: ...

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None: ...


#: Smoothers that need the whole raw path before answering declare this look-ahead;
#: they run in two passes over a file (see :mod:`stabcli.offline`), never on a live feed.
WHOLE_STREAM = 2**31 - 1


def is_offline(smoother: Smoother | str) -> bool:
    """True for a smoother (or registered name) that needs the whole raw path first."""
    if isinstance(smoother, str):
        return smoother in OFFLINE
    return smoother.lag_frames >= WHOLE_STREAM


@dataclass(frozen=True)
class Stream:
    """What a smoother may know about the stream it smooths.

    ``axis_px`` converts each path axis to pixels of apparent motion: 1 for x
    and y, about the half-diagonal for angle and log-scale (a unit of either
    moves the corners by that much), so thresholds in pixels apply to every
    axis. ``zoom`` is the crop's magnification: the budget a correction has.
    """

    fps: float = 30.0
    size: tuple[int, int] = (640, 480)
    zoom: float = 1.0

    @property
    def axis_px(self) -> np.ndarray:
        half_diag = 0.5 * float(np.hypot(*self.size))
        return np.array([1.0, 1.0, half_diag, half_diag])


Factory = Callable[[SmoothingConfig, Stream], Smoother]
#: name -> (factory, one-line description)
REGISTRY: dict[str, tuple[Factory, str]] = {}
#: names registered with ``offline=True``: their look-ahead is WHOLE_STREAM
OFFLINE: set[str] = set()


def register(name: str, description: str, offline: bool = False) -> Callable[[Factory], Factory]:
    def deco(factory: Factory) -> Factory:
        REGISTRY[name] = (factory, description)
        if offline:
            OFFLINE.add(name)
        return factory

    return deco


def make_smoother(cfg: SmoothingConfig, fps: float, size: tuple[int, int] = (640, 480),
                  zoom: float = 1.0) -> Smoother:
    """Build the smoother ``cfg.method`` for a ``size`` (width, height) stream at ``fps``, cropped by ``zoom``."""
    try:
        factory, _ = REGISTRY[cfg.method]
    except KeyError:
        raise ValueError(f"unknown smoother {cfg.method!r} (choose from {', '.join(sorted(REGISTRY))})") from None
    return factory(cfg, Stream(float(fps), (int(size[0]), int(size[1])), float(zoom)))
