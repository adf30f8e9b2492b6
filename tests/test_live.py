"""Live paths end to end, in subprocesses: pipes in and out, UDP, cameras, the library loop."""

import json
import socket
import subprocess
import sys
import threading

import av
import numpy as np
import pytest

from stabcli import SmoothingConfig, Stabilizer, StabilizerConfig
from stabcli.synth import shaky_clip, write_clip

from .conftest import FPS, SIZE, probe
from .test_cli import one_line_error, run_cli

N = 45


@pytest.fixture(scope="module")
def frames():
    return shaky_clip(N, SIZE, FPS, shake_px=3.0, seed=31)[0]


def encode_stream(frames, fmt: str, audio: bool = False) -> bytes:
    """Frames as a y4m / nut / mpegts byte stream, made with PyAV (no ffmpeg binary needed)."""
    import io

    buf = io.BytesIO()
    with av.open(buf, "w", format=fmt) as out:
        codec = "rawvideo" if fmt in ("yuv4mpegpipe", "nut") else "libx264"
        vs = out.add_stream(codec, rate=int(FPS))
        vs.width, vs.height, vs.pix_fmt = SIZE[0], SIZE[1], "yuv420p"
        acodec = "aac" if fmt == "mpegts" else "pcm_s16le"
        astream = out.add_stream(acodec, rate=48000, layout="mono") if audio else None
        for i, img in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(img, format="bgr24")
            vf.pts = i
            for p in vs.encode(vf):
                out.mux(p)
            if astream is not None:
                af = av.AudioFrame.from_ndarray(np.zeros((1, 1600), np.int16 if fmt != "mpegts" else np.float32),
                                                format="s16" if fmt != "mpegts" else "fltp", layout="mono")
                af.sample_rate, af.pts = 48000, i * 1600
                for p in astream.encode(af):
                    out.mux(p)
        for p in vs.encode(None):
            out.mux(p)
        if astream is not None:
            for p in astream.encode(None):
                out.mux(p)
    return buf.getvalue()


def stabilize_cmd(*args, stdin: bytes | None = None, timeout=120):
    return subprocess.run([sys.executable, "-m", "stabcli", *map(str, args)], input=stdin,
                          capture_output=True, timeout=timeout)


def count_frames(data: bytes, fmt: str | None = None, **options) -> tuple[int, list[str]]:
    import io

    with av.open(io.BytesIO(data), format=fmt, options=options or None) as c:
        kinds = [s.type for s in c.streams]
        return sum(1 for _ in c.decode(video=0)), kinds


@pytest.mark.parametrize("fmt", ["yuv4mpegpipe", "nut", "mpegts"])
def test_self_describing_stream_on_stdin(tmp_path, frames, fmt):
    out = tmp_path / "out.mp4"
    res = stabilize_cmd("-", "-o", out, "-q", stdin=encode_stream(frames, fmt, audio=fmt != "yuv4mpegpipe"))
    assert res.returncode == 0, res.stderr.decode()
    p = probe(out)
    assert p["frames"] == N
    if fmt != "yuv4mpegpipe":
        assert len(p["audio"]) == 1  # audio came through the pipe too


def test_raw_bgr24_on_stdin_needs_and_uses_size(tmp_path, frames):
    raw = b"".join(f.tobytes() for f in frames)
    out = tmp_path / "out.mp4"
    res = stabilize_cmd("-", "-o", out, "-q", "--input-format", "rawvideo", "--size", "320x180",
                        "--pix-fmt", "bgr24", "--fps", "30", stdin=raw)
    assert res.returncode == 0, res.stderr.decode()
    assert probe(out)["frames"] == N
    res = stabilize_cmd("-", "-o", out, "-y", "--input-format", "rawvideo", stdin=raw)
    assert res.returncode == 2 and b"--size" in res.stderr


@pytest.mark.parametrize("fmt,expect_codec", [(None, "rawvideo"), ("mpegts", "h264"), ("y4m", "rawvideo"),
                                              ("matroska", "h264")])
def test_stdout_carries_only_video_bytes(clip_with_audio, fmt, expect_codec):
    args = [clip_with_audio, "-o", "-"] + (["--format", fmt] if fmt else [])
    res = stabilize_cmd(*args)
    assert res.returncode == 0, res.stderr.decode()
    # Progress and the summary went to stderr; stdout parses as a stream on its own.
    assert b"frames in" in res.stderr
    demuxer = {"y4m": "yuv4mpegpipe", None: "nut"}.get(fmt, fmt)
    n, kinds = count_frames(res.stdout, demuxer)
    assert n == 90
    import io

    with av.open(io.BytesIO(res.stdout), format=demuxer) as c:
        assert c.streams.video[0].codec_context.name == expect_codec


