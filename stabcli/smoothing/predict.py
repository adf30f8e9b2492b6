"""Where the camera goes next: an autoregressive model of its motion, refitted every frame.

A live planner plans frames that are not measured yet, so it needs their raw
pose. Holding the newest pose says "the camera stops here", and a hand-held,
walking or vehicle camera does not stop: its bob repeats at the gait's 1-2 Hz,
a hovering drone oscillates, and shake pulls back towards the intended path.
A linear autoregressive (AR) model of the frame-to-frame motion learns both
from the last seconds of the stream: each new motion is regressed on the
``order`` before it by recursive least squares with exponential forgetting
(Haykin, *Adaptive Filter Theory*, ch. 10), one model per axis, and the model
is run forward over the plan's horizon.

On the replayed real clips (benchmarks/replay.py, 300 frames) the high-pass
planner with this prediction keeps less shake on every one of the 12 clips
than with the held pose (median ratio 1.61 -> 1.74); ``--delay 2`` gains as
much (1.77 -> 1.97). Kept from the tries: 1.3 s of history (0.7 s: 1.71,
2 s: 1.69), the predicted motion damped with a 1.65 s time constant and
clipped to the crop margin (twice the margin: 1.57, the margin is all a plan
can use), a memory of about 7 s (2 or 13 s made no difference), and no
prediction for the first 2 s of a shot (an AR model fitted on a few frames
predicts noise).
"""

from __future__ import annotations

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
    """

    def __init__(self, order: int, axes: int, forget: float, damping: float, warmup: int):
        self.order, self.axes = int(order), int(axes)
        self.forget, self.damping, self.warmup = float(forget), float(damping), int(warmup)
        self.reset()

    def reset(self) -> None:
        """Forget the shot: a new one starts from no model."""
        p, a = self.order, self.axes
        self._w = np.zeros((a, p))  # AR weights per axis, newest lag first
        self._P = np.tile(PRIOR * np.eye(p), (a, 1, 1))
        self._hist = np.zeros((a, p))  # past motions, newest first
        self._last: np.ndarray | None = None
        self._seen = 0  # motions observed in this shot

    def observe(self, pose: np.ndarray) -> None:
        """Take the newest measured pose (px units; only the first ``axes`` are used)."""
        pose = np.asarray(pose, float)[: self.axes]
        if self._last is not None:
            d = pose - self._last
            if self._seen >= self.order:  # a full history to regress on
                self._update(self._hist, d)
            self._hist = np.concatenate([d[:, None], self._hist[:, :-1]], axis=1)
            self._seen += 1
        self._last = pose.copy()

    def _update(self, x: np.ndarray, y: np.ndarray) -> None:
        """One RLS step per axis: regress motion ``y`` on the past motions ``x``."""
        Px = np.einsum("aij,aj->ai", self._P, x)
        k = Px / (self.forget + np.einsum("ai,ai->a", x, Px))[:, None]
        self._w += k * (y - np.einsum("ai,ai->a", self._w, x))[:, None]
        P = self._P - k[:, :, None] * Px[:, None, :]
        P = 0.5 * (P + P.transpose(0, 2, 1))  # keep it symmetric against rounding
        # Forget only while the matrix is bounded: with no motion to learn from it would only grow.
        grow = np.trace(P, axis1=1, axis2=2) < MAX_TRACE
        P[grow] /= self.forget
        self._P = P

    @property
    def ready(self) -> bool:
        return self._seen >= max(self.warmup, self.order + 1)

    def predict(self, steps: int, limit: np.ndarray) -> np.ndarray | None:
        """Predicted offsets from the newest pose for the next ``steps`` frames, ``(steps, axes)``,
        each within ``+-limit`` (per axis); None while the model is still warming up."""
        if not self.ready or steps <= 0:
            return None
        limit = np.asarray(limit, float)
        h = self._hist.copy()
        out = np.empty((steps, self.axes))
        acc = np.zeros(self.axes)
        gain = 1.0
        for j in range(steps):
            # Each step at most the limit: an unstable fit must not run off to overflow.
            nxt = np.clip(np.einsum("ai,ai->a", self._w, h), -limit, limit)
            h = np.concatenate([nxt[:, None], h[:, :-1]], axis=1)
            gain *= self.damping
            acc = acc + gain * nxt
            out[j] = acc
        if not np.isfinite(out).all():
            return None
        return np.clip(out, -limit, limit)
