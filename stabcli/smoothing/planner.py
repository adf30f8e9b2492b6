"""Crop-aware path planner: receding-horizon (model-predictive) smoothing, live.

At every frame the planner plans the virtual camera over a short horizon
and shows only the first planned frame (the receding horizon of
model-predictive control). The plan minimises, per axis,

    J = sum_k w3 (D^3 p)_k^2 + w2 (D^2 p)_k^2 + w1 (D p)_k^2   (jerk, acceleration, speed)
      + sum_k w0 (p_k - c_k)^2                                 (a small pull to the raw path)
      + wa (p_first - p_first^prev)^2                          (the previous plan's view of it)

where the differences reach back into the poses already *shown* (fixed, so
the plan joins them without a kink: the anchor of Liu et al., MeshFlow,
ECCV 2016, Eq. 4), subject to the crop window:

* hard on the frames already measured: ``|p_k - c_k| <= B_k``;
* soft (a quadratic penalty beyond it) on the predicted frames, whose raw
  path ``c_k = c_t + v dt (rho + rho^2 + ... + rho^k)`` comes from the
  velocity of a constant-velocity Kalman filter, damped by ``rho`` per frame
  so a pan that stops is not predicted to go on for the whole horizon.

So the planner sees the wall coming and starts following a move early and
smoothly, instead of running into the budget and letting the shake through
as a limiter that blends back to the raw path does.

The crop bound counts rotation and zoom (Grundmann et al., CVPR 2011,
Eq. 8): a corner ``q`` of the crop window maps into the source frame at
about ``q - t - theta J q - sigma q`` for a correction (t, theta, sigma), so
with the window's half-size (w', h') and the margins (m_x, m_y) every corner
stays inside when

    |t_x| + h' |theta| - w' sigma <= m_x,     |t_y| + w' |theta| - h' sigma <= m_y.

Angle and scale are planned first, each within a fixed share of the
margin; x and y then get what is left at every frame of their plan. The
pipeline's exact geometric check stays behind it as a safety net.

The budget is spent sparingly: the more of it the correction uses, the
shorter the plan's time constant (a bank of plans, one per strength), so a
walk's sway is followed more closely before the wall is reached.

With ``delay`` N (``--delay``) the last N frames are measured before a frame
is shown: the same problem, with N more hard-bounded, measured frames
after the one shown (a constrained fixed-lag smoother).

``planner-hp`` (the live default) keeps this machinery and changes the cost:
the planned path minus its own Gaussian low-pass, the jitter itself
(:func:`highpass_matrices`), over three Gaussian widths of shown history and
of plan, with x, y and the roll of the predicted frames from an autoregressive
model of the motion fitted as the stream goes (:mod:`.predict`; a fast damped
Kalman filter's position for the scale, a shot's first seconds and wherever
the model has lately predicted worse than that) and the
angle's share of the margin following the roll's share of the shake
(:data:`HIGHPASS`). The smooth cost above pays for a pan's speed and, given
the true future for its whole horizon, still did no better than with its own
prediction (replayed real clips, 300 frames: 1.53 against 1.52; the
high-pass planner: 3.96 with the true future, benchmarks/ceiling.py); the
high-pass cost is what a viewer and the quality metric see.

The problem is a small banded QP with a constant matrix (one per stream),
solved exactly by an active set (:mod:`.qp`): with no bound active a
frame costs one matrix product per axis.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from ..config import SmoothingConfig
from .base import Smoothed, Stream, register
from .kalman import KalmanSmoother
from .predict import MotionPredictor
from .qp import box_qp

#: Time constant (s) of the jitter envelope estimate.
JITTER_WINDOW_S = 1.0
#: The tube keeps at least this share of the budget, however large the jitter.
TUBE_MIN = 0.3

#: Strengths of the adaptive plan, as shares of its time constant.
ADAPT_LEVELS = (1.0, 0.75, 0.55, 0.4, 0.3, 0.22, 0.16, 0.12)

#: Shake (px RMS) below which the roll's share of the margin is not worth moving from its least.
ROLL_FLOOR_PX = 1.0

#: Widest Gaussian (frames) the high-pass planner plans with: its matrices grow with the square of
#: it (a 10 s --smoothing at 60 fps would be 1800 planned frames, 16 ms a frame); 24 frames is
#: --smoothing 1.6 s at 30 fps, 0.8 s at 60, and 145 planned frames.
MAX_HIGHPASS_SIGMA = 24.0

#: Most look-ahead ``--delay`` accepts (frames).
MAX_DELAY = 5


@dataclass(frozen=True)
class PlannerTuning:
    """Weights of the plan, in units of its time constant ``T`` (frames).

    Chosen by replaying the raw paths of the shared real clips and the samples
    through planner and crop limiter, and by the frequency response on sines
    (tests/test_planner.py): a pure jerk cost (gyroflow's weighting) planned over
    0.5 s rang at 0.5 Hz (gain 9); a 1 s horizon with acceleration and speed
    terms keeps the gain <= 1 from 0.1 to 15 Hz. Carrying the whole predicted
    velocity into the plan raised the gain to 1.4 at 0.3 Hz; half of it stays below 1.
    The anchor to the previous plan is off: the shown frames are already fixed
    in the differences (a hard anchor), and a soft one did not change the
    frequency response. Tried and dropped (path replay of the real clips, median
    jitter ratio, each below the kept design's): the shown history replaced by
    the plan's own (1.22), a tube around the filter's path as the only, hard
    bound (1.30), the plan clipped to the wall with the limiter behind it (1.34).
    """

    horizon_s: float = 1.0  # predicted frames planned after the newest measured one
    time_scale: float = 0.5  # T = time_scale * the smoothing time constant
    jerk: float = 1.0  # w3 = jerk * T^6, T the time constant in frames
    accel: float = 1.0  # w2 = accel * T^4
    speed: float = 10.0  # w1 = speed * T^2
    anchor: float = 0.0  # wa = anchor * T^2 (relative to the pull w0 = 1)
    soft: float = 1e3  # penalty beyond the predicted frames' bound, relative to w0
    rho: float = 0.85  # damping of the predicted velocity per frame
    velocity_tau_s: float = 0.4  # time constant of the Kalman filter giving the velocity
    velocity_gain: float = 0.5  # share of the estimated velocity carried into the prediction
    budget_share: float = 0.85  # share of the crop margin the plan may use (the rest: linearisation)
    rotation_share: float = 0.5  # most of the margin the angle may take
    scale_share: float = 0.15  # most of the margin the scale may take
    jitter_k: float = 2.0  # tube = budget - jitter_k * RMS jitter
    # Budget-adaptive strength: above adapt_lo of the budget used, the plan's time constant
    # steps down ADAPT_LEVELS as the use grows (at once; back over adapt_release_s). With it
    # the path replay went from median ratio 1.22 to 1.52 and no frame was cut back.
    adapt: bool = True
    adapt_lo: float = 0.2
    adapt_release_s: float = 0.5
    # The objective: "smooth" (jerk, acceleration and speed, above) or "highpass" (below).
    cost: str = "smooth"
    highpass_weight: float = 100.0  # W of the high-pass cost, relative to the pull w0 = 1
    highpass_speed: float = 0.0  # w1 = highpass_speed * T^2: a speed cost beside the high-pass
    # The speed cost measured from this share of a deliberate move's velocity (the slow filter's,
    # less a dead zone of speed_ref_deadzone frame widths / heights a second: sway stays shake).
    speed_ref_gain: float = 0.0
    speed_ref_deadzone: float = 0.03
    speed_ref_sustain_s: float = 1.0  # ... and no faster than the camera went over this long (a jolt is no pan)
    # ... nor than the camera will be moving this far ahead (s), by a quadratic fit to its last
    # speed_ref_fit_s (0: no such bound): a decelerating camera is not asked to be led.
    speed_ref_ahead_s: float = 0.0
    speed_ref_fit_s: float = 2.0
    centre_tau_s: float | None = None  # the prediction's own damped Kalman filter (None: the one above)
    rotation_adapt: bool = False  # the angle's share of the margin follows the roll's share of the shake
    rotation_share_max: float = 0.95  # ... up to this share (rotation_share is then the least)
    # The predicted frames' raw path: "hold" (the prediction filter's position, and velocity_gain of
    # its velocity) or "ar" (x, y and the roll from an autoregressive model of the motion, .predict).
    predictor: str = "hold"
    ar_history_s: float = 1.33  # past motion each AR prediction is made from
    ar_memory_s: float = 6.7  # the model's forgetting time
    ar_damping_s: float = 1.65  # predicted motion fades with this time constant
    ar_warmup_s: float = 2.0  # no AR prediction in the first seconds of a shot
    ar_check_s: float = 0.1  # the model's prediction this far ahead is checked against the held pose (0: no check)...
    ar_check_window_s: float = 0.33  # ... over about this long; where it lately did no better, the hold


#: The high-pass planner (``planner-hp``, the live default): the same machinery with the jitter
#: itself as the cost (see highpass_matrices). Chosen on the replayed real clips
#: (benchmarks/replay.py, median ratio at 100 / 300 frames) and the response on sines:
#: * x, y and the roll of the predicted frames come from an online autoregressive model of the
#:   motion (:class:`.predict.MotionPredictor`): a walk's bob and a hover's oscillation repeat
#:   and shake comes back, so it beats holding a pose on 10 of the 12 replayed clips, level on
#:   the other two (median 1.61 -> 1.72 at 300 frames; --delay 2: 1.77 -> 1.96; the roll's own
#:   ratio 1.57 -> 1.73; see .predict for its settings);
#: * otherwise (scale, the model's first 2 s, and as much as the model lately did no better
#:   than a held pose) the predicted frames hold the position of a fast (0.1 s) Kalman
#:   filter with a damped velocity, so the prediction itself never moves more than the camera:
#:   the plain constant-velocity filter of the smooth planner (0.4 s) carried its overshoot into
#:   the plan (response 1.10-1.18 at --smoothing 0.05-0.2 s). Holding the newest raw pose was
#:   steadier on the real clips (1.86 / 1.63 against 1.76 / 1.61) but let the shake of the newest
#:   frame into every plan: 13x less jitter on a 3 px synthetic shake, against 23x (kalman: 17x).
#:   A damped or full velocity in the prediction followed pans closer but moved 1.05-1.29x the
#:   camera near 0.2 Hz; local line fits and means of the last frames were less steady
#:   (1.55-1.71 against 1.75, tried on the x/y planner of benchmarks/ceiling.py). (These figures with the
#:   high-pass weight at 100.)
#: * the high-pass weight 1000 against the pull's 1, with a speed cost of 12: the pull to the
#:   newest raw pose leaks that frame's shake into the plan. Weight 100 (speed 3): 23x less
#:   jitter on the synthetic shake, 9.2x on the hovering drone, replay 1.76 / 1.61; weight 1000
#:   (speed 12): 72x, 17x, replay 1.69 / 1.61. The speed cost must grow with the weight: it keeps
#:   the response <= 0.999 for --smoothing 0.05-1 s at 30 and 60 fps (10 reached 1.001);
#: * the angle gets 20-95 % of the margin, as the roll's share of the shake: a fixed half of it
#:   took the translation's budget (1.58 against 1.67 at 300 frames for a fifth), a fixed fifth
#:   left a rolling camera's roll in (1.2x less roll instead of 12x);
#: * the speed cost is measured from a deliberate move's velocity (:meth:`PlannerSmoother._deliberate_velocity`):
#:   a 150 px/s pan at 1080p (1 px shake) trails by 0.40 s instead of 0.67 and is at most 17 px short
#:   of its stop after it instead of 40 (at 640x360, 60 px/s: 0.33 s against 0.43, 6 px against 11), the
#:   limiter cuts 1 frame of it instead of 18; replay level (1.716 -> 1.721 / 2.505 -> 2.507,
#:   pan_with_shake 6.38 -> 6.80); the response to sway of 3-60 px stays as it was (<= 0.999), but
#:   large slow sweeps went past their turns: +-150 px at 0.05 Hz 0.987 -> 1.005, up to 1.037 with a
#:   30 % crop. With a 30 % crop a 1080p pan trails 0.40 s instead of 0.70. A share of 1 or a 2 s dead
#:   zone trailed less (0.27 s) but moved up to 1.015x the camera on the 10 % crop's sweeps
#:   (``python benchmarks/pan_follow.py --modes "planner-hp,planner-hp{speed_ref_gain=0}" --crops 10,30``);
#: * ... and is no faster than the camera will be moving 1.5 s ahead (``speed_ref_ahead_s``, a
#:   quadratic fit to its last 2 s): the sweeps then stay <= 1 (worst 0.999 over +-50-300 px,
#:   0.02-0.2 Hz, 10 and 30 % crops, 640x360 and 1080p, 15-60 fps; ``--sweeps`` in pan_follow.py); the
#:   pan's lag is unchanged, it runs 14 px past the stop instead of 17 and is 20 px short of it just
#:   after instead of 17; replay level (1.721 -> 1.720 / 2.510 -> 2.512). Bounding the reference by the
#:   camera's velocity now (a fit ahead by 0 s) left 1.007-1.008; by the 0.1 s filter's damped velocity,
#:   no pan was followed any more (0.67 s); by the camera's gap to the plan, the lag grew to 0.47 s;
#:   fitted over 1 s instead of 2, the fit's noise trailed a pan one frame more (0.43 s);
#: * the tube of the predicted frames is the wall (a tube narrowed by the jitter, the smooth
#:   planner's, did nothing here) and no budget-driven strength bank: the cost itself follows pans.
HIGHPASS = PlannerTuning(cost="highpass", adapt=False, jitter_k=0.0, velocity_gain=0.0, budget_share=0.9,
                         rotation_share=0.2, scale_share=0.05, highpass_weight=1000.0, highpass_speed=12.0,
                         centre_tau_s=0.1, rotation_adapt=True, predictor="ar", speed_ref_gain=0.85,
                         speed_ref_ahead_s=1.5)


def _no_faster(v: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """``v`` no faster than ``bound`` per axis, and 0 where the two point opposite ways."""
    return np.where(np.sign(bound) == np.sign(v), np.sign(v) * np.minimum(np.abs(v), np.abs(bound)), 0.0)


def _diff(n: int, order: int) -> np.ndarray:
    """(n - order) x n matrix of ``order``-th differences."""
    d = np.eye(n)
    for _ in range(order):
        d = d[1:] - d[:-1]
    return d


def plan_matrices(n_vars: int, t_frames: float, tune: PlannerTuning) -> tuple[np.ndarray, np.ndarray]:
    """``M`` (n x n) and ``G`` (n x 3) of the plan: minimise 1/2 z'Mz - b'z with b = G h + w0 c + wa a e0.

    ``h`` is the last 3 shown poses (oldest first), ``z`` the planned poses.
    """
    n = 3 + n_vars
    M = np.zeros((n, n))
    for order, w in ((3, tune.jerk * t_frames**6), (2, tune.accel * t_frames**4), (1, tune.speed * t_frames**2)):
        if w > 0:
            D = _diff(n, order)
            M += w * D.T @ D
    Mzz = M[3:, 3:].copy()
    G = -M[3:, :3].copy()
    Mzz[np.diag_indices(n_vars)] += 1.0  # w0 = 1
    Mzz[0, 0] += tune.anchor * t_frames**2
    return Mzz, G


def gaussian_taps(t_frames: float) -> np.ndarray:
    """Normalised Gaussian of sigma ``t_frames``, radius 3 sigma."""
    radius = max(int(3 * t_frames), 1)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / t_frames) ** 2)
    return k / k.sum()


def highpass_matrices(n_vars: int, n_hist: int, t_frames: float, tune: PlannerTuning) -> tuple[np.ndarray, np.ndarray]:
    """``M`` and ``G`` of the high-pass plan over ``n_hist`` shown and ``n_vars`` planned poses.

    The cost is ``W sum_j (p_j - (g * p)_j)^2 + sum_k (p_k - c_k)^2``: the path
    minus its Gaussian low-pass (sigma ``t_frames``), the jitter as the quality
    metric (:func:`stabcli.metrics.highpass_residual`) measures it, over every
    frame whose kernel lies inside the window, plus ``highpass_speed`` times
    the squared speed. The high-pass of a steady pan is zero (a Gaussian
    passes a line unchanged), so the plan spends the budget on the shake, not
    on keeping up with deliberate motion; the small speed cost is what keeps
    the plan from carrying slow sway further than the camera (response <= 1),
    and the pull ``w0`` centres the plan in its tube.
    """
    k = gaussian_taps(t_frames)
    radius = len(k) // 2
    n = n_hist + n_vars
    rows = np.zeros((max(n - 2 * radius, 0), n))
    for i in range(len(rows)):
        rows[i, i:i + len(k)] -= k
        rows[i, i + radius] += 1.0
    rows *= np.sqrt(tune.highpass_weight)
    if tune.highpass_speed > 0:
        rows = np.vstack([rows, np.sqrt(tune.highpass_speed) * t_frames * _diff(n, 1)])
    A_hist, A_plan = rows[:, :n_hist], rows[:, n_hist:]
    M = A_plan.T @ A_plan + np.eye(n_vars)
    G = -A_plan.T @ A_hist
    return M, G


def speed_reference(n_vars: int, n_hist: int, t_frames: float, tune: PlannerTuning) -> np.ndarray:
    """The plan's linear term per px/frame of reference velocity (the speed cost measured from it)."""
    n = n_hist + n_vars
    return tune.highpass_speed * t_frames**2 * (_diff(n, 1)[:, n_hist:].T @ np.ones(n - 1))


class PlannerSmoother:
    """Receding-horizon planner; ``lag_frames`` = ``delay`` (0 = live)."""

    def __init__(self, cfg: SmoothingConfig, stream: Stream, delay: int = 0,
                 tune: PlannerTuning | None = None):
        if not 0 <= delay <= MAX_DELAY:
            raise ValueError(f"delay must be 0 to {MAX_DELAY} frames, not {delay}")
        self.tune = tune = tune or PlannerTuning()
        self.lag_frames = delay
        self.fps = stream.fps
        self.scale = stream.axis_px  # raw units -> px of apparent motion, per axis
        t_frames = max(tune.time_scale * cfg.time_constant_s * stream.fps, 1.0)
        self._bank = []
        self._speed_ref = None  # the high-pass plan's (speed_reference); the smooth plan has none
        if tune.cost == "highpass":
            # Plan far enough ahead that the newest frame's own kernel is inside the window,
            # and remember as much of the shown path as the oldest cost row reaches back.
            t_frames = min(t_frames, MAX_HIGHPASS_SIGMA)
            radius = len(gaussian_taps(t_frames)) // 2
            self.horizon = max(2 * radius, delay + 1)
            self.n_vars = delay + 1 + self.horizon
            self.n_hist = 2 * radius
            M, G = highpass_matrices(self.n_vars, self.n_hist, t_frames, tune)
            self._bank.append((M, G, np.linalg.inv(M)))
            self._speed_ref = speed_reference(self.n_vars, self.n_hist, t_frames, tune)
        else:
            self.horizon = max(4, round(tune.horizon_s * stream.fps))
            self.n_vars = delay + 1 + self.horizon
            self.n_hist = 3
            # One plan per strength: full, then less smoothing as the budget fills (see _strength).
            for f in (ADAPT_LEVELS if tune.adapt else (1.0,)):
                M, G = plan_matrices(self.n_vars, max(f * t_frames, 1.0), tune)
                self._bank.append((M, G, np.linalg.inv(M)))
        self.M, self.G, self.M_inv = self._bank[0]
        self._usage = 0.0
        self.wa = tune.anchor * t_frames**2
        self.ws = tune.soft
        # Damped-velocity prediction: offsets sum_{j<=k} rho^j for k = 1..horizon (+ delay, at a flush).
        self._ramp = np.cumsum(tune.rho ** np.arange(1, self.n_vars + 1))
        self.size = stream.size
        self._zoom = None
        self.follow_zoom(stream.zoom)
        self._kf = KalmanSmoother(replace(cfg, time_constant_s=tune.velocity_tau_s), stream.fps, self.scale,
                                  velocity_memory=None)
        # The prediction's own filter (planner-hp): fast and damped. The slow one above stays the
        # judge of what is jitter (the steady gate, the jitter envelope, the roll's share): a 0.1 s
        # filter follows slow sway and would take it for intended motion.
        self._centre_kf = None if tune.centre_tau_s is None else KalmanSmoother(
            replace(cfg, time_constant_s=tune.centre_tau_s), stream.fps, self.scale, velocity_memory=1.0)
        self._dt = 1.0 / stream.fps
        self._predictor = None
        if tune.predictor == "ar":
            self._predictor = MotionPredictor(
                order=max(4, round(tune.ar_history_s * stream.fps)), axes=3,
                forget=float(np.exp(-self._dt / tune.ar_memory_s)),
                damping=float(np.exp(-self._dt / tune.ar_damping_s)), warmup=round(tune.ar_warmup_s * stream.fps),
                # Checked no further ahead than the plan looks (120 fps with a 0.03 s --smoothing plans
                # 10 frames): a check the plan never fills would leave the model unused.
                check=min(max(1, round(tune.ar_check_s * stream.fps)), self.horizon) if tune.ar_check_s > 0 else 0,
                check_forget=float(np.exp(-self._dt / tune.ar_check_window_s)))
        elif tune.predictor != "hold":
            raise ValueError(f"unknown planner predictor {tune.predictor!r}")
        self._n = 0  # frames pushed
        # The newest raw x/y poses (px) over speed_ref_sustain_s (how far the camera really went lately)
        # or speed_ref_fit_s (where it is heading), whichever is longer.
        self._sustain = max(1, round(tune.speed_ref_sustain_s * stream.fps))
        fit = round(tune.speed_ref_fit_s * stream.fps) if tune.speed_ref_ahead_s > 0 else 0
        self._recent: deque = deque(maxlen=max(self._sustain, fit) + 1)
        self._ahead_fit = np.zeros(0)  # weights of _recent giving the camera's velocity speed_ref_ahead_s ahead
        self._next_out = 0
        self._shot_start = 0  # index of the current shot's first frame
        self._emitted = np.zeros(4)  # the newest frame's path as sent out
        self._raw: deque = deque()  # raw poses (px units) not shown yet, oldest first, with KF info
        self._shown: deque = deque(maxlen=self.n_hist)  # last shown poses, px units, oldest first
        self._plan: np.ndarray | None = None  # previous plan (n_vars x 4), px units
        self._active = np.zeros((4, self.n_vars), dtype=np.int8)
        self._cut = True
        self._var = np.zeros(4)
        self._var_w = 0.0
        self._weight = np.ones(4)

    # ------------------------------------------------------------------ contract

    def reset(self, raw: np.ndarray) -> None:
        self._cut = True

    def push(self, raw: np.ndarray, dt_s: float) -> list[Smoothed]:
        raw = np.asarray(raw, float)
        out: list[Smoothed] = []
        if self._cut:
            # A new shot: the old one's frames are final now, planned with what they have.
            out += self._drain()
            self._shot_start = self._n  # what is shown of the old shot is no history of this one
            self._kf.reset(raw)
            if self._centre_kf is not None:
                self._centre_kf.reset(raw)
            self._shown.clear()
            self._recent.clear()
            self._shown.extend([raw * self.scale] * self.n_hist)
            self._plan = None
            self._active[:] = 0
            self._cut = False
            if self._predictor is not None:
                self._predictor.reset()
            sm = Smoothed(self._n, raw.copy(), np.ones(4), np.zeros(4))
        else:
            sm = self._kf.push(raw, dt_s)[0]
            if self._centre_kf is not None:
                self._centre_kf.push(raw, dt_s)
        raw_px, centre = raw * self.scale, self._kf.position * self.scale
        # Jitter envelope: RMS distance of the raw path from the filter's, per axis (px).
        b = min(1.0, self._dt / JITTER_WINDOW_S)
        self._var += b * ((raw_px - centre) ** 2 - self._var)
        self._var_w += b * (1.0 - self._var_w)
        self._weight = self._kf.steady_weight()
        ahead = centre if self._centre_kf is None else self._centre_kf.position * self.scale
        if self._predictor is not None:
            self._predictor.observe(raw_px, fallback=ahead)  # judged against the pose the plan holds without it
        self._raw.append((raw_px, ahead, sm.gain, sm.innovation, raw))
        self._recent.append(raw_px[:2].copy())
        self._n += 1
        if len(self._raw) > self.lag_frames:
            out.append(self._emit())
        return out

    def flush(self) -> list[Smoothed]:
        return self._drain()

    def applied(self, index: int, shown: np.ndarray, usage: float) -> None:
        if index == self._next_out - 1 and index >= self._shot_start and self._shown:
            shown = np.asarray(shown, float)
            if not np.allclose(shown, self._emitted, rtol=1e-12, atol=1e-9):  # the limiter cut it
                self._shown[-1] = shown * self.scale

    def follow_zoom(self, zoom: float) -> None:
        """Plan inside the crop of ``zoom`` from the next frame on (the limiter's, under ``--max-zoom``)."""
        z = max(float(zoom), 1.0)
        if z == self._zoom:
            return
        self._zoom = z
        # Crop geometry (centred): half-size of the window and the margins, px.
        w, h = self.size
        self.half = np.array([w, h]) / (2 * z)
        margin = np.array([w, h]) / 2 * (1 - 1 / z) * self.tune.budget_share
        self.margin = margin
        # Angle and scale boxes (raw units): their share of the tighter axis' margin.
        self.box_a_all = min(margin[0] / self.half[1], margin[1] / self.half[0])  # the whole margin, as an angle
        self.box_a = self.tune.rotation_share * self.box_a_all
        self.box_s = self.tune.scale_share * min(margin[0] / self.half[0], margin[1] / self.half[1])
        self.cropped = z > 1.0

    # ------------------------------------------------------------------ planning

    def _drain(self) -> list[Smoothed]:
        out = []
        while self._raw:
            out.append(self._emit())
        return out

    def _targets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw path (measured, then predicted), centre of the tube, and the hard mask, per planned frame."""
        m = len(self._raw)
        n = self.n_vars
        c = np.empty((n, 4))
        centre = np.empty((n, 4))
        c[:m] = [r[0] for r in self._raw]
        centre[:m] = [r[1] for r in self._raw]
        v = self.tune.velocity_gain * self._kf.velocity * self.scale * self._dt  # px per frame
        c[m:] = centre[m:] = centre[m - 1] + self._ramp[: n - m, None] * v
        ahead = None
        # What the trace shows of it: NaN with no model, 0 while it is not followed (warm-up, uncropped).
        self._followed = np.full(4, np.nan)
        if self._predictor is not None:
            self._followed[:3] = 0.0
        # x, y and the roll, each within what its crop bound allows. Uncropped there is no bound to
        # plan inside and a limit of 0 would pull the plan to the newest (shaky) pose: hold there.
        if self._predictor is not None and self.cropped:
            ahead = self._predictor.predict(n - m, np.r_[self.margin, self._angle_box() * self.scale[2]])
        if ahead is not None:
            # Where the motion model says, from the newest measured pose, as far as its recent
            # predictions earned it: a pan's start, which a model fitted to shake takes for shake
            # coming back, is planned from the held pose (without the check, the first second of a
            # slow pan was shakier than the camera: 1.7 px against 1.3).
            trust = self._followed[:3] = self._predictor.trust
            c[m:, :3] = centre[m:, :3] = centre[m:, :3] + trust * (c[m - 1, :3] + ahead - centre[m:, :3])
        hard = np.zeros(n, dtype=bool)
        hard[:m] = True
        return c, centre, hard

    def _emit(self) -> Smoothed:
        c, centre, hard = self._targets()
        # Last frame's active bounds, one frame on: the warm start of this frame's.
        self._active[:, :-1] = self._active[:, 1:].copy()
        self._active[:, -1] = 0
        raw_px, _, gain, innov, raw = self._raw.popleft()
        idx, self._next_out = self._next_out, self._next_out + 1
        z = self._solve(c, centre, hard)
        self._plan = z
        # The history is the plan itself, not the output the steady gate blended towards the raw
        # pose: fed back, a partial blend on slow sway moved up to 1.3x the camera. Where the limiter
        # changes the frame, applied() puts what was really shown in its place.
        self._shown.append(z[0].copy())
        # From the raw pose itself, not raw_px / scale: a steady axis (weight 0) is passed through exactly.
        path = raw + self._weight * (z[0] - raw_px) / self.scale
        self._emitted = path
        return Smoothed(idx, path, gain, innov, kept=self._kept(z[0], raw_px), trust=self._followed.copy())

    def _kept(self, planned: np.ndarray, raw_px: np.ndarray) -> float:
        """Share of the unbounded plan's correction (x, y) of the frame shown that the crop bounds let through
        (the frame's own, or those of the frames after it, which the plan bends towards in advance)."""
        wanted = float(np.hypot(*(self._free[:2] - raw_px[:2])))
        got = float(np.hypot(*(planned[:2] - raw_px[:2])))
        return min(1.0, got / wanted) if wanted > 1e-9 else 1.0

    def _strength(self, c0: np.ndarray) -> None:
        """Pick the plan's strength from how much of the budget the correction uses."""
        if len(self._bank) == 1 or self._plan is None:
            return
        wall = np.maximum(self.margin, 1e-6)
        u = float(np.max(np.abs(self._shown[-1][:2] - self._last_c0[:2]) / wall))
        rel = 1.0 / max(self.tune.adapt_release_s * self.fps, 1.0)
        self._usage = u if u > self._usage else self._usage + rel * (u - self._usage)
        x = np.clip((self._usage - self.tune.adapt_lo) / (1.0 - self.tune.adapt_lo), 0.0, 1.0)
        level = int(round(x * (len(self._bank) - 1)))
        self.M, self.G, self.M_inv = self._bank[level]
        self._level = level

    def _deliberate_velocity(self) -> np.ndarray:
        """The x/y velocity (px per frame) the speed cost is measured from: a pan's, not the shake's.

        Measured from zero, the speed cost that keeps the plan from carrying slow sway further than
        the camera also held a pan back to the crop's edge (a 150 px/s pan at 1080p trailed by
        0.67 s and ran 40 px past its stop). Only the part of the slow filter's velocity that would
        cross ``speed_ref_deadzone`` of the frame in a second counts (3 %: the default crop's margin
        in 1.5 s, whatever the crop): sway and shake are slower than that or too fast for the slow
        filter, so the response to them stays <= 1. (A dead zone scaled with the margin left a
        large crop's pans trailing by 0.7 s.) Nor more than the camera's mean velocity over the last
        ``speed_ref_sustain_s``: without that bound the jolts of `car_speedbumps` read as pans and its
        independent jitter score rose 22 % (23.5 -> 28.7 px; 25.7 with it), the stabilizer's own
        path level. Nor, with ``speed_ref_ahead_s``, more than the camera's velocity that far ahead,
        extrapolated by a quadratic fit to its last ``speed_ref_fit_s``: the slow filter's velocity
        lags the camera's, so at the turn of a large slow sweep it still asked the plan to go on
        while the camera was already turning back, and the plan led it (+-300 px at 0.1 Hz with a
        30 % crop in 640x360 moved 1.034x the camera). The fit fades the reference while the camera
        decelerates, before it turns; on a steady pan it is the pan's velocity and changes nothing
        but its noise (fitted over 1 s instead of 2, that noise trailed a pan by one frame more).
        """
        v = self._kf.velocity[:2] * self.scale[:2]  # px/s
        if len(self._recent) > 1:
            # A speed bump's jolt moves the filter as fast as a pan, and is back within the second:
            # only as fast as the camera went over the last second, in the same direction, counts.
            k = min(len(self._recent) - 1, self._sustain)
            v = _no_faster(v, (self._recent[-1] - self._recent[-1 - k]) / (k * self._dt))
        if self.tune.speed_ref_ahead_s > 0 and len(self._recent) > 3:
            if len(self._ahead_fit) != len(self._recent):
                # Least-squares quadratic in the poses' age (s, 0 the newest), differentiated at
                # speed_ref_ahead_s: one fixed weight vector per window length.
                age = (np.arange(len(self._recent)) - (len(self._recent) - 1)) * self._dt
                fit = np.linalg.pinv(np.stack([np.ones_like(age), age, age**2], 1))
                self._ahead_fit = np.array([0.0, 1.0, 2.0 * self.tune.speed_ref_ahead_s]) @ fit
            v = _no_faster(v, self._ahead_fit @ np.asarray(self._recent))
        v0 = self.tune.speed_ref_deadzone * np.asarray(self.size, float)
        return self.tune.speed_ref_gain * np.sign(v) * np.maximum(np.abs(v) - v0, 0.0) * self._dt

    def _angle_box(self) -> float:
        """The angle's share of the margin (raw units): fixed, or, with ``rotation_adapt``, as large as
        the roll's share of the shake at the frame's corners (between ``rotation_share`` and
        ``rotation_share_max``), so a camera that mostly rolls gets its roll taken out while one that
        mostly sways keeps its margin for the sway (the quality metric, like a viewer, sees the sway)."""
        if not self.tune.rotation_adapt:
            return self.box_a
        roll = np.sqrt(self._var[2] / max(self._var_w, 1e-9))  # px at the corners
        sway = np.sqrt(self._var[:2].max() / max(self._var_w, 1e-9))
        # The floor: estimation noise on a steady camera (a few tenths of a px) sets no share.
        share = roll / (roll + sway + ROLL_FLOOR_PX)
        return float(np.clip(share, self.tune.rotation_share, self.tune.rotation_share_max)) * self.box_a_all

    def _solve(self, c: np.ndarray, centre: np.ndarray, hard: np.ndarray) -> np.ndarray:
        self._strength(c[0])
        self._last_c0 = c[0].copy()
        hist = np.array(self._shown)  # n_hist x 4
        anchor = self._plan[1] if self._plan is not None else c[0]
        b = self.G @ hist + c
        b[0] += self.wa * anchor
        if self.tune.speed_ref_gain and self._speed_ref is not None:
            b[:, :2] += np.outer(self._speed_ref, self._deliberate_velocity())
        z = self.M_inv @ b
        self._free = z[0].copy()  # the plan's first frame with no crop bound, for _kept
        if not self.cropped:
            return z
        jitter = self.tune.jitter_k * np.sqrt(self._var / max(self._var_w, 1e-9))
        n = self.n_vars
        box = np.empty((n, 4))
        box[:, 2] = self._angle_box() * self.scale[2]
        box[:, 3] = self.box_s * self.scale[3]
        # Angle and scale first, each in its own box; x and y in what they leave.
        for axis in (2, 3, 0, 1):
            if axis == 0:
                theta = np.abs(z[:, 2] - c[:, 2]) / self.scale[2]
                sigma = (z[:, 3] - c[:, 3]) / self.scale[3]
                box[:, 0] = np.maximum(self.margin[0] - self.half[1] * theta + self.half[0] * sigma, 0.0)
                box[:, 1] = np.maximum(self.margin[1] - self.half[0] * theta + self.half[1] * sigma, 0.0)
            wall = box[:, axis]
            # The tube: the budget left after the jitter. The raw path of a predicted frame will
            # be off its prediction by about the jitter; a plan inside the tube there will not
            # have to follow the shake to stay inside the frame when that frame comes.
            tube = np.maximum(wall - jitter[axis], TUBE_MIN * wall)
            # Measured frames: the wall itself, hard. Predicted ones: the tube, soft.
            half = np.where(hard, wall, tube)
            lo, hi = c[:, axis] - half, c[:, axis] + half
            col = z[:, axis]
            if (col >= lo).all() and (col <= hi).all():
                self._active[axis] = 0  # the unconstrained plan fits: it is the optimum
                continue
            z[:, axis], self._active[axis] = box_qp(self.M_inv, b[:, axis], lo, hi, hard, self.ws,
                                                    start=self._active[axis])
        return z


@register("planner", "crop-aware receding-horizon path planner; zero look-ahead, or --delay N frames (0-5)")
def _make(cfg: SmoothingConfig, stream: Stream) -> PlannerSmoother:
    return PlannerSmoother(cfg, stream, cfg.delay_frames)


@register("planner-hp", "crop-aware receding-horizon planner minimising the path's high-pass (jitter); "
                        "zero look-ahead, or --delay N frames (0-5)")
def _make_hp(cfg: SmoothingConfig, stream: Stream) -> PlannerSmoother:
    return PlannerSmoother(cfg, stream, cfg.delay_frames, HIGHPASS)
