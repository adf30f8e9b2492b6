"""The planner's motion model: it predicts what repeats, pulls shake back, and never runs away."""

from dataclasses import replace

import numpy as np
import pytest

from stabcli.config import SmoothingConfig
from stabcli.metrics import highpass_residual
from stabcli.smoothing.base import Stream
from stabcli.smoothing.planner import HIGHPASS, PlannerSmoother
from stabcli.smoothing.predict import MAX_TRACE, MotionPredictor

FPS = 30.0
WIDE = np.array([1e6, 1e6])  # a limit that never binds


def model(warmup=60):
    """The model as planner-hp builds it at 30 fps."""
    return MotionPredictor(order=round(HIGHPASS.ar_history_s * FPS), axes=2,
                           forget=float(np.exp(-1 / FPS / HIGHPASS.ar_memory_s)),
                           damping=float(np.exp(-1 / FPS / HIGHPASS.ar_damping_s)), warmup=warmup)


def prediction_error(path, ahead, start):
    """RMS error of the model's ``ahead``-frame prediction against holding the newest pose, from ``start`` on."""
    m, e_model, e_hold = model(), 0.0, 0.0
    for i in range(len(path) - ahead):
        m.observe(path[i])
        guess = m.predict(ahead, WIDE)
        if i >= start:
            moved = path[i + ahead] - path[i]
            e_hold += (moved**2).sum()
            e_model += ((moved - guess[-1]) ** 2).sum()
    return np.sqrt(e_model / e_hold)


def test_a_walking_bob_is_predicted_half_a_second_ahead():
    """Gait repeats: after a few seconds the model knows where the bob goes (0.16 of the hold's error)."""
    t = np.arange(300) / FPS
    rng = np.random.default_rng(0)
    path = np.stack([10 * np.sin(2 * np.pi * 1.5 * t) + 40 * t, 6 * np.sin(2 * np.pi * 3 * t + 1)], 1)
    path += rng.normal(0, 0.3, path.shape)
    assert prediction_error(path, 15, start=150) < 0.3


def test_shake_around_a_fixed_point_is_predicted_to_come_back():
    """White shake: the newest pose is the worst guess of the next ones; the model pulls towards
    the mean (0.36 of the hold's distance to it)."""
    path = np.random.default_rng(2).normal(0, 3, (600, 2))
    m, e_model, e_hold = model(), 0.0, 0.0
    for i in range(590):
        m.observe(path[i])
        guess = m.predict(10, WIDE)
        if i >= 200:
            e_hold += (path[i] ** 2).sum()
            e_model += ((path[i] + guess[-1]) ** 2).sum()
    assert np.sqrt(e_model / e_hold) < 0.6


def test_no_prediction_until_warm_and_none_after_a_reset():
    """60 motions (61 poses) before the first prediction; none again after a reset (a new shot)."""
    m = model(warmup=60)
    for i in range(61):
        assert m.predict(10, WIDE) is None
        m.observe(np.array([i, 0.0]))
    assert m.predict(10, WIDE) is not None
    m.reset()
    assert m.predict(10, WIDE) is None


def test_a_still_camera_does_not_wind_up():
    """With forgetting and no motion, the inverse correlation grows by 1/forget a frame (e^30 in
    the 3 minutes at 30 fps this runs; it would overflow after about 80): it is held at its cap,
    and the first motion after it predicts finitely."""
    m = model()
    for _ in range(6000):
        m.observe(np.zeros(2))
    assert np.all(np.trace(m._P, axis1=1, axis2=2) <= MAX_TRACE / m.forget + 1e-6)
    for i in range(80):
        m.observe(np.array([3.0 * np.sin(i), 1.0]))
    guess = m.predict(40, np.array([30.0, 20.0]))
    assert np.isfinite(guess).all()


def test_a_steady_pan_is_predicted_to_go_on_fading():
    """A constant motion is learnt exactly, and each predicted frame's motion fades by the damping."""
    m = model()
    for i in range(100):
        m.observe(np.array([4.0 * i, -1.5 * i]))
    got = m.predict(30, WIDE)
    fade = np.cumsum(m.damping ** np.arange(1, 31))
    np.testing.assert_allclose(got, fade[:, None] * [4.0, -1.5], rtol=1e-3)


