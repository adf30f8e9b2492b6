"""Offline modes: the l1 optimal path and the automatic crop, in two passes over a file."""

import gc
import weakref

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli import RenderConfig, SmoothingConfig, Stabilizer, StabilizerConfig
from stabcli.cli import main
from stabcli.geometry import frame_warp, window_inside
from stabcli.metrics import jitter_px
from stabcli.offline import detect_motion, plan_path, stabilize_two_pass
from stabcli.render.zoom_plan import ease_factors
from stabcli.smoothing import Stream
from stabcli.smoothing.l1 import WEIGHTS, L1Smoother, solve_path, solve_window
from stabcli.synth import shaky_clip

from .conftest import FPS, SIZE, probe, read_frames

L1 = StabilizerConfig().with_(smoothing=SmoothingConfig(method="l1"))
AUTO = StabilizerConfig().with_(render=RenderConfig(auto_crop=True))
STREAM = Stream(FPS, (640, 360), 1 / 0.9)


def shaky_path(n=300, seed=0, pan_px_per_frame=0.0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[:, 0] = pan_px_per_frame * np.arange(n) + 6 * np.sin(2 * np.pi * 2.7 * t) + rng.normal(0, 1.5, n)
    path[:, 1] = 5 * np.sin(2 * np.pi * 3.9 * t + 1) + rng.normal(0, 1.5, n)
    path[:, 2] = 0.006 * np.sin(2 * np.pi * 1.9 * t)
    path[:, 3] = 0.003 * np.sin(2 * np.pi * 0.8 * t)
    return path


def l1_cost(p, stream=STREAM):
    px = p * stream.axis_px
    return sum(w * np.abs(np.diff(px, k, axis=0)).sum() for k, w in zip((1, 2, 3), WEIGHTS))


def test_l1_path_holds_still_or_moves_at_constant_speed():
    """An L1 path is piecewise: constant, linear or parabolic, so its jerk is zero almost everywhere."""
    raw = shaky_path(pan_px_per_frame=2.0)
    p = solve_path(raw, STREAM)
    jerk = np.abs(np.diff(p[:, :2], 3, axis=0))
    assert (jerk < 1e-6).mean() > 0.9
    # Where the camera only shakes (y), the path holds still or moves straight most of the time.
    assert (np.abs(np.diff(p[:, 1], 2)) < 1e-6).mean() > 0.7
    # ... and it still pans: it follows the 2 px/frame move, not a fixed point.
    assert abs((p[-1, 0] - p[0, 0]) / (len(p) - 1) - 2.0) < 0.2


def test_l1_keeps_the_crop_window_inside_every_frame():
    raw = shaky_path(seed=1)
    p = solve_path(raw, STREAM)
    for corr in p - raw:
        assert window_inside(frame_warp(corr, STREAM.zoom, STREAM.size), STREAM.size)
    # The budget is used: the correction is not trivially small.
    assert np.abs(p - raw)[:, 0].max() > 5


def test_l1_works_with_a_small_crop():
    """A 1 % crop is a small budget, not none: the margin kept for linearisation scales with it."""
    raw = shaky_path(seed=7)
    small = Stream(FPS, (640, 360), 1 / 0.99)
    p = solve_path(raw, small)
    corr = p - raw
    assert np.abs(corr[:, 0]).max() > 1.5  # about 3 px of budget a side
    for c in corr:
        assert window_inside(frame_warp(c, small.zoom, small.size), small.size)


def test_l1_zoom_cannot_buy_translation():
    """A zoom-in correction would let any offset 'fit'; it is charged against the crop budget instead."""
    raw = shaky_path(seed=2)
    raw[:, 0] += 40 * np.sin(2 * np.pi * 0.5 * np.arange(len(raw)) / FPS)  # larger than the 32 px budget
    p = solve_path(raw, STREAM)
    assert np.abs(p - raw)[:, 3].max() < 0.011


def test_windows_join_smoothly_and_cost_about_one_solve():
    raw = shaky_path(400, seed=3, pan_px_per_frame=1.0)
    whole = solve_window(raw, STREAM)
    windowed = solve_path(raw, STREAM, window=120, overlap=40)
    assert l1_cost(windowed) < 1.1 * l1_cost(whole)
    steps = np.abs(np.diff(windowed[:, 0]))
    assert steps.max() < 3.0  # no jump where two windows meet (the pan is 1 px/frame)


def test_window_head_is_pinned():
    raw = shaky_path(100, seed=4)
    head = raw[:3] + np.array([1.0, -1.0, 0.0, 0.0])
    p = solve_window(raw, STREAM, head)
    np.testing.assert_allclose(p[:3], head, atol=1e-6)


def test_scene_cut_splits_the_solve():
    a, b = shaky_path(150, seed=5), shaky_path(150, seed=6) + np.array([300.0, 0, 0, 0])
    sm = L1Smoother(STREAM)
    for r in a:
        sm.push(r, 1 / FPS)
    sm.reset(a[-1])
    for r in b:
        sm.push(r, 1 / FPS)
    p = np.array([s.path for s in sm.flush()])
    np.testing.assert_allclose(p[150:], solve_path(b, STREAM), atol=1e-6)


def test_l1_needs_a_crop_budget():
    from stabcli.smoothing import make_smoother

    with pytest.raises(ValueError, match="crop budget"):
        make_smoother(SmoothingConfig(method="l1"), FPS, zoom=1.0)


def test_single_pass_stabilizer_refuses_l1_with_a_pointer_to_two_passes(handheld):
    st = Stabilizer(L1, fps=FPS)
    with pytest.raises(ValueError, match="two passes"):
        st.push(handheld[0][0])


def test_l1_beats_the_live_filter_on_handheld_shake(handheld):
    frames = handheld[0]
    out = list(stabilize_two_pass(lambda: frames, L1, FPS))
    assert len(out) == len(frames)
    before, after = jitter_px(frames, FPS), jitter_px(out, FPS)
    st = Stabilizer(StabilizerConfig(), fps=FPS)
    live = [o for f in frames for o in st.push(f)]
    assert after * 10 <= before, f"{before:.2f} -> {after:.2f}"
    assert after < 0.5 * jitter_px(live, FPS)
    # No border: every output pixel row and column at the edge is picture.
    for f in out[::10]:
        assert f[0].max() > 0 and f[-1].max() > 0 and f[:, 0].max() > 0 and f[:, -1].max() > 0


def test_first_pass_keeps_no_pictures(handheld):
    """Only the motion stays in memory between the passes: at most a couple of frames are alive at once."""
    alive = []

    def frames():
        for f in handheld[0]:
            c = f.copy()
            alive.append(weakref.ref(c))
            yield c

    motion = detect_motion(((f, None) for f in frames()), L1, FPS)
    gc.collect()
    assert len(motion) == len(handheld[0])
    assert sum(r() is not None for r in alive) <= 2


def test_auto_crop_keeps_the_whole_picture_of_a_still_shot(tripod):
    plan = plan_path(detect_motion(((f, None) for f in tripod[0]), AUTO, FPS), AUTO)
    assert plan.zoom == 1.0


def test_auto_crop_zooms_less_for_less_shake():
    calm, _ = shaky_clip(90, SIZE, FPS, shake_px=1.0, shake_deg=0.1, seed=8)
    rough, _ = shaky_clip(90, SIZE, FPS, shake_px=3.0, shake_deg=0.4, seed=8)
    z = [plan_path(detect_motion(((f, None) for f in c), AUTO, FPS), AUTO).zoom for c in (calm, rough)]
    assert 1.0 < z[0] < z[1] <= RenderConfig().zoom + 1e-9
    out = list(stabilize_two_pass(lambda: calm, AUTO, FPS))
    for f in out:
        assert f[0].max() > 0 and f[-1].max() > 0 and f[:, 0].max() > 0 and f[:, -1].max() > 0


def test_plan_knows_which_frame_it_was_made_for(handheld):
    frames = handheld[0][:20]
    motion = detect_motion(((f, i / FPS) for i, f in enumerate(frames)), L1, FPS)
    plan = plan_path(motion, L1)
    assert plan.matches(5, 5 / FPS) and not plan.matches(5, 6 / FPS) and not plan.matches(20, 20 / FPS)


def test_offline_easing_never_exceeds_what_fits():
    need = np.ones(100)
    need[50] = 0.3
    need[80:83] = 0.6
    f = ease_factors(need, FPS)
    assert (f <= need + 1e-12).all()
    assert f[40] < 1.0  # it eases in before the frame that needs it
    assert np.abs(np.diff(f)).max() < 0.2  # no step


# ----------------------------------------------------------------- the command

def run_cli(*args, input=None):
    res = CliRunner().invoke(main, [str(a) for a in args], input=input, catch_exceptions=False)
    return res.exit_code, res.output


def test_cli_l1_keeps_frames_and_audio_and_is_steadier(tmp_path, clip_with_audio, handheld):
    out = tmp_path / "l1.mp4"
    code, text = run_cli(clip_with_audio, "-o", out, "--smoother", "l1")
    assert code == 0, text
    assert "automatic crop" in text
    info = probe(out)
    assert info["frames"] == 90 and info["fps"] == pytest.approx(FPS) and info["audio"]
    assert jitter_px(read_frames(out), FPS) * 5 <= jitter_px(handheld[0], FPS)


def test_cli_l1_with_a_fixed_crop(tmp_path, clip_with_audio):
    out = tmp_path / "l1.mp4"
    code, text = run_cli(clip_with_audio, "-o", out, "--smoother", "l1", "--crop", "5")
    assert code == 0, text
    assert "automatic crop" not in text


@pytest.mark.parametrize("args, needle", [
    (["--smoother", "l1", "--crop", "0"], "needs a crop budget"),
    (["--crop", "wide"], "not a percentage or auto"),
    (["--crop", "auto", "--max-zoom", "3"], "at most 2"),
    (["--smoother", "l1", "--crop", "5", "--max-zoom", "1.2"], "use --crop auto"),
    (["--smoother", "l1", "--show-tracks", "t.mp4"], "not available with l1"),
])
def test_cli_offline_usage_errors_come_before_any_work(tmp_path, clip_with_audio, args, needle):
    code, text = run_cli(clip_with_audio, "-o", tmp_path / "x.mp4", *args)
    assert code == 2 and needle in text and "Traceback" not in text
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.parametrize("args", [["--smoother", "l1"], ["--crop", "auto"]])
def test_cli_offline_modes_refuse_a_pipe_in_one_line(tmp_path, handheld, args):
    import subprocess
    import sys

    raw = b"".join(f.tobytes() for f in handheld[0][:10])
    res = subprocess.run([sys.executable, "-m", "stabcli", "-", "-o", str(tmp_path / "x.mp4"), *args, "-q",
                          "--input-format", "rawvideo", "--size", f"{SIZE[0]}x{SIZE[1]}", "--pix-fmt", "bgr24",
                          "--fps", "30"], input=raw, capture_output=True, timeout=60)
    lines = [ln for ln in res.stderr.decode().splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr  # a setting this input cannot take
    assert "reads the input twice" in lines[0]
    assert not (tmp_path / "x.mp4").exists()


def test_one_jolt_does_not_set_the_crop_of_the_whole_clip():
    from stabcli.motion import MotionEstimate
    from stabcli.offline import MotionPass

    def plan_for(motion):
        est = [MotionEstimate(m, "lk") for m in motion]
        return plan_path(MotionPass(FPS, (640, 360), est, [1 / FPS] * len(est), [None] * len(est)), AUTO)

    # 50 s of calm hand-held shake with one bump: the camera jumps and comes back.
    calm = np.diff(shaky_path(1500, seed=9) * [0.4, 0.4, 0.3, 0.3], axis=0, prepend=0)
    jolt = calm.copy()
    jolt[750] += [45.0, 30.0, 0, 0]
    jolt[752] -= [45.0, 30.0, 0, 0]
    quiet, bumped = plan_for(calm), plan_for(jolt)
    assert bumped.zoom_needed > quiet.zoom_needed + 0.02  # the bump alone would need a bigger crop
    assert bumped.zoom < quiet.zoom + 0.01  # ... but does not get it
    assert bumped.factor[740:770].min() < 1.0  # it is eased off there instead
    size = (640, 360)
    for corr in bumped.path - bumped.raw:  # and no frame shows a border
        assert window_inside(frame_warp(corr, bumped.zoom, size), size, margin_px=0.5)


def test_shake_beyond_the_budget_is_eased_and_never_shows_a_border():
    from stabcli.motion import MotionEstimate
    from stabcli.offline import MotionPass

    rough = np.diff(shaky_path(300, seed=10) * [6.0, 6.0, 3.0, 3.0], axis=0, prepend=0)  # ~40 px shake
    est = [MotionEstimate(m, "lk") for m in rough]
    plan = plan_path(MotionPass(FPS, (640, 360), est, [1 / FPS] * 300, [None] * 300), AUTO)
    assert plan.zoom == pytest.approx(RenderConfig().zoom, abs=1e-3)  # the whole budget is used
    assert (plan.factor < 1).sum() > 10
    for corr in plan.path - plan.raw:
        assert window_inside(frame_warp(corr, plan.zoom, (640, 360)), (640, 360), margin_px=0.5)
