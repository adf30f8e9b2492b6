"""Issue 15, "honest answers": the tool says what it did and why, and is right about it.

Each test builds its small input with PyAV, runs the CLI as a user would (a
subprocess), and checks the exit code, the one line on stderr, that no
traceback shows, and that the input's bytes are unchanged.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from fractions import Fraction

import av
import cv2
import numpy as np
import pytest

from stabcli.synth import shaky_clip


def build(path, videos=((160, 90),), n=30, fps=30, audio=None, audio_s=None, fmt=None, offset_s=0.0,
          vcodec="libx264", rate=48000, default=None) -> str:
    """A small shaky clip: one or several video streams, optional audio (any encoder), a start offset.

    ``audio_s`` lets the audio outlast (or stop before) the video; ``default`` marks
    that video stream as the default one.
    """
    path = str(path)
    size = (max(v[0] for v in videos), max(v[1] for v in videos))
    frames = shaky_clip(n, size, fps, shake_px=2.0, seed=1)[0]
    with av.open(path, "w", format=fmt) as c:
        vs = []
        for i, (w, h) in enumerate(videos):
            s = c.add_stream(vcodec, rate=fps)
            s.width, s.height, s.pix_fmt = w, h, "yuv420p"
            if default is not None:
                s.disposition = av.stream.Disposition.default if i == default else av.stream.Disposition(0)
            vs.append(s)
        a = c.add_stream(audio, rate=rate, layout="stereo", options={"strict": "experimental"}) if audio else None
        total = int((audio_s if audio_s is not None else n / fps) * rate)
        done = 0
        for i, img in enumerate(frames):
            for s, (w, h) in zip(vs, videos):
                f = av.VideoFrame.from_ndarray(cv2.resize(img, (w, h)), format="bgr24")
                f.pts, f.time_base = i + round(offset_s * fps), Fraction(1, fps)
                for p in s.encode(f):
                    c.mux(p)
            if a is not None:
                done = _tone(c, a, done, min(total, int((i + 1) / fps * rate)), rate, offset_s)
        if a is not None:
            done = _tone(c, a, done, total, rate, offset_s)
            for p in a.encode(None):
                c.mux(p)
        for s in vs:
            for p in s.encode(None):
                c.mux(p)
    return path


def _tone(c, a, done: int, upto: int, rate: int, offset_s: float) -> int:
    fs = a.codec_context.frame_size or 1024
    fmt = a.codec_context.format.name
    kind = {"s16": np.int16, "s16p": np.int16, "s32": np.int32, "s32p": np.int32}.get(fmt, np.float32)
    scale = {np.int16: 32767, np.int32: 2**31 - 1}.get(kind, 1)
    while done + fs <= upto:
        x = 0.2 * np.sin(2 * np.pi * 440 * (done + np.arange(fs)) / rate) * scale
        arr = np.stack([x, x]) if fmt.endswith("p") else np.stack([x, x], 1).reshape(1, -1)
        af = av.AudioFrame.from_ndarray(arr.astype(kind), format=fmt, layout="stereo")
        af.sample_rate, af.pts = rate, done + round(offset_s * rate)
        for p in a.encode(af):
            c.mux(p)
        done += fs
    return done


def sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def run(*args, stdin=None, timeout=120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stabcli", *map(str, args)], input=stdin, capture_output=True,
                          timeout=timeout, **kw)


def lines(proc) -> list[str]:
    """The stderr lines a user reads (progress bars are off: every test runs with -q)."""
    text = proc.stderr.decode(errors="replace")
    assert "Traceback" not in text and "internal error" not in text, text
    return [ln for ln in text.splitlines() if ln.strip()]


def streams(path) -> list[tuple[str, str, int]]:
    with av.open(str(path)) as c:
        return [(s.type, s.codec_context.name, s.codec_context.width if s.type == "video" else 0) for s in c.streams]


def decoded(path, kind="video") -> int:
    with av.open(str(path)) as c:
        if kind == "video":
            return sum(1 for _ in c.decode(video=0))
        return sum(f.samples for f in c.decode(audio=0))


# --------------------------------------------------------------------------- 12: which video stream

def test_several_video_streams_take_ffmpegs_pick_and_say_which(tmp_path):
    src = build(tmp_path / "two.mkv", videos=((64, 36), (320, 180)))
    before = sha(src)
    out = tmp_path / "out.mp4"
    p = run(src, "-o", out, "-q")
    assert p.returncode == 0
    (line,) = lines(p)
    assert "2 video streams" in line and "#1 (320x180 h264)" in line and "--stream" in line
    assert streams(out)[0][2] == 320 and decoded(out) == 30
    # --stream N takes the one asked for, silently.
    p = run(src, "-o", out, "-q", "-y", "--stream", "0")
    assert p.returncode == 0 and lines(p) == []
    assert streams(out)[0][2] == 64
    assert sha(src) == before


def test_stream_that_is_not_video_is_a_usage_error(tmp_path):
    src = build(tmp_path / "two.mkv", videos=((64, 36), (320, 180)))
    p = run(src, "-o", tmp_path / "out.mp4", "-q", "--stream", "5")
    assert p.returncode == 2
    (line,) = lines(p)
    assert "--stream 5" in line and "#0 (64x36 h264), #1 (320x180 h264)" in line
    assert not (tmp_path / "out.mp4").exists()


# --------------------------------------------------------------------------- 13, 21: audio the container refuses

@pytest.mark.parametrize("audio, src_ext, out_ext, expect, needle", [
    ("pcm_s16le", "mov", "mp4", "aac", "pcm_s16le encoded to AAC"),
    ("libopus", "mkv", "mov", "aac", "MOV cannot hold opus"),
    ("flac", "mkv", "mov", "aac", "MOV cannot hold flac"),
    ("flac", "mkv", "flv", "aac", "flac encoded to AAC"),
])
def test_audio_the_container_refuses_is_encoded_with_one_warning(tmp_path, audio, src_ext, out_ext, expect, needle):
    src = build(tmp_path / f"in.{src_ext}", audio=audio)
    before = sha(src)
    out = tmp_path / f"out.{out_ext}"
    p = run(src, "-o", out, "-q")
    assert p.returncode == 0
    (line,) = lines(p)
    assert needle in line and line.startswith("stabilize: warning:")
    assert [s[1] for s in streams(out) if s[0] == "audio"] == [expect]
    assert decoded(out) == 30
    assert decoded(out, "audio") >= 0.9 * 48000  # the whole second of sound, not a stub
    assert sha(src) == before


def test_audio_matroska_holds_is_copied_silently(tmp_path):
    src = build(tmp_path / "in.mov", audio="pcm_s16le")
    p = run(src, "-o", tmp_path / "out.mkv", "-q")
    assert p.returncode == 0 and lines(p) == []
    assert [s[1] for s in streams(tmp_path / "out.mkv") if s[0] == "audio"] == ["pcm_s16le"]


def test_readme_pipe_of_mpeg4_and_vorbis_gives_a_proper_mp4(tmp_path):
    """``ffmpeg -i in.mp4 -f nut - | stabilize - -o steady.mp4``: what ffmpeg sends is mpeg4 + Vorbis."""
    data = open(build(tmp_path / "in.nut", audio="vorbis", vcodec="mpeg4"), "rb").read()
    out = tmp_path / "steady.mp4"
    p = run("-", "-o", out, "-q", stdin=data)
    assert p.returncode == 0
    (line,) = lines(p)
    assert "vorbis encoded to AAC" in line
    assert [s[:2] for s in streams(out)] == [("video", "h264"), ("audio", "aac")]
    assert decoded(out) == 30 and decoded(out, "audio") >= 0.9 * 48000
