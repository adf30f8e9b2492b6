"""Drastic motion and feature loss: the original design crashed here; this one must not."""

import re

import numpy as np
import pytest

from stabcli import Stabilizer, StabilizerConfig
from stabcli.synth import make_canvas, shaky_clip, write_clip

from .conftest import FPS, SIZE, probe
from .test_cli import run_cli


def torture_clip():
    """Shaky frames with black, white, noise, a cut to another scene and a violent jolt."""
    frames, _ = shaky_clip(80, SIZE, FPS, shake_px=3.0, seed=13)
    w, h = SIZE
    rng = np.random.default_rng(1)
    frames[10] = np.zeros_like(frames[10])
    frames[11] = np.zeros_like(frames[11])
    frames[20] = np.full_like(frames[20], 255)
    frames[30] = rng.integers(0, 256, frames[30].shape, dtype=np.uint8)
    other = make_canvas(w, h, seed=77)[::-1].copy()
    for i in range(45, 60):  # a different shot
        frames[i] = np.roll(other, 2 * (i - 45), axis=1)
    frames[70] = np.roll(frames[70], 60, axis=1)  # a jolt of 60 px in one frame, then back
    return frames


def test_library_survives_every_fault():
    frames = torture_clip()
    st = Stabilizer(StabilizerConfig(), fps=FPS)
    out = [st.process(f) for f in frames]
    assert len(out) == len(frames) and all(o.shape == frames[0].shape for o in out)
    assert all(np.isfinite(o).all() for o in out)
    assert st.stats.fallback_frames >= 5  # blank x2, white, noise in/out, cut: all counted
    assert st.stats.scene_cuts >= 1


def test_cli_survives_every_fault_and_reports_fallbacks(tmp_path):
    src = tmp_path / "torture.mp4"
    write_clip(str(src), torture_clip(), FPS)
    out = tmp_path / "out.mp4"
    code, text = run_cli(src, "-o", out)
    assert code == 0, text
    assert probe(out)["frames"] == 80
    assert "frames fell back" in text.strip().splitlines()[-1]


def test_one_frame_video(tmp_path):
    src = tmp_path / "one.mp4"
    frames, _ = shaky_clip(1, SIZE, FPS)
    write_clip(str(src), frames, FPS)
    out = tmp_path / "out.mp4"
    assert run_cli(src, "-o", out, "-q")[0] == 0
    assert probe(out)["frames"] == 1


def test_odd_frame_size_is_encoded(tmp_path):
    src = tmp_path / "odd.mkv"
    frames, _ = shaky_clip(20, (321, 181), FPS)
    write_clip(str(src), frames, FPS, codec="ffv1")
    out = tmp_path / "out.mp4"
    code, text = run_cli(src, "-o", out, "-q")
    assert code == 0, text
    p = probe(out)
    # H.264 4:2:0 needs even sides: one column and one row are dropped, nothing else.
    assert (p["width"], p["height"], p["frames"]) == (320, 180, 20)


def test_an_interrupt_inside_push_keeps_outputs_aligned_with_inputs(handheld):
    """A frame lost inside an interrupted warp takes only itself: every later output keeps its own tag."""
    from stabcli import SmoothingConfig

    st = Stabilizer(StabilizerConfig().with_(smoothing=SmoothingConfig(method="lag", lag_frames=5)), fps=30)
    frames = handheld[0][:40]
    for i, f in enumerate(frames[:20]):
        st.push_tagged(f, tag=i)
    warp, calls = st._renderer.warp, []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return warp(*a, **k)

    st._renderer.warp = interrupted
    try:
        st.push_tagged(frames[20], tag=20)
    except KeyboardInterrupt:
        pass
    outs = st.flush_tagged()
    # Frame 15 was lost inside the interrupted warp; the flushed ones are 16-20, each with its own tag.
    assert [o.tag for o in outs] == [o.record.index for o in outs] == [16, 17, 18, 19, 20]


# --- a bad frame given to the library is refused and changes nothing ------------------------------

LIVE_SMOOTHERS = ["planner-hp", "kalman", "lag", "tripod"]


def _outputs(stab, frames, bad=None, at=None, bad_luma=None):
    """Every output of a run over ``frames``; ``bad`` (a frame) or ``bad_luma`` (the luma of frame
    ``at``) is given before frame ``at`` and must be refused with a ValueError."""
    out = []
    for i, f in enumerate(frames):
        if i == at:
            with pytest.raises(ValueError):
                if bad_luma is not None:
                    stab.push_tagged(f, luma=bad_luma, tag="bad")
                else:
                    stab.push_tagged(bad, tag="bad")
        out += stab.push_tagged(f, tag=i)
    out += stab.flush_tagged()
    return out


