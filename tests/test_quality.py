"""What a user sees: steadier video, a still tripod shot kept still, pans followed, no border.

Jitter is measured on the output pictures by phase correlation
(stabcli.metrics), not from the stabilizer's own estimates.
"""

import numpy as np
import pytest

from stabcli import RenderConfig, SmoothingConfig, Stabilizer, StabilizerConfig
from stabcli.metrics import frame_shifts, jitter_px
from stabcli.modes import needs_two_passes
from stabcli.offline import stabilize_two_pass
from stabcli.smoothing import REGISTRY
from stabcli.synth import pan_profile, shaky_clip

from .conftest import FPS, SIZE


def stabilize(frames, **smoothing):
    recs = []
    cfg = StabilizerConfig().with_(smoothing=SmoothingConfig(**smoothing))
    if needs_two_passes(cfg):
        return list(stabilize_two_pass(lambda: frames, cfg, FPS, on_frame=recs.append)), recs
    st = Stabilizer(cfg, fps=FPS, on_frame=recs.append)
    out = [o for f in frames for o in st.push(f)] + st.flush()
    return out, recs


@pytest.fixture(scope="module")
def handheld_out(handheld):
    return stabilize(handheld[0])


def test_handheld_jitter_reduced_at_least_5x(handheld, handheld_out):
    out, _ = handheld_out
    before, after = jitter_px(handheld[0], FPS), jitter_px(out, FPS)
    assert before > 2.5  # the clip really shakes
    assert after * 5 <= before, f"jitter {before:.2f} -> {after:.2f} px"


def test_negative_control_none_does_not_reduce_jitter(handheld):
    out, _ = stabilize(handheld[0], method="none")
    before, after = jitter_px(handheld[0], FPS), jitter_px(out, FPS)
    # The crop zoom (x1.11) even scales the motion up a little.
    assert after > 0.9 * before


@pytest.mark.parametrize("method", sorted(REGISTRY))
def test_tripod_shot_stays_still(tripod, method):
    out, recs = stabilize(tripod[0], method=method)
    corr = np.array([r.correction[:2] for r in recs])
    # The only motion the stabilizer adds is its correction; on a still feed it must be nil.
    assert np.sqrt((corr**2).sum(1).mean()) < 0.1
    assert jitter_px(out, FPS) < 0.1


def test_slow_pan_is_followed_and_loses_its_shake():
    n, speed = 150, 30.0  # 30 px/s at 320 px wide: ~11 s to cross the frame
    frames, truth = shaky_clip(n, SIZE, FPS, shake_px=3.0, shake_deg=0.2, pan_px_per_s=speed, pan_start_s=1.0,
                               pan_duration_s=3.0, seed=7)
    out, _ = stabilize(frames)
    zoom = RenderConfig().zoom
    shown = np.concatenate([[0.0], np.cumsum(frame_shifts(out)[:, 0])]) / zoom
    intended = -pan_profile(n, FPS, speed, 1.0, 3.0)  # the picture moves against the camera
    lags = range(0, 20)
    err = [np.std(shown[k:] - intended[:n - k]) for k in lags]
    lag_s = int(np.argmin(err)) / FPS
    # The live default's damped velocity trails a pan by about its time constant (0.4 s):
    # the price of never moving more than the camera (tests/test_smoothers.py); the plain
    # constant-velocity model (kalman-cv) trailed by 0.2 s but moved 1.4x the camera at 0.3 Hz.
    assert lag_s < 0.5, f"output trails the pan by {lag_s:.2f} s"
    # It followed the whole pan (the picture did not stay put against the crop limit).
    assert abs(shown[-1] - intended[-1]) < 10.0
    assert jitter_px(out, FPS) * 3 <= jitter_px(frames, FPS)


def test_no_black_pixels_at_the_border_with_default_crop(handheld_out):
    out, recs = handheld_out
    assert len(out) == 90
    for f in out:
        ring = np.concatenate([f[0], f[-1], f[:, 0], f[:, -1]])
        # The synthetic scene has no pixel darker than 40; black would be < 20.
        assert ring.max(axis=1).min() >= 20


def test_violent_shake_beyond_the_budget_never_shows_a_border():
    frames, _ = shaky_clip(60, SIZE, FPS, shake_px=25.0, shake_deg=2.0, seed=9)
    out, recs = stabilize(frames)
    assert any(r.limit_factor < 1.0 for r in recs)  # the budget really was exceeded
    for f in out:
        ring = np.concatenate([f[0], f[-1], f[:, 0], f[:, -1]])
        assert ring.max(axis=1).min() >= 20


def test_crop_zero_shows_border_policy():
    frames, _ = shaky_clip(30, SIZE, FPS, shake_px=8.0, seed=10)
    cfg = StabilizerConfig().with_(render=RenderConfig(crop_percent=0, border="black"))
    st = Stabilizer(cfg, fps=FPS)
    out = [st.process(f) for f in frames]
    assert out[0].shape == frames[0].shape
    # With no crop budget the corrected frames uncover black somewhere.
    assert min(f.max(axis=2).min() for f in out[5:]) == 0


def test_adaptive_zoom_grows_under_violent_shake_and_relaxes_after():
    calm, _ = shaky_clip(150, SIZE, FPS, shake_px=0.5, shake_deg=0.0, seed=12)
    wild, _ = shaky_clip(90, SIZE, FPS, shake_px=12.0, shake_deg=1.0, seed=12)
    frames = wild + calm
    zooms = []
    cfg = StabilizerConfig().with_(render=RenderConfig(max_zoom=1.3))
    st = Stabilizer(cfg, fps=FPS, on_frame=lambda r: zooms.append(r.zoom))  # the zoom each frame was shown at
    out = [st.process(f) for f in frames]
    base = RenderConfig().zoom
    assert max(zooms[:90]) > base + 0.1  # it took more crop while the shake needed it
    assert max(zooms) <= 1.3 + 1e-9
    assert np.abs(np.diff(zooms)).max() <= 0.1 / FPS + 1e-9  # rate-limited: no jump
    assert zooms[-1] < max(zooms) - 0.05  # and gave the field of view back once calm
    for f in out:
        ring = np.concatenate([f[0], f[-1], f[:, 0], f[:, -1]])
        assert ring.max(axis=1).min() >= 20


@pytest.mark.parametrize("method", ["lag", "l1"])
def test_look_ahead_modes_are_visibly_steadier_than_the_live_filter(handheld, handheld_out, method):
    """Half a second of look-ahead (or the whole clip) is visibly steadier than the causal kalman,
    and steadier than the live default (lag 0.087 px, l1 0.040, planner-hp 0.124, kalman 0.257 on
    this gentle synthetic shake; planner-hp's motion model only starts in the clip's last second,
    and holding the pose instead gives 0.102; on the real clips lag is about 1.5x steadier, see
    the README)."""
    out, _ = stabilize(handheld[0], method=method)
    kalman = jitter_px(stabilize(handheld[0], method="kalman")[0], FPS)
    default = jitter_px(handheld_out[0], FPS)
    got = jitter_px(out, FPS)
    assert got < 0.6 * kalman, f"{method} {got:.2f} px vs kalman {kalman:.2f} px"
    assert got < 0.9 * default, f"{method} {got:.3f} px vs the default {default:.3f} px"
