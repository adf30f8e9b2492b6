"""The crop-aware planner: its own contract beyond the one every smoother keeps."""

from dataclasses import replace

import numpy as np
import pytest

from stabcli.config import SmoothingConfig
from stabcli.geometry import frame_warp, window_inside
from stabcli.smoothing import make_smoother
from stabcli.smoothing.base import Stream
from stabcli.smoothing.planner import HIGHPASS, PlannerSmoother, PlannerTuning, highpass_matrices, plan_matrices
from stabcli.smoothing.qp import box_qp

FPS = 30.0
SIZE = (640, 360)
ZOOM = 1 / 0.9


#: Both planners keep the same contract: the smooth-path objective and the high-pass one (planner-hp).
TUNES = {"planner": PlannerTuning(), "planner-hp": HIGHPASS}


def run(path, delay=0, zoom=ZOOM, tune="planner", fps=FPS, size=SIZE, **cfg):
    sm = PlannerSmoother(SmoothingConfig(**cfg), Stream(fps, size, zoom), delay, TUNES[tune])
    out, first = [], None
    for i, p in enumerate(path):
        got = sm.push(p, 1 / fps)
        if got and first is None:
            first = i
        for s in got:
            sm.applied(s.index, s.path, 0.0)
        out += got
    out += sm.flush()
    return np.array([s.path for s in out]), [s.index for s in out], first


@pytest.mark.parametrize("tune", TUNES)
@pytest.mark.parametrize("delay", range(6))
def test_declared_delay_is_honoured(delay, tune):
    path = np.cumsum(np.random.default_rng(delay).normal(0, 2, (60, 4)) * [1, 1, 1e-3, 1e-4], axis=0)
    _, idx, first = run(path, delay, tune=tune)
    assert first == delay
    assert idx == list(range(60))


@pytest.mark.parametrize("tune", TUNES)
@pytest.mark.parametrize("delay", (0, 2))
def test_constant_path_stays_constant(delay, tune):
    path = np.tile([12.0, -3.0, 0.01, 0.02], (90, 1))
    out, _, _ = run(path, delay, tune=tune)
    np.testing.assert_allclose(out, path, atol=1e-9)


@pytest.mark.parametrize("tune", TUNES)
@pytest.mark.parametrize("delay", (0, 2, 5))
def test_crop_bound_never_crossed_on_violent_shake(delay, tune):
    """Shake three times the budget, with rotation and zoom: every planned frame keeps
    its crop window inside the picture by itself (no limiter behind it)."""
    rng = np.random.default_rng(5)
    n = 300
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[:, 0] = 60 * np.sin(2 * np.pi * 2.5 * t) + np.cumsum(rng.normal(0, 8, n)) + 200 * t
    path[:, 1] = 40 * np.sin(2 * np.pi * 4.1 * t + 1) + rng.normal(0, 10, n)
    path[:, 2] = 0.03 * np.sin(2 * np.pi * 3.3 * t)
    path[:, 3] = 0.02 * np.sin(2 * np.pi * 1.7 * t)
    out, _, _ = run(path, delay, tune=tune, steady_jitter_px=0)
    for raw, smooth in zip(path, out):
        assert window_inside(frame_warp(smooth - raw, ZOOM, SIZE), SIZE)


def response(f_hz, delay, amp=3.0, tune="planner", fps=FPS, zoom=ZOOM, size=SIZE, cycles=8, **cfg):
    """Output amplitude over input amplitude on a sine of ``f_hz`` (steady gate off unless ``cfg`` sets it)."""
    n = int(max(cycles / f_hz, 6) * fps) + 60
    t = np.arange(n) / fps
    path = np.zeros((n, 4))
    path[:, 0] = amp * np.sin(2 * np.pi * f_hz * t + 0.3)
    out, _, _ = run(path, delay, zoom=zoom, tune=tune, fps=fps, size=size, **{"steady_jitter_px": 0, **cfg})
    k = n // 3
    basis = np.stack([np.sin(2 * np.pi * f_hz * t[k:]), np.cos(2 * np.pi * f_hz * t[k:]), np.ones(n - k)], 1)
    co = np.linalg.lstsq(basis, out[k:, 0], rcond=None)[0]
    return float(np.hypot(co[0], co[1]) / amp)


