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
    "foreman_face_pan_352x288.mp4": "the metric follows the face filling the frame, which the camera follows; the "
                                    "building behind it gets steadier (test_the_scene_behind_a_face_gets_steadier)",
}
#: Clips whose measured result swings either way with any analysis setting: not strict.
#: car_speedbumps: the independent metric follows the dashboard filling the lower half (which rocks
#: in its own way: it is not fixed to the camera, and --auto-ignore rightly finds nothing there),
#: not the road; ratio@1x over its first 90 frames went 0.64 / 0.83 / 1.06 / 1.14 for
#: 200/15, 120/11, 200/11 and 120/15 corners/LK window (measured with stabilize_file at each setting, session 4).
UNSTABLE = {
    "car_speedbumps_1000x750.mp4": "the metric follows the dashboard, a second layer of motion; swings with any "
                                   "setting",
}


def mark(clip):
    if clip.name in KNOWN:
        return pytest.param(clip, id=clip.name, marks=pytest.mark.xfail(strict=True, reason=KNOWN[clip.name]))
    if clip.name in UNSTABLE:
        return pytest.param(clip, id=clip.name, marks=pytest.mark.xfail(strict=False, reason=UNSTABLE[clip.name]))
    return pytest.param(clip, id=clip.name)


def head(path, n):
    frames = read_frames(path, n)  # the first n decoded, as --max-frames n reads them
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


@pytest.mark.slow
@pytest.mark.skipif(not any(c.name.startswith("foreman") for c in CLIPS), reason="foreman clip not present")
def test_the_scene_behind_a_face_gets_steadier(tmp_path):
    """foreman: the whole-frame metric follows the face (the camera operator follows it, so the face
    is steadier in the frame than the world is); the building at the left and right edges is the
    camera's shake, and that is what the stabilizer takes out."""
    clip = next(c for c in CLIPS if c.name.startswith("foreman"))
    out = tmp_path / "out.mkv"
    assert run_cli(clip, "-o", out, "-q", "--max-frames", 100)[0] == 0
    src, fps = head(clip, 100)
    dst = read_frames(out)
    k = int(0.22 * src[0].shape[1])
    for side in (slice(0, k), slice(-k, None)):
        before, after = jitter_px([f[:, side] for f in src], fps), jitter_px([f[:, side] for f in dst], fps) / ZOOM
        assert after < before / 2, (side, before, after)
