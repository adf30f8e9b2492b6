"""Causal Kalman smoother: the live default (zero look-ahead).

Stage 1 is a Kalman filter per path axis (x, y, angle, log-scale), state
``[position, velocity]`` (Kalman 1960), its velocity damped (below).

Stage 2 smooths stage 1's position once more with a first-order filter whose
prediction uses stage 1's velocity. One stage has a zero in its response
and lets shake through falling off only as 1/f; the second stage rolls it off
as 1/f^2 while the velocity feed-forward keeps it from adding a lag of its own
(a second velocity stage would add its own velocity state and overshoot every
stop).

The velocity is damped: the model lets it decay with a memory of one time
constant (``v <- exp(-dt / tau) v`` per step, a first-order Gauss-Markov
velocity, Singer 1970). A filter that follows a ramp with no lag at all
(type 2, the plain constant-velocity model) must amplify some slow motion:
its error to a ramp vanishes, so near zero frequency ``|H|^2 ~ 1 + 2 e2 w^2``
with ``e2`` its (positive) lag to a constant acceleration. The plain model
moved 1.41 times as much as the camera at 0.3 Hz (and made two real clips
shakier than their input); the damped one stays <= 1 from 0.1 to 15 Hz
(pinned in tests/test_smoothers.py) and removes more at 1-2 Hz (0.20 of the
shake left at 1 Hz against 0.41), for a lag of about half a second on a steady
pan, which spends crop budget. On the real clips (benchmarks/quality.py) it is
steadier than the plain model on 8 of 12, less on the pan clip. The plain
model stays registered as ``kalman-cv``.

Answers to the original design's weaknesses:

* Bandwidth in seconds. With measurement variance ``R`` per frame and
  white-noise acceleration of density ``q``, the steady CV filter is a
  second-order loop with natural frequency ``(q / (R dt)) ** 0.25``;
  ``q = R dt / tau**4`` fixes it at ``1/tau`` rad/s whatever the fps.
* Pans. The output moves at the pan's speed, about 0.5 s behind at the
  default 0.4 s; while a pan starts or stops, the crop budget is kept by the pipeline's
  :class:`~stabcli.render.budget.BudgetLimiter`, which blends towards the
  raw path and so never adds motion. (Raising the filter's bandwidth near the
  budget edge was tried: it rings at the shake frequency and made real
  walking clips shakier than the input.)
* Already-steady feeds. The innovation variance estimates the jitter; below
  ``steady_jitter_px`` the correction fades out, so a tripod feed is passed
  through instead of having estimation noise "corrected" into it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..config import SmoothingConfig
from .base import Smoothed, Stream, register

#: Stage-2 time constant as a share of stage 1's.
STAGE2_RATIO = 0.67
#: Memory of the damped velocity, as a share of the time constant: 1 keeps the response
#: <= 1 (0.98 at most, near 0.1 Hz); 1.5 peaked at 1.02, 0.75 lagged pans more for no gain
#: on the replayed real clips (benchmarks/replay.py: median 1.67 for 0.75, 1 and the plain model).
VELOCITY_MEMORY = 1.0
#: ``--delay N``: time constant of the fixed-lag pass, as a share of ``--smoothing``. Replayed
#: real clips (benchmarks/replay.py, median ratio; 0.3 / 0.4 / 0.5 s): delay 1 1.76 / 1.72 / 1.69,
#: delay 2 1.88 / 1.81 / 1.78, delay 3 2.03 / 1.91 / 1.86 (the planner's --delay 2: 1.50); the plain
#: constant-velocity model did as well only with a response up to 1.2.
DELAY_TIME_SHARE = 0.75
#: Time constants (s) of the innovation mean and variance (jitter) estimates.
MEAN_WINDOW_S = 0.2
VAR_WINDOW_S = 1.5


def cv_predict(x: np.ndarray, P: np.ndarray, dt: float, q: float, phi: float = 1.0) -> np.ndarray:
    """Constant-velocity prediction, in place for every axis; returns F.

    ``x = F x`` and ``P = F P F' + Q`` with ``F = [[1, dt], [0, phi]]`` (``phi``
    < 1: the velocity decays, see the module docstring) and the
    white-noise-acceleration ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``.
    """
    F = np.array([[1.0, dt], [0.0, phi]])
    x[:, 0] += dt * x[:, 1]
    x[:, 1] *= phi
    P[:] = F @ P @ F.T
    P[:, 0, 0] += q * dt**3 / 3.0
    P[:, 0, 1] += q * dt**2 / 2.0
    P[:, 1, 0] += q * dt**2 / 2.0
    P[:, 1, 1] += q * dt
    return F


def cv_update(x: np.ndarray, P: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position measurement update in place (R = 1 units); returns (innovation, S, K)."""
    nu = z - x[:, 0]  # nu = z - H x
    S = P[:, 0, 0] + 1.0  # S = H P H' + R
    K = P[:, :, 0] / S[:, None]  # K = P H' / S
    x += K * nu[:, None]
    P[:] = P - K[:, :, None] * P[:, 0, None, :]  # P = (I - K H) P
    return nu, S, K


