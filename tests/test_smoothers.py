"""One contract, every registered smoother."""

import numpy as np
import pytest

from stabcli.config import SmoothingConfig
from stabcli.smoothing import REGISTRY, is_offline, make_smoother

FPS = 30.0
ALL = sorted(REGISTRY)


def run(name, path, **kw):
    sm = make_smoother(SmoothingConfig(method=name, **kw), FPS, size=(640, 360), zoom=1 / 0.9)
    out = []
    first_out_at = None
    for i, p in enumerate(path):
        got = sm.push(p, 1 / FPS)
        if got and first_out_at is None:
            first_out_at = i
        out += got
        for s in got:
            sm.applied(s.index, s.path, 0.0)
    out += sm.flush()
    return sm, out, first_out_at


def shaky(n=300, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[:, 0] = 5 * np.sin(2 * np.pi * 3.1 * t) + rng.normal(0, 2, n)
    path[:, 1] = 4 * np.sin(2 * np.pi * 4.7 * t + 1)
    path[:, 2] = 0.005 * np.sin(2 * np.pi * 2.3 * t)
    return path


@pytest.mark.parametrize("name", ALL)
def test_every_frame_comes_out_once_in_order(name):
    _, out, _ = run(name, shaky())
    assert [s.index for s in out] == list(range(300))


@pytest.mark.parametrize("name", ALL)
def test_declared_lag_is_honoured(name):
    sm, _, first = run(name, shaky())
    if is_offline(sm):
        assert first is None  # nothing before the whole path is in
    else:
        assert first == sm.lag_frames


@pytest.mark.parametrize("name", ALL)
def test_constant_path_stays_constant(name):
    path = np.tile([12.0, -3.0, 0.01, 0.0], (120, 1))
    _, out, _ = run(name, path)
    np.testing.assert_allclose([s.path for s in out], path, atol=1e-9)


@pytest.mark.parametrize("name", [n for n in ALL if n != "none"])
def test_jitter_loses_variance(name):
    path = shaky()
    _, out, _ = run(name, path)
    sm = np.array([s.path for s in out])
    # Frame-to-frame motion of the smoothed path vs the raw one, x and y.
    raw_v = np.diff(path[30:, :2], axis=0).std()
    sm_v = np.diff(sm[30:, :2], axis=0).std()
    assert sm_v < raw_v / 5


def test_none_is_the_identity():
    path = shaky()
    _, out, _ = run("none", path)
    np.testing.assert_array_equal([s.path for s in out], path)


def test_unknown_smoother_is_rejected_by_name_when_the_config_is_built():
    # Not at the first frame of a run: the config itself refuses the name.
    with pytest.raises(ValueError, match="unknown smoother 'wobble' \\(choose from .*kalman"):
        SmoothingConfig(method="wobble")


def test_kalman_follows_a_steady_pan():
    """The damped velocity follows a steady pan at the pan's speed, about half a second behind
    (the price of a response <= 1, below); the plain constant-velocity model has no lag at all."""
    t = np.arange(240) / FPS
    path = np.zeros((240, 4))
    path[:, 0] = 150.0 * t  # 150 px/s
    for name, lag_s in (("kalman", 0.6), ("kalman-cv", 0.01)):
        # steady_jitter_px=0: a pan with no shake at all is a "steady feed" the filter would pass through.
        sm = make_smoother(SmoothingConfig(method=name, steady_jitter_px=0), FPS)
        out = np.array([sm.push(p, 1 / FPS)[0].path[0] for p in path])
        np.testing.assert_allclose(np.diff(out[150:]), 150.0 / FPS, rtol=1e-3)  # at the pan's speed
        assert (path[150:, 0] - out[150:]).max() < lag_s * 150.0


def response(name, f_hz, amp=3.0):
    """Gain of smoother ``name`` on a sine of ``f_hz`` (output amplitude / input amplitude)."""
    return response_with(name, f_hz, amp)


def response_with(name, f_hz, amp=3.0, **cfg):
    n = int(max(8 / f_hz, 6) * FPS) + 60
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[:, 0] = amp * np.sin(2 * np.pi * f_hz * t + 0.3)
    _, out, _ = run(name, path, steady_jitter_px=0, **cfg)
    y, k = np.array([s.path[0] for s in out]), n // 3
    basis = np.stack([np.sin(2 * np.pi * f_hz * t[k:]), np.cos(2 * np.pi * f_hz * t[k:]), np.ones(n - k)], 1)
    co = np.linalg.lstsq(basis, y[k:], rcond=None)[0]
    return float(np.hypot(co[0], co[1]) / amp)


FREQS = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0, 8.0, 12.0, 14.9)


