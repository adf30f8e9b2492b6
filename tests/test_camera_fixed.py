"""Parts of the picture fixed to the camera (telemetry, a hood) must not be taken for the scene."""

import cv2
import numpy as np
import pytest

from stabcli import Stabilizer, StabilizerConfig
from stabcli.config import FeatureConfig
from stabcli.metrics import highpass_residual
from stabcli.synth import shaky_clip

from .conftest import FPS, SIZE

#: The overlay: a telemetry bar across the top and a textured hood over the bottom half.
BAR = (0, 0, 320, 35)
HOOD = (0, 90, 320, 90)


@pytest.fixture(scope="module")
def clips():
    frames, truth = shaky_clip(90, SIZE, FPS, shake_px=3.0, shake_deg=0.0, seed=3)
    hood = cv2.GaussianBlur(np.random.default_rng(9).integers(40, 220, (90, 320, 3)).astype(np.uint8), (3, 3), 0)
    covered = []
    for f in frames:
        f = f.copy()
        f[90:] = hood
        cv2.rectangle(f, (0, 0), (319, 34), (30, 30, 30), -1)
        cv2.putText(f, "ALT 120m SPD 4.2 BAT 81%", (4, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        covered.append(f)
    return frames, covered, truth


def jitter_reduction(frames, truth, ignore=()):
    """Camera jitter over the jitter left in the output, from the known camera path."""
    recs = []
    st = Stabilizer(StabilizerConfig().with_(features=FeatureConfig(ignore_px=ignore)), fps=FPS, on_frame=recs.append)
    for f in frames:
        st.push(f)
    corr = np.array([r.correction[:2] for r in recs])
    cam = np.stack([truth.x_px, truth.y_px], 1)
    shown = corr - (cam - cam[0])  # the picture moves against the camera; the correction moves it back

    def hf(x):
        h = highpass_residual(x, FPS)[5:-5]
        return float(np.sqrt((h**2).sum(1).mean()))

    return hf(cam) / hf(shown)


def test_ignored_overlay_stabilizes_as_well_as_no_overlay(clips):
    clean, covered, truth = clips
    without = jitter_reduction(clean, truth)
    assert without > 5
    # Negative control: half the corners sit on the hood, which says "no motion".
    assert jitter_reduction(covered, truth) < 2
    with_ignore = jitter_reduction(covered, truth, (BAR, HOOD))
    assert with_ignore > 0.8 * without, (with_ignore, without)


def test_bad_ignore_rectangle_is_refused_before_the_first_frame(tmp_path):
    from .test_cli import run_cli

    code, out = run_cli(tmp_path / "missing.mp4", "-o", tmp_path / "o.mp4", "--ignore", "10,10,0,5")
    assert code == 2 and "--ignore" in out
    code, out = run_cli(tmp_path / "missing.mp4", "-o", tmp_path / "o.mp4", "--ignore", "1,2,3")
    assert code == 2 and "x,y,w,h" in out