@pytest.mark.parametrize("tune", TUNES)
@pytest.mark.parametrize("delay", (0, 2))
def test_frequency_response_never_above_one(delay, tune):
    """The output never moves more than the camera at any frequency (the plain constant-velocity
    Kalman peaks at 1.4 near 0.3 Hz; planner-hp without its speed cost at 1.14 near 0.2 Hz), and
    hand shake is cut at least 10x from 2 Hz."""
    freqs = (0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 12.0, 14.9)
    gains = {f: response(f, delay, tune=tune) for f in freqs}
    assert max(gains.values()) <= 1.0, gains
    assert all(g < 0.1 for f, g in gains.items() if f >= 2.0), gains


@pytest.mark.parametrize("tc,fps", [(0.1, 30.0), (0.2, 30.0), (1.0, 30.0), (0.3, 60.0), (0.4, 15.0)])
def test_planner_hp_never_moves_more_than_the_camera_at_any_setting(tc, fps):
    """planner-hp keeps its response <= 1 for short and long --smoothing and at 15-60 fps
    (predicting from the inner Kalman filter's position moved 1.17x the camera at 0.1 s)."""
    gains = {f: response(f, 0, tune="planner-hp", fps=fps, time_constant_s=tc)
             for f in (0.1, 0.15, 0.2, 0.3, 0.5, 0.7, 1.0, 2.0, 4.0)}
    assert max(gains.values()) <= 1.0, gains


@pytest.mark.parametrize("tune", TUNES)
@pytest.mark.parametrize("f_hz,amp", [(0.3, 8.0), (0.5, 1.5), (0.5, 6.0), (0.7, 3.0), (1.0, 1.0)])
def test_sway_near_the_steady_threshold_is_never_amplified(tune, f_hz, amp):
    """With the steady gate on (the default 0.25 px), slow sway of a few px is still shake, and
    the output never moves more than the camera: a gate judged by a fast filter passed such sway
    through whole, and the blend it made, fed back as the plan's history, moved 1.3x the camera
    (0.5 Hz, 6 px)."""
    assert response(f_hz, 0, amp, tune, steady_jitter_px=SmoothingConfig.steady_jitter_px) < 1.0


@pytest.mark.parametrize("tune", TUNES)
@pytest.mark.parametrize("delay", (0, 2))
def test_a_new_shot_starts_from_its_own_pose(tune, delay):
    """After a scene cut the new shot's plan starts from its own pose: what was shown of the old
    shot (a pan, here, held back by the crop) is no history of it. A still shot after the cut is
    shown as it is (with --delay 2 it slid 46 px back over two seconds when the old shot's last
    shown pose leaked into the new shot's history)."""
    n = 60
    pan = np.zeros((n, 4))
    pan[:, 0] = 8.0 * np.arange(n)  # 240 px/s: the plan rides the crop's edge
    still = np.tile(pan[-1], (90, 1))
    sm = PlannerSmoother(SmoothingConfig(steady_jitter_px=0), Stream(FPS, SIZE, ZOOM), delay, TUNES[tune])
    out = {}
    for i, p in enumerate(np.vstack([pan, still])):
        if i == n:
            sm.reset(p)
        for s in sm.push(p, 1 / FPS):
            sm.applied(s.index, s.path, 0.0)
            out[s.index] = s.path
    for s in sm.flush():
        out[s.index] = s.path
    corr = np.array([out[i][0] for i in range(n, n + 90)]) - still[:, 0]
    assert np.abs(corr).max() < 1e-6, np.abs(corr).max()


