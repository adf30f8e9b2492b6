"""Near-live smoothers with a small declared delay: fixed-lag RTS, and tripod lock.

``lag``: the causal filter's constant-velocity model, smoothed backwards over
a sliding window (Rauch, Tung & Striebel 1965). Frame t is answered once
frame t + lag is in: its estimate then uses ``lag`` frames of the future,
which removes the causal filter's phase lag and most of its residual shake
for a delay of lag / fps seconds (15 frames = 0.5 s at 30 fps).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..config import SmoothingConfig
from .base import Smoothed, Stream, register
from .kalman import cv_predict, cv_update, initial_state


class FixedLagSmoother:
    """Fixed-lag RTS over the causal filter's model; ``velocity_memory`` (share of the time
    constant; None: the plain constant-velocity model) damps its velocity as in :mod:`.kalman`."""

    def __init__(self, cfg: SmoothingConfig, fps: float, velocity_memory: float | None = None):
        self.cfg = cfg
        self.fps = fps
        self.velocity_memory = velocity_memory
        # At least one frame: with none the window would be empty between pushes (and
        # a zero-lag RTS smoother is just the causal filter: use "kalman").
        self.lag_frames = max(1, cfg.lag_frames)
        # Smoothing strength from the look-ahead: a fixed-lag RTS pass matches the
        # full smoother only for time constants up to about half its window; a
        # stronger filter asks for corrections its window cannot see coming, which the
        # crop budget then cuts back. Half the window (0.25 s for 15 frames at 30 fps)
        # gave the steadiest output on the shared real clips (0.4 s: stability median
        # 0.37, 0.25 s: 0.49, first 300 frames of 11 clips).
        self.tau = cfg.lag_time_constant_s or 0.5 * self.lag_frames / fps
        self._n = 0
        self._next_out = 0
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        # Per frame in the window: (filtered x, filtered P, F to the next frame,
        # predicted x and P of the next frame, gain, innovation)
        self._win: deque = deque()
        self._pending_cut = False

    def reset(self, raw: np.ndarray) -> None:
        self._pending_cut = True

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        raw = np.asarray(raw, float)
        dt = float(dt_s) if dt_s > 0 else 1.0 / self.fps
        out: list[Smoothed] = []
        if self._x is None or self._pending_cut:
            # A cut: the old shot's frames are final now, smoothed with what they have.
            out += self._emit(len(self._win))
            self._x, self._P = initial_state(raw, self.tau)
            self._pending_cut = False
            self._win.append([self._x.copy(), self._P.copy(), None, None, None, np.ones(4), np.zeros(4)])
        else:
            phi = 1.0 if self.velocity_memory is None else float(np.exp(-dt / (self.velocity_memory * self.tau)))
            F = cv_predict(self._x, self._P, dt, dt / self.tau**4, phi)
            last = self._win[-1]
            last[2], last[3], last[4] = F, self._x.copy(), self._P.copy()
            nu, _, K = cv_update(self._x, self._P, raw)
            self._win.append([self._x.copy(), self._P.copy(), None, None, None, K[:, 0].copy(), nu])
        self._n += 1
        if len(self._win) > self.lag_frames:
            out += self._emit(len(self._win) - self.lag_frames)
        return out

    def _emit(self, count: int) -> list[Smoothed]:
        """Smooth the window backwards and hand out its ``count`` oldest frames."""
        if count <= 0 or not self._win:
            return []
        win = list(self._win)
        xs = win[-1][0].copy()
        Ps = win[-1][1].copy()
        smoothed = [None] * len(win)
        smoothed[-1] = xs
        # RTS: C = Pf F' Pp^-1 ; xs = xf + C (xs_next - xp_next) ; Ps = Pf + C (Ps_next - Pp_next) C'
        for i in range(len(win) - 2, -1, -1):
            xf, Pf, F, xp, Pp = win[i][:5]
            C = Pf @ np.transpose(F) @ np.linalg.inv(Pp)
            xs = xf + np.einsum("aij,aj->ai", C, xs - xp)
            Ps = Pf + C @ (Ps - Pp) @ np.transpose(C, (0, 2, 1))
            smoothed[i] = xs
        out = []
        for i in range(count):
            entry = self._win.popleft()
            out.append(Smoothed(self._next_out, smoothed[i][:, 0].copy(), entry[5], entry[6]))
            self._next_out += 1
        return out

    def flush(self) -> list[Smoothed]:
        return self._emit(len(self._win))

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        pass


class TripodSmoother:
    """Lock the view to the first frame of each shot: no camera motion survives.

    For a camera meant to be still (a mast, a hovering drone's inspection
    view); whatever the crop budget cannot hold is let through by the limiter.
    """

    lag_frames = 0

    def __init__(self) -> None:
        self._n = 0
        self._anchor: np.ndarray | None = None

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        raw = np.asarray(raw, float)
        if self._anchor is None:
            self._anchor = raw.copy()
        self._n += 1
        return [Smoothed(self._n - 1, self._anchor.copy())]

    def reset(self, raw: np.ndarray) -> None:
        self._anchor = None

    def flush(self) -> list[Smoothed]:
        return []

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        pass


@register("lag", "fixed-lag Kalman (RTS) smoother; look-ahead --lag frames (near-live)")
def _lag(cfg: SmoothingConfig, stream: Stream) -> FixedLagSmoother:
    return FixedLagSmoother(cfg, stream.fps)


@register("tripod", "lock the view to the first frame of each shot; zero look-ahead")
def _tripod(cfg: SmoothingConfig, stream: Stream) -> TripodSmoother:
    return TripodSmoother()