def test_raw_bgr24_on_stdout(clip_with_audio):
    res = stabilize_cmd(clip_with_audio, "-o", "-", "--format", "rawvideo", "-q")
    assert res.returncode == 0
    assert len(res.stdout) == 90 * 320 * 180 * 3  # a robot can read fixed-size BGR frames


def test_closed_downstream_pipe_ends_quietly(clip_with_audio):
    proc = subprocess.Popen([sys.executable, "-m", "stabcli", str(clip_with_audio), "-o", "-", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.read(50_000)  # like `| head -c 50000`
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0
    assert err == ""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.realtime
def test_udp_stream_to_localhost_is_received(clip_with_audio):
    port = free_udp_port()
    got = {}

    def receive():
        # Opening waits up to 15 s for the sender's first datagrams (its start-up); once the stream
        # flows, 2 s without a datagram is its end (it sends 30 a second), not the 8 s of the socket.
        with av.open(f"udp://127.0.0.1:{port}?timeout=8000000", format="mpegts", timeout=(15, 2)) as c:
            n = 0
            try:
                for _ in c.decode(video=0):
                    n += 1
            except av.error.FFmpegError:
                pass  # the sender stopped: the timeout ends the read
            got["frames"] = n

    t = threading.Thread(target=receive)
    t.start()
    import time

    time.sleep(1.0)  # the receiver must be listening before the first datagram
    res = stabilize_cmd(clip_with_audio, "-o", f"udp://127.0.0.1:{port}", "-q", "--realtime")
    t.join(timeout=30)
    assert res.returncode == 0, res.stderr.decode()
    # UDP may lose a datagram on a busy machine; the stream must still arrive and decode.
    assert got.get("frames", 0) >= 80


@pytest.mark.realtime
def test_realtime_paces_a_file_and_reports_latency(tmp_path, clip_with_audio):
    stats = tmp_path / "stats.json"
    import time

    t0 = time.perf_counter()
    res = stabilize_cmd(clip_with_audio, "-o", tmp_path / "o.mp4", "-q", "--realtime", "--stats",
                        "--stats-json", stats)
    elapsed = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr.decode()
    assert elapsed >= 90 / FPS * 0.95  # 3 s of video took at least ~3 s
    d = json.loads(stats.read_text())
    # Live: on a loaded machine a frame that went stale is skipped, and counted (never silently lost).
    assert d["frames"] + d["dropped"] == 90 and d["dropped"] <= 9 and d["run"]["frames_out"] == d["frames"]
    for key in ("work_ms", "read_to_encoder_ms", "read_to_written_ms"):
        s = d[key]
        assert 0 < s["p50_ms"] <= s["p95_ms"] <= s["p99_ms"] <= s["max_ms"]
    assert d["live"] is True and d["feed_fps"] == FPS
    err = res.stderr.decode()
    # The live figures are judged against the frame period; a file run says it is one.
    assert "stats: live run: 90 frames" in err and "one frame every 33.3 ms), 0 dropped" in err, err
    assert "stabilization work p50" in err and "read -> written" in err and "p99" in err
    res = stabilize_cmd(clip_with_audio, "-o", tmp_path / "f.mp4", "-q", "--stats")
    err = res.stderr.decode()
    assert res.returncode == 0 and "stats: file run: 90 frames" in err and "x the clip's 30 fps" in err, err
    assert "read -> written is the queue" in err


def test_live_rejects_a_look_ahead_smoother(clip_with_audio, tmp_path):
    code, text = run_cli(clip_with_audio, "-o", tmp_path / "o.mp4", "--live", "--smoother", "gaussian")
    assert code == 2 and "causal" in text


@pytest.mark.parametrize("spec", ["7", "/dev/video9"])
def test_missing_camera_is_one_line_exit_1(tmp_path, spec):
    code, text = run_cli(spec, "-o", tmp_path / "o.mp4")
    assert code == 1
    assert "cannot open" in one_line_error(text)


def test_library_api_on_a_list_of_frames(frames):
    stab = Stabilizer(StabilizerConfig(), fps=FPS)
    out = [stab.process(f) for f in frames]
    assert len(out) == N
    assert all(o.shape == f.shape and o.dtype == np.uint8 for o, f in zip(out, frames))
    assert stab.lag_frames == 0
    gray = [stab.process(f[:, :, 1]) for f in frames[:3]]  # grayscale frames work too
    assert gray[0].shape == frames[0].shape[:2]


def test_stabilize_frames_generator_keeps_every_frame(frames):
    from stabcli import stabilize_frames

    for method in ("kalman", "lag"):  # with and without look-ahead
        cfg = StabilizerConfig().with_(smoothing=SmoothingConfig(method=method, lag_frames=5))
        out = list(stabilize_frames(iter(frames), cfg, fps=FPS))
        assert len(out) == N and out[0].shape == frames[0].shape


def test_http_url_input_keeps_every_frame(tmp_path, handheld):
    """An URL FFmpeg opens, here a file served over HTTP on loopback.

    Matroska, since Python's test server ignores Range requests and an MP4's
    index sits at its end; real HTTP servers serve either.
    """
    import functools
    import http.server

    from stabcli.synth import write_clip

    write_clip(str(tmp_path / "clip.mkv"), handheld[0], FPS, audio=True)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a, **k: None
    with http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler) as httpd:
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        url = f"http://127.0.0.1:{httpd.server_address[1]}/clip.mkv"
        out = tmp_path / "out.mp4"
        res = stabilize_cmd(url, "-o", out, "-q")
        httpd.shutdown()
    assert res.returncode == 0, res.stderr.decode()
    p = probe(out)
    assert p["frames"] == 90 and p["audio"] == ["aac"]


def test_asking_the_lag_first_does_not_size_the_smoother_for_another_frame():
    stab = Stabilizer(StabilizerConfig(), fps=FPS)
    assert stab.lag_frames == 0  # asked before any frame, as the CLI does for live input
    stab.process(np.zeros((1080, 1920, 3), np.uint8))
    assert stab._smoother.scale[2] == pytest.approx(0.5 * np.hypot(1920, 1080))  # planner-hp's px per radian


def test_aborting_the_writer_mid_frame_leaves_no_thread_traceback():
    import time

    from stabcli.io.writer import ThreadedWriter

    class SlowSink:
        def write(self, image, pts):
            time.sleep(0.2)

        def copy_packet(self, packet):
            pass

        def close(self):
            pass

    errors = []
    old = threading.excepthook
    threading.excepthook = lambda args: errors.append(args.exc_value)
    try:
        w = ThreadedWriter(SlowSink())
        w.write(None, 0)
        w.write(None, 1)
        time.sleep(0.05)  # the worker is inside write()
        w.abort()
        time.sleep(0.3)
    finally:
        threading.excepthook = old
    assert errors == []


def _x264_subme(path) -> int:
    """x264 writes its settings into the stream (an SEI): subme is 0 for ultrafast, 1 superfast, 2 veryfast."""
    import re

    m = re.search(rb"subme=(\d+)", open(path, "rb").read())
    assert m, "no x264 settings in the stream"
    return int(m.group(1))


def test_live_runs_pick_an_x264_preset_the_machine_can_hold(tmp_path):
    from stabcli.io.sinks import live_preset

    src = tmp_path / "hd.mkv"
    frames, _ = shaky_clip(20, (1280, 720), FPS, shake_px=4.0, seed=2)
    write_clip(str(src), frames, FPS)
    subme = {"ultrafast": 0, "superfast": 1, "veryfast": 2}
    chosen = live_preset(1280, 720, FPS)
    res = subprocess.run([sys.executable, "-m", "stabcli", str(src), "-o", str(tmp_path / "live.mp4"), "--realtime"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert f"live: x264 preset {chosen} for 1280x720 at 30 fps" in res.stderr
    assert _x264_subme(tmp_path / "live.mp4") == subme[chosen]
    # A preset typed on the command line is obeyed, live or not; a file run keeps veryfast.
    res = subprocess.run([sys.executable, "-m", "stabcli", str(src), "-o", str(tmp_path / "mine.mp4"), "--realtime",
                          "--preset", "ultrafast", "-q"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert _x264_subme(tmp_path / "mine.mp4") == 0
    assert run_cli(src, "-o", tmp_path / "file.mp4", "-q")[0] == 0 and _x264_subme(tmp_path / "file.mp4") == 2


def _x264_setting(path, name: str) -> int:
    import re

    m = re.search(rb" " + name.encode() + rb"=(\d+)", open(path, "rb").read())
    assert m, f"no x264 {name} in the stream"
    return int(m.group(1))


def test_live_encoder_gives_each_frame_out_at_once(tmp_path, clip_with_audio):
    # Frame threads make x264 hold threads - 1 frames back (67 ms at 30 fps on two cores)
    # before giving the first out; a live run uses slice threads, which hold none.
    assert stabilize_cmd(clip_with_audio, "-o", tmp_path / "live.mp4", "-q", "--realtime").returncode == 0
    assert _x264_setting(tmp_path / "live.mp4", "sliced_threads") == 1
    assert _x264_setting(tmp_path / "live.mp4", "bframes") == 0


def test_read_to_written_counts_the_frames_an_encoder_holds_back():
    import time

    from stabcli.io.writer import ThreadedWriter

    class HoldsTwo:
        """An encoder with two frames of delay: nothing out for the first two, then one a call."""

        def __init__(self):
            self.n = 0

        def write(self, image, pts):
            self.n += 1
            time.sleep(0.02)
            return 0 if self.n <= 2 else 1

        def close(self):
            pass

    got = []
    w = ThreadedWriter(HoldsTwo(), on_written=got.append)
    for i in range(5):
        w.write(None, i, time.perf_counter())
        time.sleep(0.03)
    w.close()
    assert len(got) == 5  # the flush gave out the last two
    # Frame 0 came out with the third write: two more frame periods than its own encode.
    assert got[0] >= 0.06, got


@pytest.mark.realtime
def test_realtime_decodes_each_frame_when_a_live_feed_would_send_it(clip_with_audio):
    # A live feed sends frame n at its time, so it is decoded then: a rehearsal that decoded
    # it as soon as frame n - 1 was handed over (and held it) put the decode on top of the
    # work on frame n - 1, which made the live work figures worse than a feed's.
    import time

    from stabcli.io import open_source
    from stabcli.io.reader import ThreadedReader
    from stabcli.io.sources import SourceOptions

    src = open_source(str(clip_with_audio), SourceOptions(copy_audio=False))
    decoded_at = []
    to_frame = src._to_frame

    def timed(*a):
        fr = to_frame(*a)
        decoded_at.append(time.perf_counter())
        return fr

    src._to_frame = timed
    read_at = [it.read_at for it in ThreadedReader(src, realtime=True, max_frames=30).start() if it.frame]
    src.close()
    period = 1 / FPS
    assert len(read_at) == 30
    # Frame k + 1 (decoded_at starts there: the first frame was decoded when the file was opened)
    # is decoded most of a frame period after frame k was handed over, not straight after it.
    waits = np.array(decoded_at[:29]) - np.array(read_at[:29])
    assert np.median(waits) > 0.6 * period, waits
    # One frame a period, not bunched (B-frames paced by pts came three at a time); the 10th
    # percentile, so one late wake-up on a loaded machine (a short gap after it) is not bunching.
    assert np.percentile(np.diff(read_at), 10) > 0.3 * period, np.diff(read_at)


@pytest.mark.realtime
def test_realtime_a_consumer_slower_than_the_feed_gets_fresh_frames_not_a_growing_delay():
    # The start-up allowance (a network input's probe burst, worked off rather than dropped) must
    # not hold back the live policy for a paced file when the work is slower than the feed: the
    # waiting frames then grew to 24 at 1080p on a loaded machine (0.9 s behind, none dropped).
    import time

    from stabcli.io.reader import ThreadedReader
    from stabcli.io.sources import Frame

    fps, n = 100.0, 120

    class Paced:  # a source of n frames at fps, already decoded
        def __iter__(self):
            for i in range(n):
                yield Frame(np.zeros((2, 2), np.uint8), i, i / fps, 0, None)

    reader = ThreadedReader(Paced(), realtime=True).start()
    waits = []
    for it in reader:
        if it.frame is not None:
            waits.append(time.perf_counter() - it.read_at)
            time.sleep(1.5 / fps)  # the work: 1.5 frame periods a frame
    assert reader.dropped > 0 and len(waits) + reader.dropped == n
    # After the first frames, a frame waits about as long as the queue is (2 frames), not more and
    # more (the old rule: 0.3 s by the end); the 90th percentile, for a sleep that overshoots.
    assert np.percentile(waits[len(waits) // 2:], 90) < 6 / fps, waits