@pytest.mark.parametrize("name", [SmoothingConfig().method, "imm"])
def test_live_smoother_never_moves_more_than_the_camera(name):
    """Response <= 1 from 0.1 to 15 Hz for the live default and the IMM: at no frequency
    does the output shake more than the input (the plain constant-velocity kalman, the
    negative control, peaks at 1.4 near 0.3 Hz), and hand shake from 3 Hz is cut at least 10x."""
    gains = {f: response(name, f) for f in FREQS}
    assert max(gains.values()) <= 1.0, gains
    assert all(g < 0.1 for f, g in gains.items() if f >= 3.0), gains
    assert response("kalman-cv", 0.3) > 1.3


def test_kalman_passes_a_steady_feed_through():
    """Estimation noise on a still camera (0.05 px) is not "smoothed" into motion."""
    rng = np.random.default_rng(2)
    path = np.cumsum(rng.normal(0, 0.05, (300, 4)) * [1, 1, 1e-4, 1e-4], axis=0)
    sm = make_smoother(SmoothingConfig(), FPS)
    out = np.array([sm.push(p, 1 / FPS)[0].path for p in path])
    np.testing.assert_allclose(out[60:, :2], path[60:, :2], atol=1e-6)


def test_kalman_is_fps_invariant():
    """The same motion sampled at 15 and 60 fps is smoothed alike (time constant in seconds)."""
    res = {}
    for fps in (15.0, 60.0):
        t = np.arange(int(6 * fps)) / fps
        path = np.zeros((len(t), 4))
        path[:, 0] = 30 * np.sin(2 * np.pi * 0.2 * t) + 5 * np.sin(2 * np.pi * 4.0 * t)
        sm = make_smoother(SmoothingConfig(steady_jitter_px=0), fps)
        out = np.array([sm.push(p, 1 / fps)[0].path[0] for p in path])
        at = (t >= 2.0) & (t < 5.0)
        res[fps] = np.interp(np.arange(2.0, 5.0, 0.1), t[at], out[at])
    # Within discretisation (half a frame of phase at 15 fps is ~1 px here, the damped
    # velocity's lag adds ~1 px more); a filter tuned in frames instead of seconds would
    # differ by tens of px.
    np.testing.assert_allclose(res[15.0], res[60.0], atol=3.0)


def test_lag_smoother_with_zero_lag_still_answers_every_frame():
    _, out, first = run("lag", shaky(60), lag_frames=0)
    assert [s.index for s in out] == list(range(60)) and first == 1


@pytest.mark.parametrize("delay", range(6))
def test_kalman_delay_is_declared_and_honoured(delay):
    """--delay N with kalman: frame t leaves once frame t + N is in, every frame once, in order;
    a constant path stays constant."""
    sm, out, first = run("kalman", shaky(60), delay_frames=delay)
    assert sm.lag_frames == delay and first == delay
    assert [s.index for s in out] == list(range(60))
    _, out, _ = run("kalman", np.tile([12.0, -3.0, 0.01, 0.0], (60, 1)), delay_frames=delay)
    np.testing.assert_allclose([s.path for s in out], np.tile([12.0, -3.0, 0.01, 0.0], (60, 1)), atol=1e-9)


@pytest.mark.parametrize("delay", (1, 2, 5))
def test_kalman_with_a_delay_never_moves_more_than_the_camera(delay):
    """The delayed kalman (damped model, fixed-lag RTS) keeps the response <= 1 from 0.1 to 15 Hz,
    and cuts shake from 5 Hz at least 10x (the plain constant-velocity model peaked at 1.2)."""
    gains = {f: response_with("kalman", f, delay_frames=delay) for f in FREQS}
    assert max(gains.values()) <= 1.0, gains
    assert all(g < 0.1 for f, g in gains.items() if f >= 5.0), gains
