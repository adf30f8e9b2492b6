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
ZOOM = 1 / 0.9  # the default crop scales every remaining motion by this much
#: Clips where the causal default is known to come out shakier than its input, and why.
#: strict: the day one passes, the marker must go (and the README's limits with it).
KNOWN = {
    "foreman_face_pan_352x288.mp4": "a face filling the frame moves on its own; its motion is taken for the camera's",
}


def mark(clip):
    reason = KNOWN.get(clip.name)
    return pytest.param(clip, id=clip.name, marks=pytest.mark.xfail(strict=True, reason=reason) if reason else ())


def head(path, n):
    frames = read_frames(path)[:n]
    with av.open(str(path)) as c:
        fps = float(c.streams.video[0].average_rate)
    return frames, fps


@pytest.mark.slow
@pytest.mark.skipif(not CLIPS, reason="../shared/videos not present")
@pytest.mark.parametrize("clip", [mark(c) for c in CLIPS])
def test_real_clip_end_to_end(tmp_path, clip):
    out = tmp_path / "out.mkv"
    code, text = run_cli(clip, "-o", out, "-q", "--max-frames", N)
    assert code == 0, text
    src_frames, fps = head(clip, N)
    p = probe(out)
    assert p["frames"] == len(src_frames)
    assert p["fps"] == pytest.approx(fps, rel=0.01)
    before, after = jitter_px(src_frames, fps), jitter_px(read_frames(out), fps)
    # Never shakier than the input, whatever the clip (movers, blur, violent shake beyond
    # the crop budget), once the zoom's own scaling is taken out; 2 % for measurement noise.
    assert after / ZOOM < before * 1.02, f"{clip.name}: jitter {before:.2f} -> {after:.2f} px"
