"""Interacting multiple models: a live smoother whose strength follows the camera.

Two damped-velocity Kalman filters per path axis (the model of
:mod:`.kalman`) differ only in bandwidth: *held* (time constant 1.5 x
``--smoothing``) smooths hard, *moving* (0.4 x) follows a deliberate move
closely. Each frame they are mixed by the standard IMM recursion
(Blom & Bar-Shalom 1988): mix the states by the Markov transition
probabilities, predict and update each model, weight the models by the
likelihood of their innovations, and output the probability-weighted
estimate, which goes through :mod:`.kalman`'s second stage. The innovations
are judged against the shake itself: the measurement variance is the running
mean square of the raw path about the mixed estimate, and each model's
process noise is that variance times ``dt / tau^4`` (so its bandwidth stays
``1 / tau`` whatever the shake's size). Shake the held model explains keeps
it in charge; a move it trails makes its innovations grow and one-sided, the
moving model takes over within a few frames, and less of the crop budget is
spent on lag. The effective position gain (the models' gains weighted by
their probabilities) is recorded as the frame's gain, so the trace and
``stabcli plot`` show how hard it smoothed at each frame.

Measured (benchmarks/quality.py, first 100 frames of the 12 real clips and
samples, 10 % crop): median ratio@1x 1.45 against 1.41 for ``kalman``,
steadier on 6 clips (drone, violent hand-held, indoor, the two pans with
walking), less steady on 6 (the sharpest loss: ``car_speedbumps``, 0.95
against 1.28); not a clear enough margin to be the default. On real clips the
mix moves little (the gain figure of ``stabcli plot`` shows it): both models
explain one frame's innovation about equally well. Response on sines <= 1
from 0.1 to 15 Hz (tests/test_smoothers.py). The crop budget itself is kept
by the pipeline's limiter, as for ``kalman``.
"""

from __future__ import annotations

import numpy as np

from ..config import SmoothingConfig
from .base import Smoothed, Stream, register
from .kalman import STAGE2_RATIO

#: Time constants of the models, as shares of ``--smoothing``: held, moving.
MODEL_TAUS = (1.5, 0.4)
#: Velocity memory of each model, as a share of its own time constant (see kalman.VELOCITY_MEMORY).
VELOCITY_MEMORY = 1.0
#: Mean time (s) a model stays in charge: the Markov chain's stay probability is exp(-dt / STAY_S).
STAY_S = 1.0
#: Share of the moving model's velocity fed forward into stage 2 (1 peaked at 1.001 near 0.1 Hz).
VELOCITY_FF = 0.75
#: Time constant (s) of the measurement variance estimate (the shake's mean square).
R_WINDOW_S = 1.0
#: Floor of the measurement variance (px^2), so a perfectly still feed does not divide by zero.
R_FLOOR_PX2 = 0.05