def test_a_pose_that_is_not_a_number_is_skipped():
    m = model()
    for i in range(100):
        m.observe(np.array([4.0 * i, np.nan if i == 70 else 0.0]))
    assert np.isfinite(m.predict(30, WIDE)).all()


def checked(fallback_at_mean):
    """Trust after 20 s of white shake about 0, judged against holding the mean or the newest pose."""
    m = MotionPredictor(order=40, axes=2, forget=0.995, damping=0.98, warmup=60, check=3)
    rng = np.random.default_rng(4)
    for _ in range(600):
        m.observe(rng.normal(0, 3, 2), fallback=np.zeros(2) if fallback_at_mean else None)
        m.predict(30, WIDE)
    return m.trust


def test_the_model_is_trusted_only_where_it_beats_the_fallback():
    """Against the newest pose held, a model of white shake wins (it predicts the way back) and is
    followed whole; against the mean itself, the best any guess can do, it loses (its squared error
    1.15-1.25 times the mean's) and is followed only in part (0.6-0.74)."""
    assert checked(fallback_at_mean=False).min() == 1.0
    assert checked(fallback_at_mean=True).max() < 0.85


def test_with_no_check_the_model_is_followed_whole():
    m = MotionPredictor(order=40, axes=2, forget=0.995, damping=0.98, warmup=60, check=0)
    assert (m.trust == 1.0).all()


def test_a_runaway_path_is_held_to_the_limit():
    """A path growing 5 % a frame fits an unstable model: what it predicts stays within the limit."""
    m = model()
    for i in range(200):
        m.observe(np.array([1.05**i, -(1.05**i)]))
    limit = np.array([28.8, 16.2])
    guess = m.predict(73, limit)
    assert np.isfinite(guess).all() and np.all(np.abs(guess) <= limit)


def plan(path, tune=HIGHPASS, size=(640, 360), zoom=1 / 0.9, cut=None, **cfg):
    """The path planner-hp (or ``tune``) shows for ``path`` at 30 fps; a scene cut before frame ``cut``."""
    sm = PlannerSmoother(SmoothingConfig(**cfg), Stream(FPS, size, zoom), 0, tune)
    out = []
    for i, p in enumerate(path):
        if i == cut:
            sm.reset(p)
        for s in sm.push(p, 1 / FPS):
            out.append(s.path)
            sm.applied(s.index, s.path, 0.0)
    return np.array(out)


def shown_jitter(path, tune):
    res = highpass_residual(plan(path, tune)[:, :2], FPS)[5:-5]
    return float(np.sqrt((res**2).sum(1).mean()))


@pytest.mark.parametrize("seed", (0, 1))
def test_planner_hp_takes_out_more_of_a_walk_with_the_motion_model(seed):
    """A walk's bob larger than the 10 % crop's margin (12 px at 1.8 Hz, 8 px at 3.6 Hz, a slow
    30 px sway): with the motion model 19-29x less jitter, holding the newest pose 11-12x."""
    n = 600
    t = np.arange(n) / FPS
    rng = np.random.default_rng(seed)
    walk = np.zeros((n, 4))
    walk[:, 0] = 12 * np.sin(2 * np.pi * 1.8 * t) + 30 * np.sin(2 * np.pi * 0.15 * t) + rng.normal(0, 1, n)
    walk[:, 1] = 8 * np.sin(2 * np.pi * 3.6 * t + 0.5) + rng.normal(0, 1, n)
    res = highpass_residual(walk[:, :2], FPS)[5:-5]
    raw = float(np.sqrt((res**2).sum(1).mean()))
    model_on = shown_jitter(walk, HIGHPASS)
    held = shown_jitter(walk, replace(HIGHPASS, predictor="hold"))
    assert raw / model_on > 17
    assert model_on < 0.7 * held


