"""Where the camera goes next: an autoregressive model of its motion, refitted every frame.

A live planner plans frames that are not measured yet, so it needs their raw
pose. Holding the newest pose says "the camera stops here", and a hand-held,
walking or vehicle camera does not stop: its bob repeats at the gait's 1-2 Hz,
a hovering drone oscillates, and shake pulls back towards the intended path.
A linear autoregressive (AR) model of the frame-to-frame motion learns both
from the last seconds of the stream: each new motion is regressed on the
``order`` before it by recursive least squares with exponential forgetting
(Haykin, *Adaptive Filter Theory*, ch. 10), one model per axis (the planner
models x, y and the roll, in px at the frame's corners), and the model is run
forward over the plan's horizon.

On the replayed real clips (benchmarks/replay.py, first 300 frames, x/y ratio,
median / geometric mean) the high-pass planner as shipped (x, y and the roll
modelled, the check below) keeps less shake with this prediction than with the
held pose on 10 of the 12 clips (foreman and handheld_violent_blur level):
1.61 / 2.23 -> 1.72 / 2.51; with ``--delay 2`` 1.77 / 2.51 -> 1.96 / 2.91; the
roll's own ratio 1.57 -> 1.73 (``--delay 2`` 1.74 -> 1.96). Kept from the
tries (x and y modelled, no check): 1.33 s of history (1 s: 1.72 / 2.42, 2 s:
1.74 / 2.49 and four times the cost at 60 fps), the predicted motion fading
with a 1.65 s time constant (1 s: 1.70, 3 s: 1.71) and held within the crop
margin (the roll: within the angle's share of it; twice the margin: 1.57), a
memory of 6.7 s (3 s: 1.71), no prediction in the first 2 s of a shot (1.71 /
2.53 so).

The check: a model fitted to shake takes the start of a pan for shake that
will come back, and a plan built on that jerks (a slow pan's first two
seconds came out shakier than the camera: 1.7 px against 1.3). So every
prediction is scored when it comes due, 0.1 s on, against what the planner
would have held without it (a fast Kalman filter's position), and the planner
follows the model only as far as it has lately done as well
(:attr:`MotionPredictor.trust`: 1 where its mean squared error over about
0.33 s was at most the hold's, 0 where it was twice the hold's or more, a ramp
between). That costs little where the model is right (x/y modelled: 1.705 /
2.50 against 1.708 / 2.53; --delay 2 1.96 / 2.90 against 1.97 / 2.93) and brings
the pan's start down to 0.70 px (the held pose alone: 0.43). Demanding that
the model beat the hold by 1.3 times cost more (1.70 / 2.48; --delay 2
1.94 / 2.86; on the real benchmark 0.1 on two clips) for 0.54 px there.
Scaling by the error ratio itself (trust = 1 - model / hold) lost more
(1.64-1.66); taking the mean motion out before the fit (so a pan is no motion
to the model) lost too (1.64).
"""

from __future__ import annotations

from collections import deque

import numpy as np

#: Largest trace of a model's inverse correlation matrix: with forgetting and no motion (a tripod
#: feed) it would grow by 1 / forget every frame until it overflows ("covariance wind-up").
MAX_TRACE = 1e6
#: Prior variance of the AR weights at the start of a shot (large: the data decide at once).
PRIOR = 100.0


