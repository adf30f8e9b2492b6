"""The motion estimator recovers known motion and fails as a value, never by raising."""

import numpy as np
import pytest

from stabcli.config import FeatureConfig, MotionConfig, MotionModel
from stabcli.motion import MotionEstimator, analysis_gray
from stabcli.synth import CameraPath, make_canvas, render


def two_frames(dx=0.0, dy=0.0, da=0.0, size=(640, 360)):
    canvas = make_canvas(1200, 800, seed=5)
    path = CameraPath(np.array([0.0, dx]), np.array([0.0, dy]), np.array([0.0, da]))
    return list(render(canvas, path, size, noise_sigma=1.0))


def estimate_pair(frames, **motion_kw):
    est = MotionEstimator(FeatureConfig(), MotionConfig(**motion_kw))
    out = []
    for f in frames:
        g, s = analysis_gray(f, 640)
        out.append(est.estimate(g, s))
    return out


@pytest.mark.parametrize("dx,dy,da", [(5.0, -3.0, 0.0), (-12.0, 7.5, 0.01), (0.3, 0.2, -0.004), (60.0, -40.0, 0.0)])
def test_recovers_camera_motion(dx, dy, da):
    first, e = estimate_pair(two_frames(dx, dy, da))
    assert first.method == "first" and first.ok
    assert e.ok, e.failure
    # The camera moving right makes the picture move left.
    np.testing.assert_allclose(e.params[:2], [-dx, -dy], atol=0.15)
    assert e.params[2] == pytest.approx(-da, abs=5e-4)
    assert e.params[3] == pytest.approx(0.0, abs=1e-3)
    assert e.inliers >= 30


def test_full_resolution_units_when_analysed_small():
    frames = two_frames(10.0, 4.0, size=(1280, 720))
    _, e = estimate_pair(frames)
    np.testing.assert_allclose(e.params[:2], [-10.0, -4.0], atol=0.3)


@pytest.mark.parametrize("model,dof", [("translation", 2), ("rigid", 3), ("similarity", 4), ("affine", 4),
                                       ("homography", 4)])
def test_motion_models(model, dof):
    _, e = estimate_pair(two_frames(4.0, 2.0, 0.01), model=MotionModel(model))
    assert e.ok
    if dof == 2:
        assert e.params[2] == 0.0
    else:
        assert e.params[2] == pytest.approx(-0.01, abs=1e-3)


def test_blank_noise_and_cut_are_values_not_exceptions():
    f = two_frames(2.0, 1.0)
    rng = np.random.default_rng(0)
    black = np.zeros_like(f[0])
    noise = rng.integers(0, 256, f[0].shape, dtype=np.uint8)
    other = make_canvas(640, 360, seed=99)[:, ::-1].copy()
    other = (255 - other).astype(np.uint8)
    seq = [f[0], f[1], black, black, f[0], noise, f[1], other]
    ests = estimate_pair(seq)
    assert [e.ok for e in ests[:2]] == [True, True]
    assert "blank" in ests[2].failure and np.all(ests[2].params == 0)
    assert not ests[3].ok
    assert not ests[5].ok and not ests[6].ok  # into and out of the noise frame
    assert ests[7].scene_cut and ests[7].failure == "scene cut"
    for e in ests:
        assert np.all(np.isfinite(e.params))


def test_violent_jolt_beyond_lk_range_falls_back_to_phase_correlation():
    # 150 px in one frame at 640 px: past what LK's pyramid follows.
    _, e = estimate_pair(two_frames(150.0, 0.0))
    assert e.method in ("phase", "lk")
    if e.method == "phase":
        assert e.failure is not None  # counted as a fallback
    assert e.params[0] == pytest.approx(-150.0, abs=2.0)


def _perspective_pair(shift_px: float):
    """A ground plane seen at a slant (a drone looking forward and down), the camera sliding sideways.

    Points near the horizon move less than points below: no similarity fits the
    whole picture, a homography does.
    """
    import cv2

    canvas = make_canvas(900, 700, seed=11)
    w, h = 640, 360
    src = np.float32([[130, 100], [770, 100], [0, 700], [900, 700]])
    out = []
    for s in (0.0, shift_px):
        dst = np.float32([[0, 0], [w, 0], [0, h], [w, h]])
        mat = cv2.getPerspectiveTransform(src + np.float32([s, 0]), dst)
        out.append(cv2.warpPerspective(canvas, mat, (w, h), flags=cv2.INTER_LINEAR))
    return out


def test_homography_keeps_the_whole_slanted_plane():
    frames = _perspective_pair(12.0)
    _, sim = estimate_pair(frames, model=MotionModel.SIMILARITY)
    _, hom = estimate_pair(frames, model=MotionModel.HOMOGRAPHY)
    assert hom.ok, hom.failure
    assert hom.inliers >= 0.95 * hom.tracked  # the whole plane
    assert sim.inliers < 0.85 * sim.tracked  # a band of it
    # The sideways slide is recovered as a sideways motion, no rotation.
    assert hom.params[0] < -5 and abs(hom.params[2]) < 0.01


def test_homography_rejects_wild_perspective():
    from stabcli.motion.estimator import _homography_fit

    rng = np.random.default_rng(0)
    a = rng.uniform(-300, 300, (200, 2))
    hmat = np.array([[1.0, 0, 0], [0, 1.0, 0], [0.002, 0.0, 1.0]])  # 60 % scale change across the frame
    ah = np.hstack([a, np.ones((200, 1))]) @ hmat.T
    b = ah[:, :2] / ah[:, 2:]
    mat, inl, why = _homography_fit(a.astype(np.float32), b.astype(np.float32), MotionConfig(), (640, 360))
    assert mat is None and "perspective" in why
