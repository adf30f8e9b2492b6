"""Drastic motion and feature loss: the original design crashed here; this one must not."""

import numpy as np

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
