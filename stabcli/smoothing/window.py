"""Windowed smoothers: ``none`` (the null baseline) and ``gaussian`` (the peers' method)."""

from __future__ import annotations

from collections import deque

import numpy as np

from ..config import SmoothingConfig
from .base import Smoothed, Stream, register


class NoSmoother:
    """Smoothed path = raw path: no correction. The negative control."""

    lag_frames = 0

    def __init__(self) -> None:
        self._n = 0

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        self._n += 1
        return [Smoothed(self._n - 1, np.asarray(raw, float).copy())]

    def flush(self) -> list[Smoothed]:
        return []

    def reset(self, raw: np.ndarray) -> None:
        pass

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        pass


class GaussianSmoother:
    """Centred Gaussian window over ``2 lag + 1`` frames; holds ``lag`` frames.

    Python vidstab and vidgear smooth with a centred moving average of 30 and
    25 frames; this is the same idea with a Gaussian (sigma = lag / 2), which
    does not ring. The window never reaches across a scene cut, and is cut
    and renormalised at the ends of the stream.
    """

    def __init__(self, lag: int):
        self.lag_frames = lag
        sigma = max(lag / 2.0, 1e-6)
        self._kernel = np.exp(-0.5 * (np.arange(-lag, lag + 1) / sigma) ** 2)
        # (raw pose, shot number) of the last 2 lag + 1 frames
        self._buf: deque[tuple[np.ndarray, int]] = deque(maxlen=2 * lag + 1)
        self._n = 0  # frames pushed
        self._next_out = 0  # index of the next frame to emit
        self._shot = 0

    def _emit(self, upto: int) -> list[Smoothed]:
        out = []
        first = self._n - len(self._buf)  # index of _buf[0]
        while self._next_out <= upto:
            i = self._next_out
            shot = self._buf[i - first][1]
            lo, hi = max(i - self.lag_frames, first), min(i + self.lag_frames, self._n - 1)
            idx = [j for j in range(lo, hi + 1) if self._buf[j - first][1] == shot]
            win = np.array([self._buf[j - first][0] for j in idx])
            k = self._kernel[np.array(idx) - i + self.lag_frames]
            out.append(Smoothed(i, (k[:, None] * win).sum(0) / k.sum()))
            self._next_out += 1
        return out

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        self._buf.append((np.asarray(raw, float).copy(), self._shot))
        self._n += 1
        return self._emit(self._n - 1 - self.lag_frames)

    def flush(self) -> list[Smoothed]:
        return self._emit(self._n - 1)

    def reset(self, raw: np.ndarray) -> None:
        self._shot += 1

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        pass


@register("none", "no smoothing: the output keeps the input's motion (baseline)")
def _none(cfg: SmoothingConfig, stream: Stream) -> NoSmoother:
    return NoSmoother()


@register("gaussian", "centred Gaussian moving average; look-ahead --lag frames (offline/near-live)")
def _gaussian(cfg: SmoothingConfig, stream: Stream) -> GaussianSmoother:
    return GaussianSmoother(cfg.lag_frames)