def _pan_lag_and_overshoot(tune, size, speed):
    """(lag s, px past the stop, px behind it) of a pan easing in at 2 s and out at 8 s, 1 px shake,
    shown at 30 fps."""
    n = int(12 * FPS)
    t = np.arange(n) / FPS
    x = np.cumsum(speed * np.clip(np.minimum(t - 2, 9 - t), 0, 1)) / FPS
    path = np.zeros((n, 4))
    rng = np.random.default_rng(3)
    path[:, 0] = x + rng.normal(0, 1, n)
    path[:, 1] = rng.normal(0, 1, n)
    sm = PlannerSmoother(SmoothingConfig(), Stream(FPS, size, ZOOM), 0, tune)
    out = []
    for p in path:
        for s in sm.push(p, 1 / FPS):
            sm.applied(s.index, s.path, 0.0)
            out.append(s.path[0])
    out = np.array(out)
    steady = (t > 3) & (t < 8)
    err = [np.std((out[k:] - x[: n - k])[steady[k:]]) for k in range(40)]
    after = out[t > 9] - x[-1]
    return int(np.argmin(err)) / FPS, max(float(after.max()), 0.0), max(float(-after.min()), 0.0)


@pytest.mark.parametrize("size,speed", [((1920, 1080), 150.0), ((640, 360), 60.0)])
def test_planner_hp_keeps_up_with_a_deliberate_pan(size, speed):
    """The speed cost is measured from a pan's own velocity, so the view keeps up with it instead
    of trailing to the crop's edge (measured from zero: 0.67 s and still 40 px behind the stop
    at 1080p, 0.43 s and 11 px at 640x360; now 0.40 s and 20 px, 0.33 s and 8 px). It runs a few px
    further past the stop for it (14 px against 11 at 1080p; 17 before the reference was bounded
    by where the camera is heading)."""
    lag, over, behind = _pan_lag_and_overshoot(HIGHPASS, size, speed)
    old_lag, old_over, old_behind = _pan_lag_and_overshoot(replace(HIGHPASS, speed_ref_gain=0.0), size, speed)
    assert lag <= 0.8 * old_lag and lag <= 0.41, (lag, old_lag)
    assert behind <= 0.8 * old_behind, (behind, old_behind)
    assert over <= 1.5 * old_over, (over, old_over)


@pytest.mark.parametrize("amp", (20.0, 60.0))
def test_planner_hp_sway_is_never_taken_for_a_pan(amp):
    """Slow sway of tens of px stays inside the dead zone of the pan's velocity: the output moves
    no more than the camera (a reference velocity with no dead zone reached 1.04x at 60 px)."""
    assert max(response(f, 0, amp, tune="planner-hp") for f in (0.05, 0.1, 0.2, 0.3, 0.5)) <= 1.0


@pytest.mark.parametrize("size,crop,fps,f_hz,amp", [
    ((640, 360), 0.1, 30.0, 0.05, 300.0),  # was 1.005
    ((640, 360), 0.3, 30.0, 0.05, 300.0),  # 1.015
    ((640, 360), 0.3, 30.0, 0.1, 150.0),  # 1.017
    ((640, 360), 0.3, 60.0, 0.1, 300.0),  # 1.037
    ((1920, 1080), 0.1, 60.0, 0.1, 300.0),  # 1.003
])
def test_planner_hp_never_leads_a_large_slow_sweep(size, crop, fps, f_hz, amp):
    """A sweep of hundreds of px is a pan to the speed cost's reference, and the reference (the slow
    filter's velocity) lags the camera's: it still pushed the plan on while the camera turned back,
    and the view ran a few px past each turn (up to 1.037x the camera with a 30 % crop). Bounded by
    the camera's velocity 1.2 s ahead, the plan never leads the camera."""
    assert response(f_hz, 0, amp, tune="planner-hp", fps=fps, zoom=1 / (1 - crop), size=size, cycles=3) <= 1.0