class IMMSmoother:
    """IMM of damped-velocity Kalman filters, zero look-ahead (see the module docstring)."""

    lag_frames = 0

    def __init__(self, cfg: SmoothingConfig, stream: Stream, taus: tuple[float, ...] = MODEL_TAUS):
        self.cfg = cfg
        self.fps = stream.fps
        self.scale = stream.axis_px  # raw units -> px, so the shake variance is in px^2 on every axis
        self.taus = np.array(taus, float) * cfg.time_constant_s
        self.m = len(taus)
        self._n = 0
        self._x: np.ndarray | None = None  # (m, 4, 2) per model and axis: position, velocity (px)
        self._P = np.zeros((self.m, 4, 2, 2))  # covariance per model and axis (px^2)
        self._mu = np.full((4, self.m), 1.0 / self.m)  # model probabilities per axis
        self._r = np.zeros(4)
        self._r_w = 0.0
        self._y = np.zeros(4)  # stage-2 position (px)
        self._var = np.zeros(4)  # steady-feed detection, as kalman's
        self._var_w = 0.0
        self._dt = None

    # ------------------------------------------------------------------ contract

    def reset(self, raw: np.ndarray) -> None:
        self._x = None

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        pass  # the budget limiter blends the output; the models keep their own estimates

    def flush(self) -> list[Smoothed]:
        return []

    @property
    def probabilities(self) -> np.ndarray:
        """(4, m) probability of each model per axis (held first)."""
        return self._mu.copy()

    # ------------------------------------------------------------------ filter

    def _start(self, z: np.ndarray) -> None:
        self._x = np.zeros((self.m, 4, 2))
        self._x[:, :, 0] = z
        self._P[:] = 0.0
        self._P[:, :, 0, 0] = 1.0
        self._P[:, :, 1, 1] = 1.0 / self.taus[:, None] ** 2
        self._mu[:] = 1.0 / self.m
        self._y = z.copy()

    def _models(self, dt: float):
        """Transition matrices (m, 2, 2), unit process noise (m, 2, 2) and the Markov matrix, for ``dt``."""
        if self._dt != dt:
            self._dt = dt
            phi = np.exp(-dt / (VELOCITY_MEMORY * self.taus))
            self._F = np.array([[[1.0, dt], [0.0, p]] for p in phi])
            unit = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
            self._Q = np.array([dt / t**4 * unit for t in self.taus])
            stay = np.exp(-dt / STAY_S)
            self._Pi = np.full((self.m, self.m), (1.0 - stay) / max(self.m - 1, 1))
            np.fill_diagonal(self._Pi, stay)
        return self._F, self._Q, self._Pi

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        raw = np.asarray(raw, float)
        idx, self._n = self._n, self._n + 1
        z = raw * self.scale
        if self._x is None:
            self._start(z)
            return [Smoothed(idx, raw.copy(), np.ones(4), np.zeros(4))]
        dt = float(dt_s) if dt_s > 0 else 1.0 / self.fps
        F, Q, Pi = self._models(dt)
        # 1. Mixing: each model starts from the others' estimates, weighted by how likely
        #    the chain moved from them to it.
        c = self._mu @ Pi  # (4, m) predicted probabilities
        w = self._mu[:, :, None] * Pi[None] / np.maximum(c[:, None, :], 1e-300)  # (4, from, to)
        x0 = np.einsum("aij,iak->jak", w, self._x)  # (m, 4, 2)
        P0 = np.zeros_like(self._P)
        for j in range(self.m):
            d = self._x - x0[j]  # (from, 4, 2)
            spread = self._P + d[..., :, None] * d[..., None, :]
            P0[j] = np.einsum("ai,iakl->akl", w[:, :, j], spread)
        # 2. Predict and update each model; R is the shake's mean square (px^2).
        R = np.maximum(self._r / self._r_w, R_FLOOR_PX2) if self._r_w > 0 else np.ones(4)
        x = np.einsum("jkl,jal->jak", F, x0)
        P = np.einsum("jkl,jalm,jnm->jakn", F, P0, F) + Q[:, None] * R[None, :, None, None]
        nu = z[None] - x[:, :, 0]  # (m, 4)
        S = P[:, :, 0, 0] + R[None]
        K = P[:, :, :, 0] / S[:, :, None]  # (m, 4, 2)
        x = x + K * nu[:, :, None]
        P = P - K[:, :, :, None] * P[:, :, None, 0, :]
        # 3. Model probabilities from the innovations' likelihoods.
        lik = np.exp(-0.5 * nu**2 / S) / np.sqrt(S)  # (m, 4)
        mu = c * lik.T
        total = mu.sum(axis=1, keepdims=True)
        ok = (total[:, 0] > 0) & np.isfinite(total[:, 0])
        mu[ok] /= total[ok]
        mu[~ok] = c[~ok]  # both models hopeless this frame (a jump): keep the prior
        self._x, self._P, self._mu = x, P, mu
        # 4. Output: the mixed estimate, through kalman's second stage.
        pos = np.einsum("aj,ja->a", mu, x[:, :, 0])
        vel = VELOCITY_FF * np.einsum("aj,ja->a", mu, x[:, :, 1])
        # The shake about the estimate, lag included: taking a move's lag out (a 0.2 s running
        # mean) made the held model win during pans and the replay's median fell to 1.73.
        b = min(1.0, dt / R_WINDOW_S)
        self._r += b * ((z - pos) ** 2 - self._r)
        self._r_w += b * (1.0 - self._r_w)
        self._track_steady(nu, dt)
        pred = self._y + vel * dt
        a = 1.0 - np.exp(-dt / (STAGE2_RATIO * self.cfg.time_constant_s))
        self._y = pred + a * (pos - pred)
        gain = np.einsum("aj,ja->a", mu, K[:, :, 0])
        path_px = z + self.steady_weight() * (self._y - z)
        return [Smoothed(idx, path_px / self.scale, gain, np.einsum("aj,ja->a", mu, nu) / self.scale)]

    def _track_steady(self, nu: np.ndarray, dt: float) -> None:
        """Mean square of the held model's innovation (px^2): kalman's steady-feed detection."""
        b = min(1.0, dt / 1.5)
        self._var += b * (nu[0] ** 2 - self._var)
        self._var_w += b * (1.0 - self._var_w)

    def steady_weight(self) -> np.ndarray:
        """Per axis: 1 where it jitters, 0 where it is already steady (below ``steady_jitter_px``)."""
        thr = self.cfg.steady_jitter_px
        if thr <= 0 or self._var_w <= 0:
            return np.ones(4)
        jitter_px = np.sqrt(np.maximum(self._var / self._var_w, 0.0))
        return np.clip(jitter_px / thr - 1.0, 0.0, 1.0)


@register("imm", "causal interacting multiple models (held / moving damped-velocity Kalman filters); zero look-ahead")
def _make(cfg: SmoothingConfig, stream: Stream) -> IMMSmoother:
    return IMMSmoother(cfg, stream)
