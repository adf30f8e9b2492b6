"""Real recordings in ../shared/videos (skipped when the folder is absent).

Each clip goes through the CLI in its original container and codec
(MS-MPEG4 in AVI, yuvj444p H.264, portrait, 15-25 fps ...), cut to its first
90 frames with --max-frames to keep the suite quick; the full clips are
measured by benchmarks/quality.py.
"""

import av
import pytest

from stabcli.metrics import jitter_px

from .conftest import probe, read_frames, shared_clips
from .test_cli import run_cli

CLIPS = shared_clips()
N = 90


def head(path, n):
    frames = read_frames(path)[:n]
    with av.open(str(path)) as c:
        fps = float(c.streams.video[0].average_rate)
    return frames, fps


@pytest.mark.slow
@pytest.mark.skipif(not CLIPS, reason="../shared/videos not present")
@pytest.mark.parametrize("clip", CLIPS, ids=[c.name for c in CLIPS])
def test_real_clip_end_to_end(tmp_path, clip):
    out = tmp_path / "out.mkv"
    code, text = run_cli(clip, "-o", out, "-q", "--max-frames", N)
    assert code == 0, text
    src_frames, fps = head(clip, N)
    p = probe(out)
    assert p["frames"] == len(src_frames)
    assert p["fps"] == pytest.approx(fps, rel=0.01)
    before, after = jitter_px(src_frames, fps), jitter_px(read_frames(out), fps)
    # Never shakier than the input, whatever the clip (movers, blur, a dashboard in view).
    # The output is zoomed x1.11, which alone would scale jitter up by that much.
    assert after < before * 1.11, f"{clip.name}: jitter {before:.2f} -> {after:.2f} px"