def initial_state(raw: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Position as measured, velocity 0 with a modest prior (a wide one lets the first shake through)."""
    x = np.stack([np.asarray(raw, float).copy(), np.zeros(4)], axis=1)
    P = np.tile(np.array([[1.0, 0.0], [0.0, 1.0 / tau**2]]), (4, 1, 1))
    return x, P


class KalmanSmoother:
    """Two-stage causal Kalman; ``velocity_memory`` (share of the time constant; None: the
    plain constant-velocity model) is how long the velocity state persists."""

    lag_frames = 0

    def __init__(self, cfg: SmoothingConfig, fps: float, axis_px: np.ndarray,
                 velocity_memory: float | None = VELOCITY_MEMORY):
        self.cfg = cfg
        self.velocity_memory = velocity_memory
        self.fps = fps
        self.axis_px = axis_px
        self._n = 0
        self._x: np.ndarray | None = None  # (4, 2) stage-1 position, velocity per axis
        self._P = np.zeros((4, 2, 2))  # normalised covariance (R = 1 units)
        self._y = np.zeros(4)  # stage-2 position
        self._mean = np.zeros(4)
        self._var = np.zeros(4)
        self._var_w = 0.0  # bias correction of the variance EMA

    def reset(self, raw: np.ndarray) -> None:
        """Start a new shot at pose ``raw``: position known, velocity a modest prior."""
        raw = np.asarray(raw, float)
        self._x, self._P = initial_state(raw, self.cfg.time_constant_s)
        self._y = raw.copy()
        self._mean[:] = 0.0

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        raw = np.asarray(raw, float)
        idx, self._n = self._n, self._n + 1
        if self._x is None:
            self.reset(raw)
            return [Smoothed(idx, raw.copy(), np.ones(4), np.zeros(4))]
        dt = float(dt_s) if dt_s > 0 else 1.0 / self.fps
        tau = self.cfg.time_constant_s
        x = self._x
        phi = 1.0 if self.velocity_memory is None else float(np.exp(-dt / (self.velocity_memory * tau)))
        cv_predict(x, self._P, dt, dt / tau**4, phi)
        nu, S, K = cv_update(x, self._P, raw)
        self._track_jitter(nu, S, dt)

        # Stage 2: y = y + v dt + a (x - (y + v dt))
        pred = self._y + x[:, 1] * dt
        a = 1.0 - np.exp(-dt / (STAGE2_RATIO * tau))
        self._y = pred + a * (x[:, 0] - pred)

        weight = self.steady_weight()
        path = raw + weight * (self._y - raw)
        return [Smoothed(idx, path, K[:, 0].copy(), nu)]

    def _track_jitter(self, nu: np.ndarray, S: np.ndarray, dt: float) -> None:
        b_mean = min(1.0, dt / MEAN_WINDOW_S)
        b_var = min(1.0, dt / VAR_WINDOW_S)
        self._mean += b_mean * (nu - self._mean)
        # Innovations have variance S * R (R in px^2 per frame). Deviations from
        # their short-term mean, so that a pan's bias is not taken for jitter.
        self._var += b_var * ((nu - self._mean) ** 2 / S - self._var)
        self._var_w += b_var * (1.0 - self._var_w)

    @property
    def position(self) -> np.ndarray:
        """Stage 1's position estimate per axis (raw units)."""
        return self._x[:, 0]

    @property
    def velocity(self) -> np.ndarray:
        """Stage 1's velocity estimate per axis (raw units per second)."""
        return self._x[:, 1]

    def steady_weight(self) -> np.ndarray:
        """Per axis: 1 where it jitters, 0 where it is already steady, a ramp between."""
        thr = self.cfg.steady_jitter_px
        if thr <= 0:
            return np.ones(4)
        r = self._var / max(self._var_w, 1e-9)
        jitter_px = np.sqrt(np.maximum(r, 0.0)) * self.axis_px
        return np.clip(jitter_px / thr - 1.0, 0.0, 1.0)

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        pass  # the budget limiter blends the output; the filter keeps its own estimate

    def flush(self) -> list[Smoothed]:
        return []


@register("kalman", "causal two-stage Kalman filter, damped velocity (response <= 1); zero look-ahead "
                    "(the live default before planner-hp), "
                    "or --delay N frames (0-5)")
def _make(cfg: SmoothingConfig, stream: Stream):
    if cfg.delay_frames:
        # --delay N: the same damped model, smoothed back over the N frames measured after
        # the one shown (fixed-lag RTS, lag.py), at DELAY_TIME_SHARE of the time constant.
        from .lag import FixedLagSmoother

        tau = DELAY_TIME_SHARE * cfg.time_constant_s
        return FixedLagSmoother(replace(cfg, lag_frames=cfg.delay_frames, lag_time_constant_s=tau), stream.fps,
                                velocity_memory=VELOCITY_MEMORY)
    return KalmanSmoother(cfg, stream.fps, stream.axis_px)


@register("kalman-cv", "the previous live default: kalman with a plain constant-velocity model (no pan lag, "
                       "but moves up to 1.4x the camera near 0.3 Hz)")
def _make_cv(cfg: SmoothingConfig, stream: Stream) -> KalmanSmoother:
    return KalmanSmoother(cfg, stream.fps, stream.axis_px, velocity_memory=None)