def test_a_slow_pan_starts_smoothly_after_shake():
    """A model fitted to shake takes a pan's start for shake that will come back; planned from it,
    the first two seconds of a slow pan (50 px/s, 1 px shake, 1080p) jittered more than the camera
    (1.7 px against 1.3). Its predictions are checked against a held pose as they come due, and
    followed only as far as they earned: 0.70 px (the held pose alone: 0.43)."""
    n = 300
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[60:, 0] = 50.0 * (t[60:] - t[60])
    path[:, :2] += np.random.default_rng(1).normal(0, 1.0, (n, 2))
    out = plan(path, size=(1920, 1080), steady_jitter_px=0)

    def jitter(x):
        return float(np.sqrt((highpass_residual(x, FPS)[65:120] ** 2).sum(1).mean()))

    assert jitter(out[:, :2]) < 0.6 * jitter(path[:, :2])


def test_a_new_shot_starts_without_the_old_shots_model():
    """After a cut the model starts again: for its warm-up the plan is the one it would be with no
    model at all (a model kept across the cut would also have learnt the jump as motion)."""
    n = 240
    t = np.arange(n) / FPS
    rng = np.random.default_rng(5)
    path = np.zeros((n, 4))
    path[:, 0] = 8 * np.sin(2 * np.pi * 1.7 * t) + rng.normal(0, 1, n)
    path[:, 1] = 5 * np.sin(2 * np.pi * 2.9 * t) + rng.normal(0, 1, n)
    path[150:, :2] += [300.0, -200.0]
    with_model, without = (plan(path, tune, cut=150) for tune in (HIGHPASS, replace(HIGHPASS, predictor="hold")))
    assert np.abs(with_model[90:150] - without[90:150]).max() > 0.1  # the model was at work before the cut
    np.testing.assert_allclose(with_model[150:200], without[150:200], atol=1e-9)


def test_the_check_fits_inside_a_short_plan():
    """At 120 fps with a 0.03 s --smoothing the plan looks 10 frames ahead, less than the 0.1 s
    check: the check shrinks to fit, so the model is still judged and used."""
    fps = 120.0
    sm = PlannerSmoother(SmoothingConfig(time_constant_s=0.03), Stream(fps, (640, 360), 1 / 0.9), 0, HIGHPASS)
    assert sm._predictor.check <= sm.horizon
    t = np.arange(1200) / fps
    path = np.zeros((1200, 4))
    path[:, 0] = 10 * np.sin(2 * np.pi * 1.5 * t)
    for p in path:
        for s in sm.push(p, 1 / fps):
            sm.applied(s.index, s.path, 0.0)
    assert sm._predictor.trust[0] > 0.5


@pytest.mark.parametrize("seed", (0, 1))
def test_planner_hp_takes_out_more_of_a_rolling_bob_with_the_motion_model(seed):
    """The roll is modelled too: a 1.8 Hz roll of 0.04 rad over a slow 0.05 rad sway, near the
    angle's share of the crop: 17-21x less roll jitter with the model, 11.5-11.7x holding a pose."""
    n = 600
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[:, 2] = 0.04 * np.sin(2 * np.pi * 1.8 * t) + 0.05 * np.sin(2 * np.pi * 0.15 * t)
    path[:, 2] += np.random.default_rng(seed).normal(0, 0.002, n)

    def roll_jitter(x):
        return float(np.sqrt((highpass_residual(x[:, 2:3], FPS)[5:-5] ** 2).mean()))

    model_on = roll_jitter(plan(path))
    held = roll_jitter(plan(path, replace(HIGHPASS, predictor="hold")))
    assert roll_jitter(path) / model_on > 15
    assert model_on < 0.8 * held


def test_an_uncropped_stream_plans_without_the_model():
    """With no crop there is no bound to keep predictions inside, and clipped to a bound of 0 they
    pulled the plan to the newest, shaky pose (30.5x less jitter against 35.5x holding): planner-hp
    then plans exactly as with a held pose."""
    n = 300
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[:, 0] = 12 * np.sin(2 * np.pi * 1.8 * t) + np.random.default_rng(3).normal(0, 1, n)
    np.testing.assert_array_equal(plan(path, zoom=1.0), plan(path, replace(HIGHPASS, predictor="hold"), zoom=1.0))