class MotionPredictor:
    """Online AR model of the frame-to-frame motion of ``axes`` path axes (px units).

    Parameters
    ----------
    order : int
        Past motions each prediction is made from.
    axes : int
        Number of path axes modelled (the first ``axes`` of the pose).
    forget : float
        RLS forgetting factor per frame (``exp(-dt / memory)``).
    damping : float
        Each predicted motion ``k`` frames ahead is scaled by ``damping ** k``: the model is
        trusted less the further it runs on its own predictions.
    warmup : int
        Frames of a shot seen before the model predicts at all.
    check : int
        Frames ahead at which the model's predictions are checked against what came (0: never).
    check_forget : float
        Forgetting factor per frame of the running check.
    trust_band : (float, float)
        :attr:`trust` is 0 where the fallback's mean squared check error is under the first
        share of the model's, 1 from the second on (the model doing as well as the fallback),
        and a ramp between.
    """

    def __init__(self, order: int, axes: int, forget: float, damping: float, warmup: int,
                 check: int = 0, check_forget: float = 0.9, trust_band: tuple[float, float] = (0.5, 1.0)):
        self.order, self.axes = int(order), int(axes)
        self.forget, self.damping, self.warmup = float(forget), float(damping), int(warmup)
        self.check, self.check_forget = int(check), float(check_forget)
        self.trust_band = (float(trust_band[0]), float(trust_band[1]))
        self.reset()

    def reset(self) -> None:
        """Forget the shot: a new one starts from no model."""
        p, a = self.order, self.axes
        self._w = np.zeros((a, p))  # AR weights per axis, newest lag first
        self._P = np.tile(PRIOR * np.eye(p), (a, 1, 1))
        self._hist = np.zeros((a, p))  # past motions, newest first
        self._last: np.ndarray | None = None
        self._seen = 0  # motions observed in this shot
        # The check: (pose, the caller's fallback, the model's offset `check` frames on) for the
        # last frames, and the running squared errors of the fallback and of the model. (Waiting
        # for a window of judged predictions before trusting any cost 0.5 % of the replay's mean
        # and moved a clip near the median from 1.70 to 1.67; the first verdicts are left to count.)
        self._checks: deque = deque()
        self._err = np.zeros((2, self.axes))
        self.trust = np.zeros(self.axes) if self.check else np.ones(self.axes)
        """Per axis, 0-1: how far the model's prediction is to be followed rather than the
        caller's fallback (always 1 with no check)."""

    def observe(self, pose: np.ndarray, fallback: np.ndarray | None = None) -> None:
        """Take the newest measured pose (px units; only the first ``axes`` are used).

        ``fallback`` is where the caller would put the camera's coming frames without the
        model (default: the pose itself held); :attr:`trust` says how much better the model
        has lately done than that.
        """
        pose = np.asarray(pose, float)[: self.axes]
        if not np.isfinite(pose).all():
            return  # nothing to learn from; one NaN in the weights would end every prediction of the shot
        if self._last is not None:
            d = pose - self._last
            if self._seen >= self.order:  # a full history to regress on
                self._update(self._hist, d)
            self._hist = np.concatenate([d[:, None], self._hist[:, :-1]], axis=1)
            self._seen += 1
        self._last = pose.copy()
        if self.check:
            self._judge(pose, pose if fallback is None else np.asarray(fallback, float)[: self.axes])

    def _judge(self, pose: np.ndarray, fallback: np.ndarray) -> None:
        """Score the prediction made ``check`` frames ago against where the camera went."""
        self._checks.append([pose.copy(), fallback.copy(), None])
        if len(self._checks) <= self.check:
            return
        then, held, guess = self._checks.popleft()
        if guess is None:
            return
        e = np.stack([(pose - held) ** 2, (pose - then - guess) ** 2])
        self._err = self.check_forget * self._err + (1.0 - self.check_forget) * e
        ratio = self._err[0] / np.maximum(self._err[1], 1e-12)
        lo, hi = self.trust_band
        self.trust = np.clip((ratio - lo) / (hi - lo), 0.0, 1.0)

    def _update(self, x: np.ndarray, y: np.ndarray) -> None:
        """One RLS step per axis: regress motion ``y`` on the past motions ``x``."""
        for a in range(self.axes):  # per axis with np.dot: a third of the time of batched einsums here
            P, xa = self._P[a], x[a]
            Px = P @ xa
            k = Px / (self.forget + xa @ Px)
            self._w[a] += k * (y[a] - self._w[a] @ xa)
            P -= np.outer(k, Px)
            P += P.T  # keep it symmetric against rounding
            P *= 0.5
            # Forget only while the matrix is bounded: with no motion to learn from (a tripod) it
            # would grow by 1 / forget every frame until it overflowed.
            if np.trace(P) < MAX_TRACE:
                P /= self.forget

    @property
    def ready(self) -> bool:
        return self._seen >= max(self.warmup, self.order + 1)

    def predict(self, steps: int, limit: np.ndarray) -> np.ndarray | None:
        """Predicted offsets from the newest pose for the next ``steps`` frames, ``(steps, axes)``,
        each within ``+-limit`` (per axis); None while the model is still warming up.

        The first call after an :meth:`observe` also files the prediction ``check`` frames
        ahead for the check (so ask for at least ``check`` steps).
        """
        if not self.ready or steps <= 0:
            return None
        fade = np.cumprod(np.full(steps, self.damping))
        # The model run forward on its own output, from the past motions (newest first); for all
        # axes at once. A loop in numpy, not scipy's lfilter: scipy.signal alone took a second
        # to import at every start of the command.
        w, hist = self._w, self._hist.copy()
        motion = np.empty((steps, self.axes))
        for n in range(steps):
            motion[n] = np.einsum("ij,ij->i", w, hist)
            hist[:, 1:] = hist[:, :-1]
            hist[:, 0] = motion[n]
        out = np.cumsum(fade[:, None] * motion, axis=0)
        if not np.isfinite(out).all():
            return None  # a fit unstable enough to overflow over the horizon: hold until it refits
        out = np.clip(out, -np.asarray(limit, float), np.asarray(limit, float))
        if self.check and steps >= self.check and self._checks and self._checks[-1][2] is None:
            self._checks[-1][2] = out[self.check - 1].copy()  # the newest pose's prediction, to be judged
        return out
