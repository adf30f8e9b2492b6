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


# --------------------------------------------------------------------------- 14: a source that ends early

class _ThirdServer:
    """An HTTP server on 127.0.0.1 that sends a third of ``data``, then stalls or hangs up."""

    def __init__(self, data: bytes, stall: bool):
        import socket
        import threading

        self.data, self.stall = data, stall
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.sock.settimeout(30)
        self.done = threading.Event()
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}/clip.mkv"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while not self.done.is_set():
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            c.recv(65536)
            c.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: %d\r\nContent-Type: video/x-matroska\r\n\r\n"
                      % len(self.data))
            c.sendall(self.data[: len(self.data) // 3])
            if self.stall:
                self.done.wait(30)
            c.close()

    def close(self):
        self.done.set()
        self.sock.close()


def _declared(line: str) -> int:
    import re

    return int(re.search(r"of about (\d+) frames", line).group(1))


def test_http_source_that_hangs_up_early_is_an_error_with_the_counts(tmp_path):
    server = _ThirdServer(open(build(tmp_path / "in.mkv", n=90), "rb").read(), stall=False)
    out = tmp_path / "out.mp4"
    try:
        p = run(server.url, "-o", out, "-q", timeout=60)
        assert p.returncode == 1
        (line,) = lines(p)
        got = decoded(out)
        assert 0 < got < 60  # the frames that came are kept, playable
        assert line.startswith(f"stabilize: error: {server.url}: ended early: only {got} of about ")
        assert 70 <= _declared(line) <= 95  # estimated from the header's duration: 90
        assert "read failed" in line and line.endswith(f"{out} holds the {got} frames done")
        # Live: a feed that ends is what feeds do; said, not an error.
        p = run(server.url, "-o", out, "-q", "-y", "--live", timeout=60)
        assert p.returncode == 0
        (line,) = lines(p)
        assert line.startswith("stabilize: warning:") and "ended early" in line
    finally:
        server.close()


def test_http_source_that_stalls_says_so(tmp_path):
    from stabcli.io.sources import SourceOptions
    from stabcli.job import stabilize_file

    server = _ThirdServer(open(build(tmp_path / "in.mkv", n=90), "rb").read(), stall=True)
    try:
        r = stabilize_file(server.url, str(tmp_path / "out.mp4"), source_opts=SourceOptions(timeout_s=1.0))
    finally:
        server.close()
    assert 0 < r.frames_out < 60
    assert f"only {r.frames_out} of about " in r.ended_early and 70 <= _declared(r.ended_early) <= 95
    assert "no data for 1 s: the source stalled" in r.ended_early


# --------------------------------------------------------------------------- 15: intact files are not "truncated"

@pytest.mark.parametrize("kind", ["mkv_offset", "flv_long_audio"])
@pytest.mark.parametrize("audio_flag", [[], ["--no-audio"]])
def test_intact_files_are_not_called_truncated(tmp_path, kind, audio_flag):
    if kind == "mkv_offset":  # a recording whose clock starts at 1:00:00
        src = build(tmp_path / "in.mkv", offset_s=3600.0, audio="aac")
    else:  # the sound goes on for 2 s after the last picture
        src = build(tmp_path / "in.flv", vcodec="flv", audio="aac", audio_s=3.0, rate=44100)
    before = sha(src)
    out = tmp_path / "out.mkv"
    p = run(src, "-o", out, "-q", *audio_flag)
    assert p.returncode == 0 and lines(p) == []
    assert decoded(out) == 30 and sha(src) == before


def test_truncated_file_with_a_start_offset_is_still_reported(tmp_path):
    src = build(tmp_path / "in.mkv", offset_s=3600.0, n=90)
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(open(src, "rb").read()[: (tmp_path / "in.mkv").stat().st_size // 3])
    p = run(cut, "-o", tmp_path / "out.mp4", "-q")
    assert p.returncode == 1
    (line,) = lines(p)
    assert "ended early" in line and "truncated or damaged" in line


# --------------------------------------------------------------------------- 16: the real reason

@pytest.mark.parametrize("size", ["100000x100000", "0x10"])
@pytest.mark.parametrize("how", ["file", "stdin"])
def test_impossible_y4m_size_says_so(tmp_path, size, how):
    w, h = size.split("x")
    src = tmp_path / "in.y4m"
    src.write_bytes(f"YUV4MPEG2 W{w} H{h} F30:1 C420jpeg\nFRAME\n".encode() + bytes(1000))
    before = sha(src)
    args = (src,) if how == "file" else ("-",)
    p = run(*args, "-o", tmp_path / "out.mp4", "-q", stdin=src.read_bytes() if how == "stdin" else None)
    assert p.returncode == 1
    (line,) = lines(p)
    name = src if how == "file" else "stdin"
    assert line == f"stabilize: error: {name}: cannot open as video (Picture size {size} is invalid)"
    assert "busy" not in line and sha(src) == before


def test_closed_stdin_is_not_called_a_terminal(tmp_path):
    import os

    p = run("-", "-o", tmp_path / "out.mp4", "-q", preexec_fn=lambda: os.close(0))
    assert p.returncode == 2  # refused before anything is opened (stabcli.entry notes the closed stream)
    (line,) = lines(p)
    assert "stdin is closed" in line and "terminal" not in line


def test_silent_udp_input_says_nothing_came():
    import socket

    from stabcli.errors import StabError
    from stabcli.io.sources import SourceOptions, open_source

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a free port nobody sends to
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(StabError) as e:
        open_source(f"udp://127.0.0.1:{port}", SourceOptions(timeout_s=1.0))
    assert str(e.value).startswith(f"udp://127.0.0.1:{port}: nothing received for 1 s (is the sender running")
    assert "Immediate exit" not in str(e.value)


def test_encoder_and_container_mismatch_gives_ffmpegs_reason(tmp_path):
    src = build(tmp_path / "in.mkv")
    p = run(src, "-q", "--codec", "libx264", "-o", "-", "--format", "y4m")
    assert p.returncode == 2  # refused before the first frame
    (line,) = lines(p)
    assert "the yuv4mpegpipe container cannot hold libx264" in line and "write failed" not in line
    assert "written to a pipe" not in line  # the pair is the problem, not the pipe
    assert sorted(f.name for f in tmp_path.iterdir()) == ["in.mkv"]  # no output, no partial file


@pytest.mark.parametrize("codec, ext", [("mjpeg", "mkv"), ("png", "mp4")])
def test_encoders_that_want_another_pixel_format_get_it(tmp_path, codec, ext):
    """mjpeg wants full-range YUV, png RGB: the output plan gives each its own, so they just work."""
    src = build(tmp_path / "in.mkv")
    out = tmp_path / f"out.{ext}"
    p = run(src, "-q", "--codec", codec, "-o", out)
    assert p.returncode == 0, p.stderr
    with av.open(str(out)) as c:
        assert c.streams.video[0].codec_context.name == codec and sum(1 for _ in c.decode(video=0)) > 0


@pytest.mark.parametrize("ext", ["mp4", "mkv", "avi"])
def test_mpeg4_encoder_takes_a_matroska_input(tmp_path, ext):
    """MPEG-4 part 2 keeps its time base in 16 bits: the 1/90000 given to 1 ms inputs was refused."""
    src = build(tmp_path / "in.mkv")
    p = run(src, "-o", tmp_path / f"out.{ext}", "-q", "--codec", "mpeg4")
    assert p.returncode == 0 and lines(p) == []
    assert decoded(tmp_path / f"out.{ext}") == 30


def _frame_times(path) -> list[float]:
    with av.open(str(path)) as c:
        return [float(f.time) for f in c.decode(video=0)]


@pytest.mark.parametrize("codec", ["mpeg2video", "mpeg1video"])
@pytest.mark.parametrize("src_ext, ext", [("mp4", "mkv"), ("mp4", "mp4"), ("mkv", "mkv"), ("mkv", "ts")])
def test_mpeg2_encoder_gets_the_frame_rate_time_base_it_needs(tmp_path, codec, src_ext, ext):
    """MPEG-1/2 store a frame rate: the input's 1/15360 (MP4) or 1/90000 was refused at the first frame."""
    src = build(tmp_path / f"in.{src_ext}")
    out = tmp_path / f"out.{ext}"
    p = run(src, "-o", out, "-q", "--codec", codec)
    assert p.returncode == 0 and lines(p) == []
    times, want = _frame_times(out), _frame_times(src)
    assert len(times) == len(want) == 30
    steps = np.diff(times)  # every frame one period after the last, as in the input
    assert np.allclose(steps, np.diff(want), atol=2e-3)


@pytest.mark.parametrize("extra", [[], ["--smoother", "l1"]])
def test_a_frame_rate_mpeg2_cannot_store_is_refused_before_any_frame(tmp_path, extra):
    src = build(tmp_path / "in.mkv", fps=7)
    out = tmp_path / "out.mkv"
    p = run(src, "-o", out, "-q", "--codec", "mpeg2video", *extra)
    assert p.returncode == 2
    assert lines(p) == ["stabilize: error: --codec mpeg2video: cannot encode the input's 7 fps (MPEG-1/2 does "
                        "not support 7/1 fps); choose another --codec (libx264, mpeg4)"]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["in.mkv"]


# --------------------------------------------------------------------------- 17: --live on a file

@pytest.mark.realtime
def test_live_on_a_file_is_paced_not_decimated(tmp_path):
    import json
    import time

    src = build(tmp_path / "in.mkv", n=45)  # 1.5 s
    stats = tmp_path / "stats.json"
    t0 = time.perf_counter()
    p = run(src, "-o", tmp_path / "out.mp4", "-q", "--live", "--stats-json", stats)
    elapsed = time.perf_counter() - t0
    assert p.returncode == 0
    (line,) = lines(p)
    assert "a file, not a live feed: --live reads it at its own frame rate" in line
    assert elapsed >= 1.4  # paced
    d = json.loads(stats.read_text())
    assert d["frames"] + d["dropped"] == 45 and d["dropped"] <= 9  # not ~90 % "stale"; load may skip a few


# --------------------------------------------------------------------------- 22: UDP input start-up

def _send_udp(port: int, n: int, fps: int = 30) -> None:
    import time

    frames = shaky_clip(n, (160, 96), fps, shake_px=2.0, seed=5)[0]
    with av.open(f"udp://127.0.0.1:{port}?pkt_size=1316", "w", format="mpegts") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = 160, 96, "yuv420p"
        s.options = {"tune": "zerolatency", "g": "15"}
        t0 = time.perf_counter()
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="bgr24")
            f.pts, f.time_base = i, Fraction(1, fps)
            for p in s.encode(f):
                c.mux(p)
            time.sleep(max(0.0, t0 + (i + 1) / fps - time.perf_counter()))
        for p in s.encode(None):
            c.mux(p)


@pytest.mark.realtime
def test_udp_input_keeps_its_first_frames_and_fps_leaves_out_the_waits(tmp_path):
    import socket
    import threading
    import time

    from stabcli.io.sources import SourceOptions
    from stabcli.job import stabilize_file

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out.mp4"
    box = {}

    def receive():
        try:
            box["r"] = stabilize_file(f"udp://127.0.0.1:{port}", str(out), source_opts=SourceOptions(timeout_s=3.0))
        except BaseException as e:  # pragma: no cover - reported below
            box["e"] = e

    t = threading.Thread(target=receive)
    t.start()
    time.sleep(1.0)  # the receiver listens before the sender starts, as an operator's would
    _send_udp(port, 90)
    t.join(60)
    assert not t.is_alive() and "e" not in box, box.get("e")
    r = box["r"]
    # The frames buffered while the stream was probed arrive in a burst: worked off, not dropped.
    with av.open(str(out)) as c:
        times = [float(f.pts * f.time_base) for f in c.decode(video=0)]
    steps = np.round(np.diff(times[:30]) * 30).astype(int)
    assert list(steps) == [1] * 29, steps
    assert r.frames_out + r.dropped == 90 and r.warnings == []
    # 3 s of feed, then 3 s of silence that told it had ended: the silence is not work time.
    assert r.seconds < 3.0 + 1.0, r.seconds


# --------------------------------------------------------------------------- 17: --skip-existing reads what decodes

def test_skip_existing_redoes_an_mkv_cut_to_a_third(tmp_path):
    clips, out = tmp_path / "clips", tmp_path / "out"
    clips.mkdir()
    src = build(clips / "a.mkv", n=90)
    before = sha(src)
    p = run(clips, "-o", f"{out}/", "--jobs", "1", "-q")
    assert p.returncode == 0, p.stderr
    done = out / "a_stab.mkv"
    assert decoded(done) == 90
    p = run(clips, "-o", f"{out}/", "--jobs", "1", "--skip-existing")
    assert p.returncode == 0 and "1 skipped" in p.stderr.decode()  # complete: left alone
    data = done.read_bytes()
    done.write_bytes(data[: len(data) // 3])  # the header still declares 3 s
    cut = decoded(done)
    assert cut < 45
    p = run(clips, "-o", f"{out}/", "--jobs", "1", "--skip-existing")
    assert p.returncode == 0
    text = p.stderr.decode()
    assert "1 done" in text and "skipped" not in text, text
    assert decoded(done) == 90 and sha(src) == before


# --------------------------------------------------------------------------- 18: the summary line and the score

def _record(failure=None, limit=1.0):
    from stabcli.trace import FrameRecord

    z = np.zeros(4)
    return FrameRecord(0, 0.0, z, z, z, z, limit, 100, 90, 80, "lk", failure, False, gain=z, innovation=z)


def test_summary_names_fallbacks_without_blanked_figures_and_counts_real_holds():
    from stabcli.cli.display import summary_line
    from stabcli.job import RunResult

    r = RunResult(frames_out=4, seconds=1.0)
    for rec in (_record("weak consensus (12/40) contradicted"), _record("weak consensus (9/31) contradicted"),
                _record("only 7 inliers", limit=0.992), _record(limit=0.5)):
        r.stats.add(rec)
    line = summary_line(r)
    assert "weak consensus contradicted: 2" in line and "too few inliers: 1" in line
    assert "N/N" not in line and "(N" not in line
    # A trim to 0.992 is no hold; a cut to 0.5 is.
    assert "1 frames held by the crop budget (over 5 % of their correction cut)" in line


def test_automatic_crop_at_its_bound_suggests_max_zoom(tmp_path):
    from stabcli.synth import write_clip

    src = tmp_path / "strong.mp4"
    write_clip(str(src), shaky_clip(60, (320, 180), 30, shake_px=10.0, seed=3)[0], 30)
    p = run(src, "-o", tmp_path / "out.mp4", "--crop", "auto")
    assert p.returncode == 0
    summary = [ln for ln in lines(p) if "automatic crop" in ln][-1]
    import re

    m = re.search(r"automatic crop 10\.0 % \(zoom 1\.111\), at its bound: .* \(--max-zoom (\d\.\d\d) would hold it\)",
                  summary)
    assert m, summary
    # Following the advice: the crop is chosen below the new bound, and nothing more is said.
    p = run(src, "-o", tmp_path / "out.mp4", "-y", "--crop", "auto", "--max-zoom", f"{float(m.group(1)) + 0.02:.2f}")
    summary = [ln for ln in lines(p) if "automatic crop" in ln][-1]
    assert p.returncode == 0 and "at its bound" not in summary, summary


def test_score_black_border_is_never_negative(tmp_path):
    """A dark edge in the input that the crop zooms out of view is no border removed."""
    from stabcli.score import score_pair
    from stabcli.synth import write_clip

    frames = shaky_clip(20, (320, 180), 30, shake_px=1.0, seed=2)[0]
    framed = [cv2.copyMakeBorder(f[8:-8, 8:-8], 8, 8, 8, 8, cv2.BORDER_CONSTANT, value=0) for f in frames]
    zoomed = [cv2.resize(f[18:-18, 32:-32], (320, 180)) for f in framed]
    write_clip(str(tmp_path / "in.mp4"), framed, 30)
    write_clip(str(tmp_path / "out.mp4"), zoomed, 30)
    r = score_pair(str(tmp_path / "in.mp4"), str(tmp_path / "out.mp4"))
    assert r["black_border_share"] == 0.0


def test_score_table_says_why_stability_can_fall_while_jitter_falls():
    from stabcli.cli.tools import SCORE_ROWS, score_table

    r = {"frames": 60, "fps": 30.0, "input_stability": 0.065, "stability": 0.053, "input_jitter_px": 12.6,
         "jitter_px": 5.2}
    for key, *_ in SCORE_ROWS:
        r.setdefault(key, float("nan"))
        r.setdefault(f"input_{key}", float("nan"))
    table = score_table(r, "in.mp4", "out.mp4")
    assert "stability (0-1: share of slow motion)" in table
    assert "note: jitter fell by 59 %" in table and "not how much motion is left" in table
    r["stability"] = 0.2  # both say steadier: nothing to explain
    assert "note:" not in score_table(r, "in.mp4", "out.mp4")


# --------------------------------------------------------------------------- 19: the look-ahead's memory

def _address_space(limit: int):
    def set_limit():
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    return set_limit


def test_look_ahead_that_does_not_fit_in_memory_is_refused_with_the_figures(tmp_path):
    src = build(tmp_path / "hd.mkv", videos=((1920, 1080),), n=5)
    before = sha(src)
    out = tmp_path / "out.mp4"
    # ulimit -v 1.5 GB: a --lag of 300 full-HD frames (1.9 GB) cannot fit.
    p = run(src, "-o", out, "-q", "--smoother", "lag", "--lag", "300", preexec_fn=_address_space(1_500_000_000))
    assert p.returncode == 2
    (line,) = lines(p)
    assert line.startswith("stabilize: error: --lag 300 holds 300 frames of 1920x1080 in memory (1.9 GB), but ")
    assert "is available: --lag " in line and " at most here" in line
    assert not out.exists() and sha(src) == before
    import re

    fits = int(re.search(r"--lag (\d+) at most here", line).group(1))
    p = run(src, "-o", out, "-q", "--smoother", "lag", "--lag", str(fits), preexec_fn=_address_space(1_500_000_000))
    assert p.returncode == 0, p.stderr
    assert decoded(out) == 5


def test_large_look_ahead_is_said_with_its_figure(monkeypatch):
    from stabcli import memory
    from stabcli.memory import check_look_ahead

    monkeypatch.setattr(memory, "available_bytes", lambda: 16 << 30)  # whatever this machine has free
    assert check_look_ahead(15, 1280, 720, True) is None  # the default: nothing to say
    assert check_look_ahead(100, 3840, 2160, True) == "--lag 100 holds 100 frames of 3840x2160 in memory (2.6 GB)"


# --------------------------------------------------------------------------- 23: overlay text

@pytest.mark.parametrize("scale", [0.45, 0.9, 1.8])
def test_label_outline_hugs_its_letters(scale):
    """No ghost letters: every dark outline pixel lies next to a letter's stroke."""
    from stabcli.diagnostics.overlay import put_label

    img = np.full((140, 1400, 3), 128, np.uint8)
    put_label(img, "stabilized 12 inliers, outlier x", (6, 90), scale)
    gray = img[:, :, 0]
    letters = (gray > 150).astype(np.uint8)  # anti-aliased strokes of small text are not all white
    near = cv2.dilate(letters, np.ones((7, 7), np.uint8))  # the outline is 1-2 px wide
    dark = gray < 40
    assert dark.sum() > 0.3 * letters.sum()  # there is an outline
    assert (dark & (near == 0)).sum() == 0


def test_pcm_into_mpeg_ts_is_encoded_not_hidden_as_private_data(tmp_path):
    src = build(tmp_path / "in.mov", audio="pcm_s16le")
    p = run(src, "-o", tmp_path / "out.ts", "-q")
    assert p.returncode == 0
    (line,) = lines(p)
    assert "pcm_s16le encoded to AAC (MPEG-TS players" in line
    assert [s[1] for s in streams(tmp_path / "out.ts") if s[0] == "audio"] == ["aac"]


def test_pyav_log_level_never_goes_back_to_none(tmp_path):
    """PyAV compares each line's level with its threshold; set back to None (its default) while a
    reader thread logs, that raised inside PyAV and printed a traceback on stderr (seen once in a
    full run, on an HTTP input that hung up; too rare to provoke in a test). So every place that
    raises the level for a call puts it back to PANIC, never to None."""
    import av.logging

    from stabcli.io.fflog import QUIET, listening

    av.logging.set_level(None)  # as PyAV starts
    with listening():
        pass
    assert av.logging.get_level() == QUIET
    av.logging.set_level(None)
    from stabcli.io.encoding import check_output
    from stabcli.io.sinks import SinkOptions

    check_output(str(tmp_path / "o.mp4"), SinkOptions())  # the output's settings tried before the first frame
    assert av.logging.get_level() == QUIET
