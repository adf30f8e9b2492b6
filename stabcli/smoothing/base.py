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


class Smoother(Protocol):
    """What every registered smoother provides.

    ``push`` takes the raw path of the next frame (index ``n``, counting from
    0) and returns the frames now final, oldest first: always frame
    ``n - lag_frames`` once the first ``lag_frames`` frames are in.
    ``flush`` returns the rest at end of stream. ``reset`` starts a new shot
    (scene cut) at the given raw pose. ``applied`` tells a causal smoother
    which pose was really shown after the crop budget limited the
    correction, so its state does not run away from the picture.
    """

    lag_frames: int

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]: ...

    def flush(self) -> list[Smoothed]: ...

    def reset(self, raw: np.ndarray) -> None: ...

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None: ...


Factory = Callable[[SmoothingConfig, float, np.ndarray], Smoother]
#: name -> (factory, one-line description)
REGISTRY: dict[str, tuple[Factory, str]] = {}


def register(name: str, description: str) -> Callable[[Factory], Factory]:
    def deco(factory: Factory) -> Factory:
        REGISTRY[name] = (factory, description)
        return factory

    return deco


def make_smoother(cfg: SmoothingConfig, fps: float, axis_px: np.ndarray | None = None) -> Smoother:
    """Build the smoother ``cfg.method`` for a stream at ``fps``.

    ``axis_px`` converts each path axis to pixels of apparent motion (1 for
    x and y; about the half-diagonal for angle and log-scale), so thresholds
    in pixels apply to every axis.
    """
    try:
        factory, _ = REGISTRY[cfg.method]
    except KeyError:
        raise ValueError(f"unknown smoother {cfg.method!r} (choose from {', '.join(sorted(REGISTRY))})") from None
    if axis_px is None:
        axis_px = np.array([1.0, 1.0, 400.0, 400.0])
    return factory(cfg, float(fps), np.asarray(axis_px, float))