def test_planner_hp_gives_the_roll_the_margin_only_when_the_camera_rolls():
    """The angle's share of the crop margin follows the roll's share of the shake: most of it for
    a camera that only rolls, the least for one that only sways."""
    rng = np.random.default_rng(3)
    t = np.arange(150) / FPS
    shares = {}
    for kind in ("roll", "sway"):
        path = np.zeros((150, 4))
        if kind == "roll":
            path[:, 2] = 0.02 * np.sin(2 * np.pi * 2.0 * t) + rng.normal(0, 0.004, 150)
        else:
            path[:, 0] = 6.0 * np.sin(2 * np.pi * 2.0 * t) + rng.normal(0, 1.0, 150)
        sm = PlannerSmoother(SmoothingConfig(), Stream(FPS, SIZE, ZOOM), 0, HIGHPASS)
        for p in path:
            for s in sm.push(p, 1 / FPS):
                sm.applied(s.index, s.path, 0.0)
        shares[kind] = sm._angle_box() / sm.box_a_all
    assert shares["roll"] > 0.8 and shares["sway"] == pytest.approx(HIGHPASS.rotation_share), shares


def test_planner_hp_plans_a_bounded_window_whatever_the_smoothing():
    """The plan's size is capped (its matrices grow with its square): --smoothing 30 at 60 fps plans
    145 frames, not 5400."""
    sm = make_smoother(SmoothingConfig(method="planner-hp", time_constant_s=30.0), 60.0, SIZE, ZOOM)
    assert sm.n_vars <= 2 * 3 * 24 + 1 and sm.n_hist <= 2 * 3 * 24


def test_delay_outside_0_to_5_is_refused_when_configured():
    with pytest.raises(ValueError, match="delay must be 0 to 5 frames"):
        SmoothingConfig(method="planner", delay_frames=6)
    sm = make_smoother(SmoothingConfig(method="planner", delay_frames=3), FPS, SIZE, ZOOM)
    assert sm.lag_frames == 3


def test_box_qp_meets_the_optimality_conditions():
    """Active set against the KKT conditions of the box QP with soft bounds."""
    rng = np.random.default_rng(0)
    n = 30
    M, _ = plan_matrices(n, 6.0, PlannerTuning())
    M_inv = np.linalg.inv(M)
    ws = 1e3
    for _ in range(40):
        b = M @ rng.normal(0, 10, n)
        lo, hi = -rng.uniform(0, 5, n), rng.uniform(0, 5, n)
        hard = np.arange(n) < rng.integers(1, 6)
        start = rng.integers(-1, 2, n)
        z, _ = box_qp(M_inv, b, lo, hi, hard, ws, start=start, max_iter=200)
        tol = 1e-6 * np.abs(b).max()
        assert (z[hard] >= lo[hard] - 1e-9).all() and (z[hard] <= hi[hard] + 1e-9).all()
        over = np.maximum(z - hi, 0) + np.minimum(z - lo, 0)
        g = M @ z - b + ws * over * ~hard  # gradient of the penalised objective
        at_lo = hard & np.isclose(z, lo, atol=1e-9)
        at_hi = hard & np.isclose(z, hi, atol=1e-9)
        free = ~(at_lo | at_hi)
        assert np.abs(g[free]).max() <= tol
        assert (g[at_lo] >= -tol).all() and (g[at_hi] <= tol).all()


@pytest.mark.parametrize("bad", ["6", "-1"])
def test_cli_refuses_a_delay_outside_0_to_5_before_reading(tmp_path, bad):
    from .test_cli import run_cli

    code, out = run_cli(tmp_path / "missing.mp4", "-o", tmp_path / "o.mp4", "--smoother", "planner", "--delay", bad)
    assert code == 2 and "--delay" in out
    assert not (tmp_path / "o.mp4").exists()


def test_cli_delay_needs_the_kalman_or_planner_smoother(tmp_path):
    from .test_cli import run_cli

    code, out = run_cli(tmp_path / "missing.mp4", "-o", tmp_path / "o.mp4", "--smoother", "lag", "--delay", "2")
    assert code == 2 and "only the kalman, planner and planner-hp smoothers take a delay" in out


