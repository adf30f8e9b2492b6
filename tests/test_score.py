"""The score of a result: it must rank a stabilized clip above its input and catch what is wrong."""

import cv2
import numpy as np
import pytest

from stabcli import SmoothingConfig, StabilizerConfig
from stabcli.errors import StabError
from stabcli.job import stabilize_file
from stabcli.metrics import jitter_px
from stabcli.score import psnr_db, score_pair, stability_score
from stabcli.synth import write_clip

from .conftest import FPS, read_frames


@pytest.fixture(scope="module")
def clips(tmp_path_factory, handheld, tripod):
    d = tmp_path_factory.mktemp("score")
    shaky, still = d / "shaky.mp4", d / "tripod.mp4"
    write_clip(str(shaky), handheld[0], FPS)
    write_clip(str(still), tripod[0], FPS)
    steady = d / "steady.mp4"
    # kalman, not the default planner-hp: these tests pin the score, and the stability share (energy
    # of the output's motion in its lowest frequencies) is ill-defined for an output that holds
    # still: planner-hp leaves 0.10 px of jitter here (kalman 0.25) and what motion is left is the
    # estimate's white noise, a low share (0.04 against kalman's 0.39).
    stabilize_file(str(shaky), str(steady), StabilizerConfig().with_(smoothing=SmoothingConfig(method="kalman")))
    untouched = d / "none.mp4"  # the negative control: zoomed by the crop, never corrected
    stabilize_file(str(shaky), str(untouched), StabilizerConfig().with_(smoothing=SmoothingConfig(method="none")))
    return {"shaky": shaky, "tripod": still, "steady": steady, "none": untouched, "dir": d}


@pytest.fixture(scope="module")
def stabilized_score(clips):
    return score_pair(str(clips["shaky"]), str(clips["steady"]))


def test_stabilized_clip_scores_steadier_than_its_input(stabilized_score):
    r = stabilized_score
    assert r["frames"] == 90 and not r["frames_differ"]
    assert r["stability"] > 5 * r["input_stability"], r
    assert r["jitter_px"] * 4 < r["input_jitter_px"], r
    assert r["jitter_deg"] * 4 < r["input_jitter_deg"], r
    assert r["itf_psnr_db"] > r["input_itf_psnr_db"] + 5, r
    # The synthetic shake is 3 px and 0.4 deg RMS: the input's measurement must find it.
    assert 2.5 < r["input_jitter_px"] < 6 and 0.3 < r["input_jitter_deg"] < 0.6


def test_uncorrected_output_scores_no_better(clips, stabilized_score):
    r = score_pair(str(clips["shaky"]), str(clips["none"]))
    # Stability is blind to the 1.11x zoom; jitter grows by it.
    assert r["stability"] == pytest.approx(r["input_stability"], abs=0.03)
    assert r["jitter_px"] >= r["input_jitter_px"]
    assert r["stability"] < stabilized_score["stability"] / 5


def test_jitter_is_the_projects_metric(clips, stabilized_score):
    assert stabilized_score["jitter_px"] == pytest.approx(jitter_px(read_frames(clips["steady"]), FPS), rel=1e-9)
    assert stabilized_score["input_jitter_px"] == pytest.approx(jitter_px(read_frames(clips["shaky"]), FPS), rel=1e-9)


def test_tripod_clip_has_no_jitter(clips):
    r = score_pair(str(clips["tripod"]), str(clips["tripod"]))
    assert r["jitter_px"] < 0.1 and r["jitter_deg"] < 0.01


def test_cropping_ratio_sees_the_crop_zoom(stabilized_score):
    r = stabilized_score
    assert r["cropping_ratio"] == pytest.approx(0.9, abs=0.01)  # default 10 % crop = 1.11x zoom
    assert r["distortion"] > 0.98  # a similarity warp does not distort
    assert r["black_border_share"] == pytest.approx(0.0, abs=0.002)
    assert r["pairs_fitted"] >= 15  # every 5th of 90 frames