def _same_run(a, b):
    assert [o.tag for o in a] == [o.tag for o in b] == list(range(len(a)))
    for x, y in zip(a, b):
        assert np.array_equal(x.image, y.image), x.tag
        assert np.array_equal(x.record.smoothed_path, y.record.smoothed_path), x.tag
        assert x.record.time_s == y.record.time_s, x.tag


def _bad_frames(f):
    """HxWx1, HxWx2, float, int16, 0x0, Wx0, a frame of another size, a 4-D array, a list of ints."""
    return [f[:, :, :1], np.ascontiguousarray(f[:, :, :2]), f.astype(np.float32), f.astype(np.int16),
            np.zeros((0, 0, 3), np.uint8), np.zeros((f.shape[0], 0, 3), np.uint8), f[:-2], f[None],
            [[1, 2], [3, 4]]]


@pytest.mark.parametrize("method", LIVE_SMOOTHERS)
def test_a_refused_frame_changes_nothing(handheld, method):
    """A bad frame (or bad luma) in the middle raises ValueError; the run goes on exactly as without it."""
    from stabcli import SmoothingConfig

    config = StabilizerConfig().with_(smoothing=SmoothingConfig(method=method))
    frames = handheld[0][:14]
    clean = _outputs(Stabilizer(config, fps=FPS), frames)
    f = frames[6]
    cases = [dict(bad=b) for b in _bad_frames(f)]
    cases += [dict(bad_luma=luma) for luma in (f[..., 0].astype(np.float32), f[:-2, :, 0], f, f[..., 0].T.copy())]
    for case in cases:
        _same_run(_outputs(Stabilizer(config, fps=FPS), frames, at=6, **case), clean)


def test_bad_frame_messages_say_what_is_wrong():
    f = np.zeros((90, 160, 3), np.uint8)
    st = Stabilizer(StabilizerConfig(), fps=FPS)
    for bad, needle in [(f[:, :, :1], "(90, 160, 1)"), (f[:, :, :2], "(90, 160, 2)"), (f.astype(float), "float64"),
                        (np.zeros((0, 0, 3), np.uint8), "empty (0x0)")]:
        with pytest.raises(ValueError, match=re.escape(needle)):
            st.process(bad)
    with pytest.raises(ValueError, match="luma must be uint8, got float32"):
        st.process(f, luma=f[..., 0].astype(np.float32))
    with pytest.raises(ValueError, match=r"luma must be an HxW array of the frame's size \(160x90\)"):
        st.process(f, luma=f[:10, :, 0])
    with pytest.raises(ValueError, match="time_s"):
        st.process(f, time_s="soon")
    assert st.clock.count == 0 and st.frame_size is None
    assert st.process(f).shape == f.shape  # and the first good frame is frame 0


def test_bgra_frames_are_stabilized_with_their_alpha(handheld):
    """HxWx4 (BGRA) is accepted: the picture is the same as the BGR run's, the alpha warped with it."""
    frames = handheld[0][:8]
    alpha = np.full(frames[0].shape[:2], 200, np.uint8)
    bgr = _outputs(Stabilizer(StabilizerConfig(), fps=FPS), frames)
    bgra = _outputs(Stabilizer(StabilizerConfig(), fps=FPS), [np.dstack([f, alpha]) for f in frames])
    for a, b in zip(bgr, bgra):
        assert b.image.shape == a.image.shape[:2] + (4,)
        assert np.array_equal(b.image[..., :3], a.image)


@pytest.mark.parametrize("method", LIVE_SMOOTHERS)
def test_an_estimator_that_raises_once_leaves_the_stabilizer_as_it_was(handheld, method):
    """An exception inside the motion estimate of a good frame: that frame is not in; the rest of the
    run is the run without it (the clock, the estimator's previous picture and the smoother agree)."""
    from stabcli import SmoothingConfig

    config = StabilizerConfig().with_(smoothing=SmoothingConfig(method=method))
    frames = handheld[0][:14]
    clean = _outputs(Stabilizer(config, fps=FPS), frames)
    for at in (0, 6):
        st = Stabilizer(config, fps=FPS)
        estimate, calls = st.estimator._estimate, []

        def flaky(gray, scale):
            est = estimate(gray, scale)  # the estimator's state has moved on: then it fails
            calls.append(1)
            if len(calls) == at + 1:
                raise RuntimeError("flaky")
            return est

        st.estimator._estimate = flaky
        out = []
        for i, f in enumerate(frames):
            if i == at:
                with pytest.raises(RuntimeError, match="flaky"):
                    st.push_tagged(f, tag="bad")
            out += st.push_tagged(f, tag=i)
        out += st.flush_tagged()
        _same_run(out, clean)
