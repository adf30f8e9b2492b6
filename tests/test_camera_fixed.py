"""Parts of the picture fixed to the camera (telemetry, a hood) must not be taken for the scene."""

import cv2
import numpy as np
import pytest

from stabcli import Stabilizer, StabilizerConfig
from stabcli.config import FeatureConfig, SmoothingConfig
from stabcli.metrics import highpass_residual
from stabcli.motion.fixed import FixedLayers
from stabcli.synth import shaky_clip

from .conftest import FPS, SIZE

#: The overlay: a telemetry bar across the top and a textured hood over the bottom half.
BAR = (0, 0, 320, 35)
HOOD = (0, 90, 320, 90)


#: A smaller hood (the bottom 39 %), as a car's or a robot's: with the bar, 58 % of the frame.
SMALL_HOOD_TOP = 110


def cover(frames, hood_top=90):
    """The frames under a telemetry bar and a textured hood from ``hood_top`` down, fixed to the camera."""
    rng = np.random.default_rng(9)
    hood = cv2.GaussianBlur(rng.integers(40, 220, (SIZE[1] - hood_top, SIZE[0], 3)).astype(np.uint8), (3, 3), 0)
    covered = []
    for f in frames:
        f = f.copy()
        f[hood_top:] = hood
        cv2.rectangle(f, (0, 0), (319, 34), (30, 30, 30), -1)
        cv2.putText(f, "ALT 120m SPD 4.2 BAT 81%", (4, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        covered.append(f)
    return covered


@pytest.fixture(scope="module")
def clips():
    frames, truth = shaky_clip(90, SIZE, FPS, shake_px=3.0, shake_deg=0.0, seed=3)
    return frames, cover(frames), truth


#: The overlay tests compare a covered clip with the clean one through the kalman smoother: they pin
#: the motion side. With the default planner-hp the clean clip's reduction (43x; 71x holding a pose)
#: is so large that the covered clip's thinner scene (its estimate's noise), not the detection, sets the ratio; the
#: default's own figures are checked against kalman's on the same covered clip beside them.
MOTION_SMOOTHER = "kalman"


def jitter_reduction(frames, truth, ignore=(), auto=True, skip=0, method=MOTION_SMOOTHER):
    """Camera jitter over the jitter left in the output, from the known camera path (from frame ``skip``)."""
    recs = []
    features = FeatureConfig(ignore_px=ignore, auto_ignore=auto)
    cfg = StabilizerConfig().with_(features=features, smoothing=SmoothingConfig(method=method))
    st = Stabilizer(cfg, fps=FPS, on_frame=recs.append)
    for f in frames:
        st.push(f)
    corr = np.array([r.correction[:2] for r in recs])
    cam = np.stack([truth.x_px, truth.y_px], 1)
    shown = corr - (cam - cam[0])  # the picture moves against the camera; the correction moves it back

    def hf(x):
        h = highpass_residual(x, FPS)[5:-5][skip:]
        return float(np.sqrt((h**2).sum(1).mean()))

    return hf(cam) / hf(shown)


def test_ignored_overlay_stabilizes_as_well_as_no_overlay(clips):
    clean, covered, truth = clips
    without = jitter_reduction(clean, truth)
    assert without > 5
    # Negative control: half the corners sit on the hood, which says "no motion".
    assert jitter_reduction(covered, truth, auto=False) < 2
    with_ignore = jitter_reduction(covered, truth, (BAR, HOOD))
    assert with_ignore > 0.8 * without, (with_ignore, without)
    # The default smoother with the overlay ignored is at least as steady as kalman with it ignored.
    assert jitter_reduction(covered, truth, (BAR, HOOD), method=SmoothingConfig().method) >= with_ignore


def test_an_overlay_is_found_without_being_told(clips):
    """A telemetry bar and a hood (58 % of the frame): found from the tracks; after the first
    second, the scene is as steady as without them."""
    clean, _, truth = clips
    covered = cover(clean, SMALL_HOOD_TOP)
    skip = 25  # the evidence gathers over the first second (the metric already trims 5 frames)
    without = jitter_reduction(clean, truth, skip=skip)
    found = jitter_reduction(covered, truth, skip=skip)
    assert found > 0.85 * without, (found, without)
    assert jitter_reduction(covered, truth, skip=skip, method=SmoothingConfig().method) >= found
    # Negative control: the same overlay with the detection off drags the fit to "no motion".
    assert jitter_reduction(covered, truth, auto=False, skip=skip) < 0.5 * without


def test_the_layer_comes_with_the_tracks_and_changes_nothing(clips):
    """Asking for the tracks (overlays) brings the found cells along; the stabilization is the same."""
    covered = cover(clips[0], SMALL_HOOD_TOP)
    runs = []
    for record_tracks in (False, True):
        recs = []
        st = Stabilizer(StabilizerConfig(), fps=FPS, on_frame=recs.append, record_tracks=record_tracks)
        for f in covered:
            st.push(f)
        runs.append(recs)
    plain, traced = runs
    np.testing.assert_array_equal([r.correction for r in plain], [r.correction for r in traced])
    assert all(r.fixed_rects is None for r in plain)
    last = traced[-1]
    assert last.fixed_share > 0.1 and len(last.fixed_rects)
    # In input pixels, on the overlay: the bar (y < 35) or the hood (y >= 110).
    ys = last.fixed_rects[:, 1] + last.fixed_rects[:, 3] / 2
    assert ((ys < 40) | (ys > SMALL_HOOD_TOP - 8)).all(), ys


#: Boards in front of a tripod: (width, height, left, top, motion). "shaking": jolted about like a
#: hand-held camera's view; "crossing": carried across at 90 px/s. The wide one is 80 % of the
#: frame's width (a scene seen between a bar and a hood spans it all), the band the full width
#: but a fifth of its height, on a blank wall (a scene needs a bounding box over 30 % of the frame).
BOARDS = {"shaking": (200, 120, 60, 30, "shaking"), "crossing": (200, 120, -200, 30, "crossing"),
          "wide": (256, 90, 32, 45, "shaking"), "band": (340, 36, -10, 40, "shaking")}


def _tripod_with(kind: str, n: int = 150):
    """A still camera and a big textured board in front of it (``BOARDS``)."""
    bw, bh, left, top, motion = BOARDS[kind]
    frames, _ = shaky_clip(n, SIZE, FPS, shake_px=0.0, shake_deg=0.0, seed=4)
    if kind == "band":  # a blank wall above a textured floor (40 %): too little to fill the cap
        frames = [np.concatenate([np.full((108, SIZE[0], 3), 120, np.uint8), f[108:]]) for f in frames]
    rng = np.random.default_rng(5)
    board = cv2.GaussianBlur(rng.integers(30, 230, (bh, bw, 3)).astype(np.uint8), (3, 3), 0)
    out = []
    for i, f in enumerate(frames):
        f = f.copy()
        if motion == "shaking":
            x, y = int(left + rng.normal(0, 4)), int(top + rng.normal(0, 4))
        else:
            x, y = left + 3 * i, top
        x0, x1 = max(0, x), min(SIZE[0], x + bw)
        y0, y1 = max(0, y), min(SIZE[1], y + bh)
        if x1 > x0:
            f[y0:y1, x0:x1] = board[y0 - y:y1 - y, x0 - x:x1 - x]
        out.append(f)
    return out


@pytest.mark.parametrize("kind", sorted(BOARDS))
def test_a_big_mover_in_front_of_a_tripod_is_not_taken_for_the_scene(kind):
    """The still background is the scene: never masked as "fixed to the camera" because a board moves."""
    recs = []
    st = Stabilizer(StabilizerConfig(), fps=FPS, on_frame=recs.append)
    masked = 0
    for f in _tripod_with(kind):
        st.push(f)
        masked = max(masked, int(st.estimator.fixed.mask.sum()))
    corr = np.array([r.correction[:2] for r in recs])
    assert masked == 0
    # Nothing shakes like a camera here, so the detection must change nothing at all.
    off = []
    st = Stabilizer(StabilizerConfig().with_(features=FeatureConfig(auto_ignore=False)), fps=FPS, on_frame=off.append)
    for f in _tripod_with(kind):
        st.push(f)
    np.testing.assert_allclose(corr, [r.correction[:2] for r in off], atol=1e-9)


def test_a_layer_over_most_of_the_frame_is_not_taken_on(clips):
    """The 69 % overlay: the rest (31 %) is too little to be sure it is the scene; nothing is masked."""
    st = Stabilizer(StabilizerConfig(), fps=FPS)
    for f in clips[1]:
        st.push(f)
        assert not st.estimator.fixed.mask.any()


def test_a_roll_only_shake_is_shake():
    """A camera that only rolls (about the centre, where the scene barely moves) is shaking too:
    the layer is found and the roll taken out, if less well than without the overlay (the scene
    is then a strip across the middle)."""
    frames, truth = shaky_clip(90, SIZE, FPS, shake_px=0.0, shake_deg=2.0, seed=3)
    covered = cover(frames, SMALL_HOOD_TOP)

    def roll_reduction(frames, auto):
        recs = []
        st = Stabilizer(StabilizerConfig().with_(features=FeatureConfig(auto_ignore=auto)), fps=FPS,
                        on_frame=recs.append)
        for f in frames:
            st.push(f)
        shown = np.array([r.correction[2] for r in recs]) - (truth.angle_rad - truth.angle_rad[0])

        def hf(x):
            return float(np.sqrt((highpass_residual(x[:, None], FPS)[30:-5] ** 2).mean()))

        return hf(truth.angle_rad) / hf(shown), recs

    clean, _ = roll_reduction(frames, True)
    off, _ = roll_reduction(covered, False)
    found, recs = roll_reduction(covered, True)
    assert clean > 5 and off < 1.5  # negative control: the overlay holds the fit
    assert found > 3 and max(r.fixed_share for r in recs) > 0.2, found


def _tracks(rng, shift, logo_moves):
    """One frame's tracks: 80 scene points moved by ``shift``, 10 on a logo (top left) still or not."""
    scene = rng.uniform([0, 60], [640, 360], (80, 2))
    logo = rng.uniform([0, 0], [80, 40], (10, 2))
    a = np.concatenate([scene, logo])
    b = a + np.concatenate([np.repeat([shift], 80, 0), np.repeat([shift if logo_moves else (0, 0)], 10, 0)])
    return a, b + rng.normal(0, 0.03, a.shape)


def test_a_layer_is_masked_while_it_stays_and_released_when_it_moves_with_the_scene():
    rng = np.random.default_rng(1)
    layers = FixedLayers()
    logo_cell = (np.array([[10.0, 10.0]]), (360, 640))
    history = []
    for i in range(120):
        shift = rng.normal(0, 3, 2)  # hand-held shake, no drift
        a, b = _tracks(rng, shift, logo_moves=i >= 60)
        layers.update(a, b, (360, 640))
        history.append(bool(layers.masked(*logo_cell)[0]))
    assert all(history[10:60]), "masked within a third of a second and while it stays"
    assert not any(history[100:]), "released once it moves with the scene"
    assert layers.mask.sum() <= 6  # only the logo's cells


def test_a_pan_is_not_shake():
    """A steady pan with a still logo: no evidence (a pan past a still part is not told from a fixed one)."""
    rng = np.random.default_rng(2)
    layers = FixedLayers()
    for _ in range(90):
        a, b = _tracks(rng, (4.0, 0.0) + rng.normal(0, 0.5, 2), logo_moves=False)
        layers.update(a, b, (360, 640))
    assert not layers.mask.any()


def test_no_auto_ignore_reaches_the_config():
    from stabcli.settings import build_config

    assert build_config().features.auto_ignore
    assert not build_config(auto_ignore=False).features.auto_ignore


def test_the_command_finds_the_overlay_says_so_and_the_video_is_steadier(clips, tmp_path):
    """End to end on an encoded file: the summary names the layer; --no-auto-ignore keeps the shake."""
    from stabcli.metrics import jitter_px
    from stabcli.synth import write_clip

    from .conftest import read_frames
    from .test_cli import run_cli

    clip = tmp_path / "overlay.mp4"
    write_clip(str(clip), cover(clips[0], SMALL_HOOD_TOP), FPS)
    code, text = run_cli(clip, "-o", tmp_path / "auto.mp4", "--stats-json", tmp_path / "s.json")
    assert code == 0, text
    assert "fixed to the camera" in text and "left out of the fit" in text
    import json

    run = json.loads((tmp_path / "s.json").read_text())["run"]
    assert run["fixed_layer_frames"] > 40 and 0.2 < run["fixed_layer_share_max"] <= FixedLayers.MAX_MASKED_SHARE
    assert run_cli(clip, "-o", tmp_path / "off.mp4", "-q", "--no-auto-ignore")[0] == 0

    def scene_jitter(path):  # measured on the scene between the bar and the hood
        return jitter_px([f[40:SMALL_HOOD_TOP - 5] for f in read_frames(path)], FPS)

    assert scene_jitter(tmp_path / "auto.mp4") < 0.5 * scene_jitter(tmp_path / "off.mp4")


def test_ignore_rectangles_that_cannot_mean_what_they_say_are_answered_before_the_first_frame(tmp_path):
    """--ignore 0,0,99999,99999 was taken without a word: every frame fell back, exit 0."""
    from stabcli.synth import write_clip

    from .test_cli import run_cli

    clip = tmp_path / "in.mp4"
    write_clip(str(clip), shaky_clip(20, SIZE, FPS, shake_px=2.0, seed=3)[0], FPS)
    code, text = run_cli(clip, "-o", tmp_path / "a.mp4", "-q", "--ignore", "0,0,99999,99999")
    assert code == 2 and "leaves nothing of the 320x180 frame" in text and not (tmp_path / "a.mp4").exists()
    code, text = run_cli(clip, "-o", tmp_path / "b.mp4", "-q", "--ignore", "0,0,160,180", "--ignore", "160,0,200,99")
    assert code == 0 and "warning" not in text  # most of the frame, not all of it
    code, text = run_cli(clip, "-o", tmp_path / "c.mp4", "-q", "--ignore", "400,0,10,10")
    assert code == 0 and "--ignore 400,0,10,10 lies outside the 320x180 frame: it ignores nothing" in text