def test_clip_against_itself_is_neither_cropped_nor_distorted(clips):
    r = score_pair(str(clips["shaky"]), str(clips["shaky"]))
    assert r["cropping_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert r["distortion"] == pytest.approx(1.0, abs=1e-3)
    assert r["black_border_share"] == 0.0
    assert r["stability"] == r["input_stability"]


def test_black_border_and_distortion_are_caught(clips, handheld):
    # Shift every frame 12 px right with black fill, and squash it 10 % vertically.
    squash = np.array([[1.0, 0.0, 12.0], [0.0, 0.9, 9.0]])
    bad = [cv2.warpAffine(f, squash, (320, 180), borderMode=cv2.BORDER_CONSTANT) for f in handheld[0]]
    path = clips["dir"] / "bad.mp4"
    write_clip(str(path), bad, FPS)
    r = score_pair(str(clips["shaky"]), str(path), max_frames=30)
    assert r["frames"] == 30
    assert r["black_border_share"] > 0.15
    assert r["distortion"] == pytest.approx(0.9, abs=0.02)
    # Area scale: the output shows 1 / (1 * 0.9) of the input's height per pixel.
    assert r["cropping_ratio"] == pytest.approx(1 / np.sqrt(0.9), abs=0.02)


def test_different_lengths_are_reported(clips, handheld):
    short = clips["dir"] / "short.mp4"
    write_clip(str(short), handheld[0][:40], FPS)
    r = score_pair(str(clips["shaky"]), str(short))
    assert r["frames"] == 40 and r["frames_differ"]


def test_bad_inputs_are_errors_with_reasons(clips, tmp_path):
    with pytest.raises(StabError, match="no such file"):
        score_pair(str(tmp_path / "missing.mp4"), str(clips["steady"]))
    (tmp_path / "text.mp4").write_text("not a video\n" * 20)
    with pytest.raises(StabError):
        score_pair(str(clips["shaky"]), str(tmp_path / "text.mp4"))
    small = tmp_path / "small.mp4"
    write_clip(str(small), [np.full((90, 160, 3), 100, np.uint8)] * 3, FPS)
    with pytest.raises(StabError, match="frame size"):
        score_pair(str(clips["shaky"]), str(small))


def test_stability_score_definition():
    n = 120
    t = np.arange(n)
    slow = np.sin(2 * np.pi * 2 * t / n)  # bin 2 of 60: all energy in the lowest bins
    assert stability_score(slow) == pytest.approx(1.0, abs=1e-9)
    fast = np.sin(2 * np.pi * 20 * t / n)  # bin 20: none
    assert stability_score(fast) == pytest.approx(0.0, abs=1e-9)
    assert stability_score(slow + fast) == pytest.approx(0.5, abs=1e-9)
    assert stability_score(slow + 7.0) == pytest.approx(1.0, abs=1e-9)  # a steady pan (DC) is ignored
    noise = np.random.default_rng(0).normal(size=n)
    assert stability_score(noise) < 0.25
    assert np.isnan(stability_score(np.zeros(n)))


def test_psnr_definition():
    a = np.full((10, 10), 100, np.uint8)
    assert psnr_db(a, a) == 100.0
    b = a + np.uint8(1)  # MSE 1
    assert psnr_db(a, b) == pytest.approx(10 * np.log10(255**2), abs=1e-9)


def test_a_fit_that_does_not_register_the_frames_is_left_out(handheld):
    """A dark or unrelated frame can end ECC in a wild affine; it must not count as distortion."""
    from stabcli.score import fit_affine
    from stabcli.synth import make_canvas

    frame = handheld[0][0]
    other = make_canvas(frame.shape[1], frame.shape[0], seed=7)  # ECC ends in a wild affine here
    assert fit_affine(other, frame) is None
    good = fit_affine(frame, frame)
    assert good is not None and np.allclose(good[:, :2], np.eye(2), atol=1e-3)