@pytest.mark.parametrize("smoother", ["planner", "kalman"])
def test_cli_delay_steadies_a_clip(tmp_path, clip_with_audio, smoother):
    from stabcli.metrics import jitter_px

    from .conftest import FPS, probe, read_frames
    from .test_cli import run_cli

    out = tmp_path / "steady.mp4"
    code, text = run_cli(clip_with_audio, "-o", out, "-q", "--smoother", smoother, "--delay", "2")
    assert code == 0, text
    assert probe(out)["frames"] == probe(clip_with_audio)["frames"]
    assert jitter_px(read_frames(out), FPS) * 3 <= jitter_px(read_frames(clip_with_audio), FPS)


@pytest.fixture(scope="module")
def hover():
    from stabcli.synth import shaky_clip

    return shaky_clip(120, (320, 180), FPS, preset="hover")[0]


def hover_reduction(frames, **smoothing):
    from stabcli import Stabilizer, StabilizerConfig
    from stabcli.metrics import jitter_px

    st = Stabilizer(StabilizerConfig().with_(smoothing=SmoothingConfig(**smoothing)), fps=FPS)
    out = [o for f in frames for o in st.push(f)] + st.flush()
    return jitter_px(frames, FPS) / jitter_px(out, FPS)


def test_hovering_drone_loses_5x_its_jitter_with_half_a_second_of_delay(hover):
    assert hover_reduction(hover, method="lag") >= 5


def test_hovering_drone_loses_5x_its_jitter_at_zero_delay_with_the_default(hover):
    """Issue 16's bar for the live default (kalman with a damped velocity: 8.4x; the plain
    constant-velocity model, kalman-cv, sat at the bar with 4.96x)."""
    assert hover_reduction(hover) >= 5


def test_hovering_drone_loses_5x_its_jitter_at_zero_delay_with_planner_hp(hover):
    """The high-pass planner meets the bar the smooth-path planner misses (15x with its motion
    model, 16x holding a pose, against 3.6x):
    its cost does not hold a position, so it does not drift into the 9 px budget."""
    assert hover_reduction(hover, method="planner-hp") >= 5


def test_highpass_plan_of_a_line_is_the_line():
    """A steady pan costs nothing: with the shown past on a line and the raw path going on
    along it, the unconstrained plan is that line exactly (the pull alone would be the raw path
    too, so the speed cost is off here: it is what trades a little lag for a response <= 1)."""
    from dataclasses import replace

    tune = replace(HIGHPASS, highpass_speed=0.0)
    n_vars, n_hist = 37, 36
    M, G = highpass_matrices(n_vars, n_hist, 6.0, tune)
    line = 4.0 * np.arange(n_hist + n_vars) - 30.0
    z = np.linalg.solve(M, G @ line[:n_hist] + line[n_hist:])
    np.testing.assert_allclose(z, line[n_hist:], atol=1e-9)
    # The smooth-path objective pays for the same pan's speed and trails it.
    M, G = plan_matrices(n_vars, 6.0, PlannerTuning())
    z = np.linalg.solve(M, G @ line[n_hist - 3:n_hist] + line[n_hist:])
    assert np.abs(z - line[n_hist:]).max() > 1.0


def test_hovering_drone_loses_5x_its_jitter_at_zero_delay_with_the_planner(hover):
    """The smooth planner meets the bar too since its history is its own plan (5.1x; it was 3.6x
    while the steady gate's blend was fed back into the plan)."""
    assert hover_reduction(hover, method="planner") >= 5


@pytest.mark.realtime
def test_live_feed_takes_the_planner_with_a_delay(tmp_path, clip_with_audio):
    """--delay is a live mode: a --realtime run keeps every frame, as many out as in."""
    import json

    from .conftest import probe
    from .test_cli import run_cli

    out, stats = tmp_path / "live.mp4", tmp_path / "stats.json"
    code, text = run_cli(clip_with_audio, "-o", out, "-q", "--realtime", "--smoother", "planner", "--delay", "2",
                         "--stats-json", stats)
    assert code == 0, text
    # Live: a frame the machine was too busy for is dropped as stale (a loaded machine drops a few);
    # every other one is written, the delayed frames at the end included.
    dropped = json.loads(stats.read_text())["dropped"]
    assert dropped <= 15 and probe(out)["frames"] + dropped == probe(clip_with_audio)["frames"]
