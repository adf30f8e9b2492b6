"""The edges where work used to be lost: every file a run writes, every signal, every stalled peer.

Each case is run as the process a user starts (``python -m stabcli``), with
the signal, the closed stream or the stalled reader it names, and bounded in
time. What is checked is what the user relies on: the exit code, one line on
stderr and no traceback, the input untouched, no hidden partial file left,
and for a stopped run, a playable output holding the frames it reports.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import signal
import socket
import stat
import subprocess
import sys
import threading
import time

import av
import pytest

from stabcli.config import SmoothingConfig
from stabcli.errors import StabError
from stabcli.io.target import Target, plan_targets, written_in_place
from stabcli.signals import signal_number
from stabcli.synth import shaky_clip, write_clip

from .conftest import FPS, StderrWatch, default_sigint, probe, read_frames, stop_reading

N = 60


def _render(factory, name: str, frames: int, size: tuple[int, int], seed: int, audio: bool = False):
    path = factory.mktemp(name) / "in.mp4"
    write_clip(str(path), shaky_clip(frames, size, FPS, shake_px=size[0] / 100, seed=seed)[0], FPS, audio=audio)
    return path


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """60 frames of 160x90 H.264 + AAC: short runs."""
    return _render(tmp_path_factory, "edges", N, (160, 90), 5, audio=True)


@pytest.fixture(scope="module")
def long_clip(tmp_path_factory):
    """20 s at 320x180: still running when a signal lands."""
    return _render(tmp_path_factory, "edges_long", 600, (320, 180), 6)


@pytest.fixture(scope="module")
def batch_clip(tmp_path_factory):
    """40 s at 320x180: a batch file is far from done when the signal lands, even on a loaded machine."""
    return _render(tmp_path_factory, "edges_batch", 1200, (320, 180), 7)


@pytest.fixture(scope="module")
def run_out_clip(tmp_path_factory):
    """10 s at 320x180, for batches whose files run to their end: stopped by the progress bars' clock."""
    return _render(tmp_path_factory, "edges_batch_short", 300, (320, 180), 8)


def sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def leftovers(folder) -> list[str]:
    return [n for n in os.listdir(folder) if ".partial." in n]


def cli(*args, timeout=120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stabcli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kw)


def start(*args, **kw) -> subprocess.Popen:
    kw.setdefault("stdout", subprocess.DEVNULL)
    kw.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen([sys.executable, "-m", "stabcli", *map(str, args)], text=True,
                            preexec_fn=default_sigint, **kw)


def one_error(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def wait_for_partial(folder, stem: str, min_bytes: int = 20_000, timeout: float = 60) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        for name in os.listdir(folder):
            try:
                if name.startswith(f".{stem}.partial.") and os.path.getsize(os.path.join(folder, name)) >= min_bytes:
                    return
            except FileNotFoundError:  # put in place (or removed) between the listing and the size
                continue
        time.sleep(0.05)
    raise AssertionError(f"no partial file of {stem} in {folder}")


# --- 1. one output rule for every file -----------------------------------------------------------

@pytest.mark.parametrize("option", ["--stats-json", "--transforms", "--compare", "--show-tracks"])
def test_no_output_may_be_the_input_or_the_video(tmp_path, clip, option):
    before = sha(clip)
    # A trace must end in .csv: its link to the input does (a .mp4 is refused for its name first).
    link = tmp_path / ("link.csv" if option == "--transforms" else "link.mp4")
    os.symlink(clip, link)
    out = tmp_path / "out.mp4"
    for path in ([link] if option == "--transforms" else [clip, link]):
        res = cli(clip, "-o", out, option, path, "-y")
        assert res.returncode == 1 and "is the input file" in one_error(res.stderr)
    twin = tmp_path / "twin.csv"
    os.symlink(out, twin)
    res = cli(clip, "-o", out, option, twin if option == "--transforms" else out, "-y")
    assert res.returncode == 1 and "named for both" in one_error(res.stderr)
    assert sha(clip) == before
    assert sorted(os.listdir(tmp_path)) == sorted([link.name, "twin.csv"])


def test_an_input_on_stdin_is_never_the_output(tmp_path):
    """``stabilize - -o clip.mkv -y < clip.mkv`` would replace the very file it reads."""
    mkv = tmp_path / "in.mkv"
    write_clip(str(mkv), shaky_clip(20, (160, 90), FPS, seed=1)[0], FPS)
    before = sha(mkv)
    with open(mkv, "rb") as stdin:
        res = cli("-", "-o", mkv, "-y", stdin=stdin)
    assert res.returncode == 1 and "is the input file" in one_error(res.stderr)
    assert sha(mkv) == before and leftovers(tmp_path) == []


def test_two_outputs_on_stdout_are_refused_whatever_their_spelling(tmp_path, clip):
    """``-o -`` with ``--stats-json /dev/stdout`` (or ``--transforms -`` with ``-o /dev/stdout``) would write
    both into one stream: a file redirected there would keep only the last, a pipe would get a mix."""
    for args in (["-o", "-", "--stats-json", "/dev/stdout"], ["-o", "/dev/stdout", "--format", "nut",
                                                             "--transforms", "-"]):
        with open(tmp_path / "f.bin", "wb") as stdout:
            res = subprocess.run([sys.executable, "-m", "stabcli", str(clip), *args, "--max-frames", "5"],
                                 stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=120)
        assert res.returncode == 1 and "named for both" in one_error(res.stderr), args
        assert (tmp_path / "f.bin").stat().st_size == 0
    # ... while one output on stdout and one in a file is fine, and --stats-json - is stdout too.
    out = tmp_path / "out.mp4"
    res = cli(clip, "-o", out, "--stats-json", "-", "-q")
    assert res.returncode == 0 and json.loads(res.stdout)["frames"] == N
    assert not (tmp_path / "-").exists() and probe(out)["frames"] == N


def test_the_motion_file_read_is_never_written(tmp_path, clip):
    motion = tmp_path / "m.json"
    res = subprocess.run([sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()", "detect", str(clip),
                          "-o", str(motion), "-q"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    before = sha(motion)
    for option in ("--transforms", "--stats-json"):
        res = cli(clip, "-o", tmp_path / "out.mp4", "--motion-file", motion, option, motion, "-y")
        assert res.returncode == 1 and "is the file this run reads for --motion-file" in one_error(res.stderr)
    assert sha(motion) == before and not (tmp_path / "out.mp4").exists()


def test_an_audio_encoder_is_refused_as_the_video_codec(tmp_path, clip):
    for codec in ("aac", "pcm_s16le"):
        res = cli(clip, "-o", tmp_path / "out.mp4", "--codec", codec)
        assert res.returncode == 2 and "not video" in one_error(res.stderr)
    assert not (tmp_path / "out.mp4").exists()


def test_settings_that_cannot_work_on_the_output_are_refused_before_any_frame(tmp_path, clip):
    import pty

    out = tmp_path / "out.mp4"
    for args, says in ((["-o", out, "--format", "rawvideo"], "the name"),  # raw pictures in a .mp4
                       (["-o", out, "--stall-timeout", "nan"], "--stall-timeout")):
        res = cli(clip, *args)
        assert res.returncode == 2 and says in one_error(res.stderr), args
    # Video onto a terminal, however it is spelled.
    main_fd, tty = pty.openpty()
    try:
        for name in ("-", "/dev/stdout"):
            res = subprocess.run([sys.executable, "-m", "stabcli", str(clip), "-o", name], stdout=tty,
                                 stderr=subprocess.PIPE, text=True, timeout=120)
            assert res.returncode == 2 and "is a terminal" in one_error(res.stderr), name
    finally:
        os.close(tty)
        os.close(main_fd)
    assert not out.exists()


def test_streams_that_lose_nothing_by_sharing_are_not_refused(tmp_path, clip):
    """Two outputs into /dev/null are two discards; stdin and stdout as the two ends of one socket
    (socat EXEC:, inetd, systemd Accept=yes) are a conversation, not a file written over its input."""
    res = cli(clip, "-o", "/dev/null", "--stats-json", "/dev/null", "--max-frames", "5", "-q")
    assert res.returncode == 0, res.stderr
    probe_script = (
        "import os, socket; a, b = socket.socketpair(); os.dup2(b.fileno(), 0); os.dup2(b.fileno(), 1)\n"
        "from stabcli.io.target import plan_targets\n"
        "plan_targets('-', [('-o', '-')], False)\n"
        "try:\n    plan_targets('-', [('-o', '-'), ('--transforms', '/dev/stdout')], False)\n"
        "except Exception as e:\n    print(e, file=__import__('sys').stderr)\n")
    res = subprocess.run([sys.executable, "-c", probe_script], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "named for both" in res.stderr, res.stderr


def test_a_fifo_nobody_reads_times_out_at_the_stall_timeout(tmp_path, clip):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    res = cli(clip, "-o", fifo, "--stall-timeout", "1", timeout=60)
    assert res.returncode == 1 and "no program opened this FIFO to read within 1 s" in one_error(res.stderr)
    assert time.monotonic() - t0 < 30


@pytest.mark.parametrize("smoother", ["planner-hp", "l1"])
def test_a_video_fifo_nobody_reads_is_refused_before_the_input_is_read(tmp_path, smoother):
    """The -o FIFO was opened with the video: after the input (here a FIFO nobody writes to, which
    blocks its open), and for a two-pass smoother after the whole first pass."""
    src, fifo = tmp_path / "in.y4m", tmp_path / "out"
    os.mkfifo(src)
    os.mkfifo(fifo)
    t0 = time.monotonic()
    res = cli(src, "-o", fifo, "--smoother", smoother, "--stall-timeout", "1", timeout=60)
    assert res.returncode == 1 and "no program opened this FIFO to read within 1 s" in one_error(res.stderr)
    assert time.monotonic() - t0 < 30


def _diagnostics_fifo(tmp_path, option: str) -> tuple[list, object]:
    """The arguments that send ``option``'s output into a new FIFO, and that FIFO."""
    if option == "--plot":  # one figure of the folder is a FIFO
        plots = tmp_path / "plots"
        plots.mkdir()
        fifo = plots / "motion.png"
        os.mkfifo(fifo)
        return ["--plot", plots], fifo
    fifo = tmp_path / ("trace.csv" if option == "--transforms" else "diag")  # a trace is named by its format
    os.mkfifo(fifo)
    return [option, fifo], fifo


@pytest.mark.parametrize("option", ["--transforms", "--stats-json", "--compare", "--show-tracks", "--plot"])
def test_a_diagnostics_fifo_nobody_reads_is_refused_before_any_work(tmp_path, clip, option):
    """As ``-o FIFO``: one line after --stall-timeout, exit 1. Opened when planned, so even --stats-json
    and the figures, written at the end, are refused before the first frame: nothing is written."""
    args, fifo = _diagnostics_fifo(tmp_path, option)
    out = tmp_path / "out.mp4"
    t0 = time.monotonic()
    res = cli(clip, "-o", out, *args, "--stall-timeout", "1", "-q", timeout=60)
    assert res.returncode == 1
    assert one_error(res.stderr) == (f"stabilize: error: {fifo}: no program opened this FIFO to read within 1 s "
                                     f"(--stall-timeout)")
    assert time.monotonic() - t0 < 30
    assert not out.exists() and leftovers(tmp_path) == []


def _read_all(fifo, into: list) -> threading.Thread:
    """A reader for ``fifo``: everything written to it ends up in ``into[0]``."""
    def read():
        with open(fifo, "rb") as f:
            into.append(f.read())
    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    return thread


@pytest.mark.parametrize("option", ["--transforms", "--stats-json", "--compare", "--show-tracks", "--plot"])
def test_a_diagnostics_fifo_that_is_read_gets_its_output(tmp_path, clip, option):
    args, fifo = _diagnostics_fifo(tmp_path, option)
    got: list = []
    reader = _read_all(fifo, got)
    out = tmp_path / "out.mp4"
    res = cli(clip, "-o", out, *args, "--stall-timeout", "5", "-q", timeout=120)
    assert res.returncode == 0, res.stderr
    reader.join(10)
    data = got[0]
    if option == "--stats-json":
        assert json.loads(data)["frames"] == N
    elif option == "--transforms":
        lines = data.decode().splitlines()
        assert lines[0].startswith("# stabcli-trace 1 ") and len(lines) == 2 + N
    elif option == "--plot":
        assert data[:4] == b"\x89PNG" and stat.S_ISFIFO(os.stat(fifo).st_mode)
    else:  # a video stream, as -o FIFO writes one
        (tmp_path / "got.nut").write_bytes(data)
        assert probe(tmp_path / "got.nut")["frames"] == N
    assert probe(out)["frames"] == N and leftovers(tmp_path) == []


def test_a_tap_pipe_given_up_fails_at_once_and_its_reader_still_sees_the_end():
    """After the limit a write fails (ETIMEDOUT), later ones and the close at once; the descriptor is
    closed by the writer's worker once its blocked write returns, so a reader that reads again gets
    the end of the stream, not a wait for the whole process to end."""
    from stabcli.io.pipe import open_guarded

    r, w = os.pipe()
    os.set_blocking(w, False)
    try:
        while True:
            os.write(w, b"\0" * 4096)
    except BlockingIOError:
        pass
    os.set_blocking(w, True)
    f = open_guarded(w, "wb", 0.5, buffering=0)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="its reader took no data for 0.5 s"):
        for _ in range(10):
            f.write(b"x" * 1000)
    assert time.monotonic() - t0 < 5
    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        f.write(b"y")
    f.close()
    assert time.monotonic() - t0 < 0.5
    got: list = []
    reader = threading.Thread(target=lambda: got.append(open(r, "rb").read()), daemon=True)
    reader.start()
    reader.join(10)  # returns at the end: the worker closed the write end after its blocked write
    assert not reader.is_alive() and set(got[0]) <= {0, ord("x")}


@pytest.mark.parametrize("option", ["--transforms", "--stats-json", "--compare", "--show-tracks", "--plot"])
def test_a_diagnostics_fifo_whose_reader_stops_is_dropped_after_the_stall_timeout(tmp_path, clip, option):
    """The run blocked for ever in the tap's write. Now, as a tap that hits a full disk: after
    --stall-timeout with no data taken it is dropped and named (exit 1), and the video is complete."""
    args, fifo = _diagnostics_fifo(tmp_path, option)
    held = stop_reading(fifo)
    out = tmp_path / "out.mp4"
    try:
        t0 = time.monotonic()
        res = cli(clip, "-o", out, *args, "--stall-timeout", "1", "-q", timeout=60)
        took = time.monotonic() - t0
    finally:
        os.close(held)
    assert res.returncode == 1
    line = one_error(res.stderr)
    assert line.startswith(f"stabilize: error: {fifo}") and "its reader took no data for 1 s" in line, line
    assert took < 30 and probe(out)["frames"] == N and leftovers(tmp_path) == []


def test_a_json_trace_into_a_fifo_is_the_document_a_file_gets(tmp_path, clip):
    """The JSON writer sought back over its closing brackets at every row: into a FIFO the trace
    failed at its first frame (illegal seek). Streamed, its reader gets the bytes a file holds."""
    fifo, file = tmp_path / "fifo.json", tmp_path / "file.json"
    os.mkfifo(fifo)
    got: list = []
    reader = _read_all(fifo, got)
    res = cli(clip, "-o", tmp_path / "a.mp4", "--transforms", fifo, "--stall-timeout", "5", "-q", timeout=120)
    assert res.returncode == 0, res.stderr
    reader.join(10)
    assert cli(clip, "-o", tmp_path / "b.mp4", "--transforms", file, "-q").returncode == 0
    doc = json.loads(got[0])
    assert doc["format"] == "stabcli-trace" and len(doc["frames"]) == N
    assert got[0] == file.read_bytes() and leftovers(tmp_path) == []


def test_a_json_trace_of_no_frame_into_a_pipe_is_valid(tmp_path):
    """Closed before its first row (no frame came), the streamed document still closes."""
    from stabcli.diagnostics import TraceWriter

    r, w = os.pipe()
    writer = TraceWriter(Target(str(tmp_path / "t.json"), "--transforms", in_place=True, fd=w))
    writer.close()
    with open(r, "rb") as f:
        doc = json.loads(f.read())
    assert doc["format"] == "stabcli-trace" and doc["frames"] == []


def toolbox(*args, timeout=120) -> subprocess.CompletedProcess:
    """``stabcli ARGS`` as its console script runs it."""
    return subprocess.run([sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def saved_trace(tmp_path_factory, clip):
    path = tmp_path_factory.mktemp("saved") / "run.csv"
    res = cli(clip, "-o", path.with_suffix(".mp4"), "--transforms", path, "-q")
    assert res.returncode == 0, res.stderr
    return path


def _tool_fifo(tmp_path, command: str, clip, trace) -> tuple[list, object]:
    """The arguments of ``stabcli detect`` or ``stabcli plot`` writing into a new FIFO, and that FIFO."""
    if command == "detect":
        fifo = tmp_path / "motion.json"
        args = ["detect", clip, "-o", fifo, "-q"]
    else:
        (tmp_path / "plots").mkdir()
        fifo = tmp_path / "plots" / "motion.png"
        args = ["plot", trace, "-o", tmp_path / "plots"]
    os.mkfifo(fifo)
    return args, fifo


@pytest.mark.parametrize("reader", ["none", "stalled"])
@pytest.mark.parametrize("command", ["detect", "plot"])
def test_detect_and_plot_take_stall_timeout_for_their_fifos(tmp_path, clip, saved_trace, command, reader):
    """They waited the default 10 s, and the error named a --stall-timeout they did not have; the
    detect FIFO was opened only after the whole pass. Now as stabilize: refused before the work,
    and a reader that stops reading is given up after the limit."""
    args, fifo = _tool_fifo(tmp_path, command, clip, saved_trace)
    held = stop_reading(fifo) if reader == "stalled" else None
    try:
        t0 = time.monotonic()
        res = toolbox(*args, "--stall-timeout", "1", timeout=60)
        took = time.monotonic() - t0
    finally:
        if held is not None:
            os.close(held)
    assert res.returncode == 1
    line = one_error(res.stderr)
    if reader == "none":
        assert line == f"stabcli: error: {fifo}: no program opened this FIFO to read within 1 s (--stall-timeout)"
    else:
        assert line.startswith(f"stabcli: error: {fifo}") and "its reader took no data for 1 s" in line, line
    assert took < 30


@pytest.mark.parametrize("command", ["detect", "plot"])
def test_detect_and_plot_into_a_fifo_that_is_read(tmp_path, clip, saved_trace, command):
    args, fifo = _tool_fifo(tmp_path, command, clip, saved_trace)
    got: list = []
    reader = _read_all(fifo, got)
    res = toolbox(*args, "--stall-timeout", "5", timeout=120)
    assert res.returncode == 0, res.stderr
    reader.join(10)
    if command == "detect":
        assert json.loads(got[0])["width"] > 0  # the motion file, whole
    else:
        assert got[0][:4] == b"\x89PNG"


def test_stats_json_obeys_the_rule_and_is_put_in_place(tmp_path, clip):
    stats = tmp_path / "s.json"
    stats.write_text("earlier")
    res = cli(clip, "-o", tmp_path / "out.mp4", "--stats-json", stats, "-q")
    assert res.returncode == 1 and "already exists (use -y" in one_error(res.stderr)
    assert stats.read_text() == "earlier" and not (tmp_path / "out.mp4").exists()
    res = cli(clip, "-o", tmp_path / "out.mp4", "--stats-json", tmp_path / "nodir" / "s.json", "-q")
    assert res.returncode == 1 and "output folder does not exist" in one_error(res.stderr)
    res = cli(clip, "-o", tmp_path / "out.mp4", "--stats-json", stats, "-q", "-y")
    assert res.returncode == 0, res.stderr
    doc = json.loads(stats.read_text())
    assert doc["frames"] == N and leftovers(tmp_path) == []
    # Self-describing: what made it, as a trace's header says, and the summary's numbers.
    assert (doc["format"], doc["version"]) == ("stabcli-stats", 1)
    meta = doc["meta"]
    assert (meta["input"], meta["frames"], meta["smoother"], meta["crop_percent"]) == (
        str(clip), N, SmoothingConfig().method, 10.0)
    assert meta["width"] > 0 and meta["fps"] == FPS and "stabcli" in meta
    run = doc["run"]
    assert run["frames_out"] == N and run["zoom"] == pytest.approx(1 / 0.9) and run["interrupted"] is False


def test_stats_json_on_a_full_disk_is_one_line_and_the_video_stays(tmp_path, clip):
    stats = tmp_path / "s.json"
    os.symlink("/dev/full", stats)  # every write fails with ENOSPC
    out = tmp_path / "out.mp4"
    res = cli(clip, "-o", out, "--stats-json", stats, "-q")
    assert res.returncode == 1
    assert one_error(res.stderr) == f"stabilize: error: {stats} (--stats-json): write failed (no space left on device)"
    assert probe(out)["frames"] == N and os.path.islink(stats)


def test_existing_figures_are_not_replaced_without_y(tmp_path, clip):
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "gain.png").write_bytes(b"an earlier figure")
    res = cli(clip, "-o", tmp_path / "out.mp4", "--plot", plots, "-q")
    assert res.returncode == 1 and "gain.png (--plot): already exists" in one_error(res.stderr)
    assert (plots / "gain.png").read_bytes() == b"an earlier figure"
    res = cli(clip, "-o", tmp_path / "out.mp4", "--plot", plots, "-q", "-y")
    assert res.returncode == 0, res.stderr
    assert (plots / "gain.png").read_bytes()[:4] == b"\x89PNG"
    assert leftovers(plots) == [] and leftovers(tmp_path) == []


# --- 2. stderr going away never decides the video's fate ----------------------------------------

@pytest.mark.parametrize("stderr", ["full", "closed", "reader_gone"])
def test_a_failing_stderr_does_not_cut_the_video(tmp_path, clip, stderr):
    out = tmp_path / "out.mp4"
    write_clip(str(out), read_frames(clip, 5), FPS)  # a complete earlier output, replaced with -y
    args = [sys.executable, "-m", "stabcli", str(clip), "-o", str(out), "-y"]
    if stderr == "full":
        with open("/dev/full", "w") as full:
            res = subprocess.run(args, stderr=full, timeout=120)
    elif stderr == "closed":
        res = subprocess.run(["sh", "-c", '"$@" 2>&-', "sh", *args], timeout=120)
    else:
        r, w = os.pipe()
        os.close(r)  # as `2>&1 | head` once head has left
        res = subprocess.run(args, stderr=w, timeout=120)
        os.close(w)
    assert res.returncode == 0
    assert probe(out)["frames"] == N
    assert leftovers(tmp_path) == []


def test_a_batch_with_stderr_gone_still_finishes_every_file(tmp_path, clip):
    src = tmp_path / "in"
    src.mkdir()
    for name in ("a.mp4", "b.mp4"):
        os.link(clip, src / name)
    out = tmp_path / "out"
    r, w = os.pipe()
    os.close(r)
    res = subprocess.run([sys.executable, "-m", "stabcli", str(src), "-o", f"{out}/", "--jobs", "2"], stderr=w,
                         timeout=180)
    os.close(w)
    assert res.returncode == 0
    assert [probe(out / n)["frames"] for n in ("a_stab.mp4", "b_stab.mp4")] == [N, N]


def test_an_overlay_streams_to_an_url(tmp_path, clip):
    """--compare tcp://... was opened as a file named so ("No such file or directory")."""
    server = socket.create_server(("127.0.0.1", 0))
    got = bytearray()

    def receive():
        conn, _ = server.accept()
        with conn:
            while chunk := conn.recv(65536):
                got.extend(chunk)

    t = threading.Thread(target=receive, daemon=True)
    t.start()
    port = server.getsockname()[1]
    res = cli(clip, "-o", tmp_path / "out.mp4", "--compare", f"tcp://127.0.0.1:{port}", "-q")
    t.join(timeout=30)
    server.close()
    assert res.returncode == 0, res.stderr
    assert len(got) > 10_000 and got[0] == 0x47  # an MPEG-TS stream, as -o streams one


# --- 3. two runs, one name -----------------------------------------------------------------------

def test_partial_names_are_unique_per_run(tmp_path):
    a = plan_targets(None, [("-o", str(tmp_path / "x.mp4"))], False)[0]
    assert a.write_path.endswith(f".x.partial.{os.getpid()}.mp4")


def test_a_file_that_appears_meanwhile_is_not_replaced(tmp_path):
    out = tmp_path / "x.mp4"
    target = plan_targets(None, [("-o", str(out))], False)[0]
    with open(target.write_path, "wb") as f:
        f.write(b"this run")
    out.write_bytes(b"another run")  # after our checks
    with pytest.raises(StabError, match="appeared while this run was writing"):
        target.commit()
    assert out.read_bytes() == b"another run"
    assert (tmp_path / f"x.{os.getpid()}.mp4").read_bytes() == b"this run"
    assert leftovers(tmp_path) == []
    # With -y the file replaced must still be the one that was checked.
    target = plan_targets(None, [("-o", str(out))], True)[0]
    with open(target.write_path, "wb") as f:
        f.write(b"third")
    os.remove(out)
    out.write_bytes(b"a fourth program")
    with pytest.raises(StabError):
        target.commit()
    assert out.read_bytes() == b"a fourth program"


def test_a_long_name_that_appears_meanwhile_still_keeps_this_runs_file(tmp_path):
    """The kept-aside name (NAME.PID.EXT) of a name as long as the folder takes was too long: the
    rename failed and the finished file was discarded."""
    out = tmp_path / ("b" * (os.pathconf(tmp_path, "PC_NAME_MAX") - 4) + ".mp4")
    target = plan_targets(None, [("-o", str(out))], False)[0]
    with open(target.write_path, "wb") as f:
        f.write(b"this run")
    out.write_bytes(b"another run")
    with pytest.raises(StabError, match="kept this run's file as") as e:
        target.commit()
    aside = str(e.value).rsplit(" as ", 1)[1]
    assert open(aside, "rb").read() == b"this run" and out.read_bytes() == b"another run"


def test_two_concurrent_runs_on_one_output_never_corrupt_it(tmp_path, long_clip):
    out = tmp_path / "out.mp4"
    procs = [start(long_clip, "-o", out, "-q", "--max-frames", 300) for _ in range(2)]
    errs = [p.communicate(timeout=180)[1] for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 1], errs
    loser = errs[[p.returncode for p in procs].index(1)]
    assert "appeared while this run was writing" in one_error(loser)
    assert probe(out)["frames"] == 300
    kept = [n for n in os.listdir(tmp_path) if n.startswith("out.") and n != "out.mp4"]
    assert len(kept) == 1 and probe(tmp_path / kept[0])["frames"] == 300
    assert leftovers(tmp_path) == []


def test_a_dangling_link_is_replaced_with_y_and_refused_without(tmp_path, clip):
    """With -y the whole run was done, then its file kept aside: "appeared while this run was writing"."""
    out = tmp_path / "dangling.mp4"
    os.symlink(tmp_path / "nowhere.mp4", out)
    assert "already exists" in one_error(cli(clip, "-o", out, "-q").stderr)
    res = cli(clip, "-o", out, "-y", "-q")
    assert res.returncode == 0, res.stderr
    assert not out.is_symlink() and probe(out)["frames"] > 0
    assert not (tmp_path / "nowhere.mp4").exists() and leftovers(tmp_path) == []


def test_a_name_as_long_as_the_folder_takes_is_written(tmp_path, clip):
    """The partial file's name is longer than the target's: a 250-byte name failed as "too long"."""
    out = tmp_path / ("b" * (os.pathconf(tmp_path, "PC_NAME_MAX") - 4) + ".mp4")
    res = cli(clip, "-o", out, "-q")
    assert res.returncode == 0, res.stderr
    assert probe(out)["frames"] > 0 and leftovers(tmp_path) == []


# --- 4. devices and /dev links are written in place ----------------------------------------------

def test_dev_stdout_redirected_to_a_file_is_written_in_place(tmp_path, clip):
    dest = tmp_path / "stream.nut"
    link = tmp_path / "mine.nut"
    os.symlink("/proc/self/fd/1", link)  # a user's own link to stdout
    for target in ("/dev/stdout", str(link)):
        with open(dest, "wb") as f:
            res = subprocess.run([sys.executable, "-m", "stabcli", str(clip), "-o", target, "--format", "nut",
                                  "-y", "-q"], stdout=f, stderr=subprocess.PIPE, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert probe(dest)["frames"] == N
    assert os.path.islink("/dev/stdout") and os.path.islink(link)
    assert written_in_place("/dev/stdout") and written_in_place(str(link)) and written_in_place("/dev/null")
    assert not written_in_place(str(tmp_path / "plain.mp4"))


# --- 4b. FFmpeg's local spellings and /proc paths obey the file rules ----------------------------

def _container(path) -> str:
    with av.open(str(path)) as c:
        return c.format.name


@pytest.mark.parametrize("option", ["-o", "--compare", "--show-tracks", "--transforms", "--stats-json"])
def test_a_file_url_output_is_refused_before_any_work(tmp_path, clip, option):
    """``-o file://$PWD/victim.mp4`` skipped every file rule (an URL): FFmpeg overwrote the input,
    and an existing file without -y. Now refused with the plain path to give instead, exit 2."""
    victim = tmp_path / ("victim.csv" if option == "--transforms" else
                         "victim.json" if option == "--stats-json" else "victim.mp4")
    victim.write_bytes(clip.read_bytes())
    inp = tmp_path / "in.mp4"
    inp.write_bytes(clip.read_bytes())
    before = sorted(os.listdir(tmp_path))
    for spelling in (f"file://{victim}", f"file:{victim}", f"file:{victim.name}", f"FILE://{victim}"):
        args = ["-o", spelling] if option == "-o" else ["-o", tmp_path / "out.mp4", option, spelling]
        res = cli(victim if option == "-o" else inp, *args, "-q", cwd=tmp_path)
        assert res.returncode == 2, res.stderr
        line = one_error(res.stderr)
        assert "for a local file give its path itself, without file:" in line and spelling in line, line
    assert sha(victim) == sha(clip) and sorted(os.listdir(tmp_path)) == before


@pytest.mark.parametrize("url", ["crypto+file://{}", "async://{}", "tee://{}", "md5://{}", "cache://{}",
                                 "subfile://{}", "concat://{}", "pipe://1", "fd://1", "nosuch://{}"])
def test_output_urls_ffmpeg_writes_on_this_machine_are_refused(tmp_path, clip, url):
    """Only network streams may be output URLs: the others open a local file or descriptor past the checks."""
    victim = tmp_path / "victim.mp4"
    victim.write_bytes(clip.read_bytes())
    res = cli(clip, "-o", url.format(victim), "-q")
    assert res.returncode == 2 and "is not a network stream" in one_error(res.stderr), res.stderr
    assert sha(victim) == sha(clip) and os.listdir(tmp_path) == ["victim.mp4"]


def test_names_with_a_protocol_but_no_slashes_are_local_files(tmp_path, clip):
    """``tee:victim.mp4`` is a file of that name (as an input of that name is read), never victim.mp4."""
    victim = tmp_path / "victim.mp4"
    victim.write_bytes(clip.read_bytes())
    for name in ("tee:victim.mp4", "crypto:victim.mp4", "pipe:1.mp4"):
        res = cli(victim, "-o", name, "-q", cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        assert probe(tmp_path / name)["frames"] == N
    res = cli(victim, "-o", "pipe:1", "-q", cwd=tmp_path)  # a name like any other: no extension, no container
    assert res.returncode == 2 and one_error(res.stderr).endswith(
        "-o pipe:1: no extension to choose the container by; add one (.mp4, .mkv, .mov, .ts, .nut) or name "
        "it with --format"), res.stderr
    assert sha(victim) == sha(clip) and leftovers(tmp_path) == []


@pytest.mark.parametrize("option", ["-o", "--transforms", "--plot"])
def test_a_batch_into_a_file_url_folder_is_refused_and_makes_no_folder(tmp_path, clip, option):
    """``-o file:///tmp/x/`` made a local folder tree called ``file:`` and wrote there."""
    args = ["-o", f"file://{tmp_path}/x/"] if option == "-o" else ["-o", tmp_path / "out", option,
                                                                   f"file://{tmp_path}/x"]
    (tmp_path / "in").mkdir()
    inputs = [tmp_path / "in" / "a.mp4", tmp_path / "in" / "b.mp4"]
    for path in inputs:
        path.write_bytes(clip.read_bytes())
    res = cli(*inputs, *args, "-q", cwd=tmp_path)
    assert res.returncode == 2 and "without file:" in one_error(res.stderr), res.stderr
    assert os.listdir(tmp_path) == ["in"] and sorted(os.listdir(tmp_path / "in")) == ["a.mp4", "b.mp4"]


def test_detect_and_plot_refuse_a_file_url(tmp_path, clip, saved_trace):
    res = toolbox("detect", clip, "-o", f"file://{tmp_path}/m.json", "-q")
    assert res.returncode == 2 and "without file:" in one_error(res.stderr), res.stderr
    res = toolbox("plot", saved_trace, "-o", f"file://{tmp_path}/plots")
    assert res.returncode == 2 and "without file:" in one_error(res.stderr), res.stderr
    assert os.listdir(tmp_path) == [] and not os.path.exists("file:")


def test_what_a_path_finally_is_decides_in_place(tmp_path):
    """By what the path resolves to, not by its spelling: a file under /proc/self/root is a file."""
    keep = tmp_path / "keep.mp4"
    keep.write_bytes(b"kept")
    link = tmp_path / "lnk.mp4"
    os.symlink(f"/proc/self/root{keep}", link)
    for path in (f"/proc/self/root{keep}", str(link), f"/proc/self/root{tmp_path}/new.mp4"):
        assert not written_in_place(path), path
    assert written_in_place("/dev/null") and written_in_place("/proc/self/fd/0") and written_in_place("/dev/fd/0")


@pytest.mark.parametrize("how", ["proc", "link"])
@pytest.mark.parametrize("option", ["-o", "--compare", "--transforms"])
def test_a_file_reached_through_proc_obeys_the_file_rules(tmp_path, clip, option, how):
    """``-o /proc/self/cwd/keep.mp4`` (or a link into /proc) replaced keep.mp4 without -y, in place, as NUT."""
    keep = tmp_path / ("keep.csv" if option == "--transforms" else "keep.mp4")
    keep.write_bytes(b"keep me")
    if how == "proc":
        name = f"/proc/self/cwd/{keep.name}"
    else:
        name = "lnk" + keep.suffix
        os.symlink(f"/proc/self/cwd/{keep.name}", tmp_path / name)
    args = ["-o", name] if option == "-o" else ["-o", "out.mp4", option, name]
    res = cli(clip, *args, "-q", cwd=tmp_path)
    assert res.returncode == 1 and "already exists (use -y to overwrite)" in one_error(res.stderr), res.stderr
    assert keep.read_bytes() == b"keep me"
    res = cli(clip, *args, "-q", "-y", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    written = tmp_path / name if how == "link" else keep  # -y replaces a link as it is, as for any link
    if option == "--transforms":
        assert written.read_bytes() != b"keep me" and b"," in written.read_bytes()
    else:
        assert _container(written).startswith("mov,mp4") and probe(written)["frames"] == N
    assert leftovers(tmp_path) == []


@pytest.mark.skipif(not os.access("/dev/shm", os.W_OK), reason="no writable /dev/shm")
def test_a_file_in_dev_shm_is_a_file(tmp_path, clip):
    out = pathlib.Path(f"/dev/shm/stabcli-test-{os.getpid()}.mp4")
    try:
        out.write_bytes(b"keep me")
        res = cli(clip, "-o", out, "-q")
        assert res.returncode == 1 and "already exists" in one_error(res.stderr) and out.read_bytes() == b"keep me"
        res = cli(clip, "-o", out, "-q", "-y")
        assert res.returncode == 0 and _container(out).startswith("mov,mp4"), res.stderr
    finally:
        out.unlink(missing_ok=True)


def test_detect_and_plot_through_proc_obey_the_file_rules(tmp_path, clip, saved_trace):
    motion = f"/proc/self/root{tmp_path}/m.json"
    assert toolbox("detect", clip, "-o", motion, "-q").returncode == 0
    before = sha(tmp_path / "m.json")
    res = toolbox("detect", clip, "-o", motion, "-q")
    assert res.returncode == 1 and "already exists (use -y" in one_error(res.stderr), res.stderr
    plots = f"/proc/self/root{tmp_path}/kp"
    assert toolbox("plot", saved_trace, "-o", plots).returncode == 0
    figure = sha(tmp_path / "kp" / "motion.png")
    res = toolbox("plot", saved_trace, "-o", plots)
    assert res.returncode == 1 and "already exists (use -y" in one_error(res.stderr), res.stderr
    assert sha(tmp_path / "m.json") == before and sha(tmp_path / "kp" / "motion.png") == figure
    assert leftovers(tmp_path) == [] and leftovers(tmp_path / "kp") == []


def test_a_folder_renamed_mid_run_names_where_the_finished_file_is(tmp_path):
    """The error said only "cannot put the finished file in place (No such file or directory)"."""
    folder = tmp_path / "od1"
    folder.mkdir()
    target = plan_targets(None, [("-o", str(folder / "o.mp4"))], False)[0]
    with open(target.write_path, "wb") as f:
        f.write(b"finished frames")
    partial_name = os.path.basename(target.write_path)
    folder.rename(tmp_path / "od1moved")
    with pytest.raises(StabError) as e:
        target.commit()
    moved = tmp_path / "od1moved" / partial_name
    assert str(e.value) == (f"{folder / 'o.mp4'}: cannot put the finished file in place: its folder was moved "
                            f"or removed while this run was writing; the finished file is {moved}")
    assert moved.read_bytes() == b"finished frames"


# --- 5. a failing diagnostics output never costs the video ---------------------------------------

def test_a_failing_figure_is_named_and_the_video_stays(tmp_path, clip):
    plots = tmp_path / "plots"
    plots.mkdir()
    os.symlink("/dev/full", plots / "path.png")  # every write there fails: a full disk
    out = tmp_path / "out.mp4"
    res = cli(clip, "-o", out, "--plot", plots, "-y", "-q")
    assert res.returncode == 1
    assert one_error(res.stderr) == f"stabilize: error: {plots / 'path.png'}: cannot write the figure " \
                                    f"(no space left on device)"
    assert probe(out)["frames"] == N
    assert (plots / "motion.png").exists()
    assert leftovers(tmp_path) == [] and leftovers(plots) == []


def test_a_tap_failing_mid_run_is_dropped_and_the_video_kept(tmp_path, clip):
    from stabcli.job import stabilize_file

    class Breaks:
        needs_tracks = False
        needs_pictures = False
        path = str(tmp_path / "trace.bin")
        aborted = False

        def start(self, info):
            pass

        def frame(self, record, source, output):
            if record.index == 10:
                raise OSError(28, "No space left on device")

        def close(self):
            raise AssertionError("a failed tap is not closed")

        def abort(self):
            Breaks.aborted = True

    out = tmp_path / "out.mp4"
    result = stabilize_file(str(clip), str(out), taps=[Breaks()])
    assert result.tap_errors == [f"{Breaks.path}: no space left on device"]
    assert Breaks.aborted and probe(out)["frames"] == N


def test_a_trace_failing_mid_run_leaves_no_partial_file(tmp_path, clip):
    """The real tap, its real partial file: a full disk at frame 10 removes it; the video is whole."""
    from stabcli.diagnostics import TraceWriter
    from stabcli.job import stabilize_file

    out, trace = tmp_path / "out.mp4", tmp_path / "trace.csv"
    video, trace_target = plan_targets(str(clip), [("-o", str(out)), ("--transforms", str(trace))], False)
    writer = TraceWriter(trace_target)
    real_add = writer.add

    def add(record):
        if record.index == 10:
            assert leftovers(tmp_path)  # the trace's partial file is there, with 10 rows in it
            raise OSError(28, "No space left on device")
        real_add(record)

    writer.add = add
    result = stabilize_file(str(clip), video, taps=[writer])
    assert result.tap_errors == [f"{trace}: no space left on device"]
    assert not trace.exists() and leftovers(tmp_path) == [] and probe(out)["frames"] == N


# --- 6. a receiver that stops reading ------------------------------------------------------------

@pytest.fixture
def stalled_fifo(tmp_path):
    """A FIFO whose reader is there but never reads, its buffer already full."""
    path = tmp_path / "pipe"
    os.mkfifo(path)
    r = stop_reading(path)
    yield path
    os.close(r)


def test_a_stalled_output_times_out(stalled_fifo, long_clip):
    t0 = time.monotonic()
    res = cli(long_clip, "-o", stalled_fifo, "--format", "nut", "-q", "--stall-timeout", "1", timeout=60)
    assert res.returncode == 1
    assert "the reader took no data for 1 s" in one_error(res.stderr)
    assert time.monotonic() - t0 < 30


def _wait_until_blocked_in_a_pipe_write(pid: int, timeout: float = 30) -> None:
    """Until a thread of ``pid`` sleeps in a pipe write (the FIFO is full: the run is blocked on its
    output), however long the start-up takes on a loaded machine. Where /proc shows no wait channel
    (none but "0" within 3 s), the fixed 3 s this test used to wait."""
    t0 = time.monotonic()
    any_channel = False
    while time.monotonic() - t0 < timeout:
        try:
            chans = [open(f"/proc/{pid}/task/{tid}/wchan").read() for tid in os.listdir(f"/proc/{pid}/task")]
        except OSError:  # the run has ended: the caller's check says so
            return
        if any("pipe_write" in c or c == "pipe_wait" for c in chans):  # pipe_wait: kernels before 5.6
            return
        any_channel = any_channel or any(c not in ("", "0") for c in chans)
        if not any_channel and time.monotonic() - t0 >= 3:
            return
        time.sleep(0.05)


def _wait_until_idle(pid: int, timeout: float = 60) -> None:
    """Until process ``pid`` has used no CPU for 0.75 s (every thread of it waits)."""
    def cpu():
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])  # utime + stime

    deadline, last, still = time.monotonic() + timeout, -1, 0
    while time.monotonic() < deadline and still < 3:
        now = cpu()
        still, last = (still + 1 if now == last else 0), now
        time.sleep(0.25)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_ends_a_run_blocked_on_its_output(stalled_fifo, long_clip, sig):
    proc = start(long_clip, "-o", stalled_fifo, "--format", "nut", "-q")  # default timeout: 10 s
    _wait_until_blocked_in_a_pipe_write(proc.pid)
    assert proc.poll() is None
    proc.send_signal(sig)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=30)
    assert time.monotonic() - t0 < 4, err
    assert proc.returncode == 130 and "Traceback" not in err and "taking no data" in err


def test_an_interrupt_ends_a_run_blocked_on_a_diagnostics_fifo(tmp_path, long_clip):
    """With no limit (--stall-timeout 0) a tap's FIFO that stops reading holds the run; a stop signal
    still ends it within the video's patience: the tap is dropped, the video finalised and kept."""
    fifo, out = tmp_path / "trace.csv", tmp_path / "out.mp4"
    os.mkfifo(fifo)
    held = stop_reading(fifo)
    proc = start(long_clip, "-o", out, "--transforms", fifo, "--stall-timeout", "0", "-q")
    try:
        # The trace's writer thread blocks on the full FIFO at its first write, which can come before
        # the first frame (a stop then leaves nothing: 3 runs in 8 failed so); the run is held only
        # once its queue is full, a few frames on, and then the process uses no more CPU.
        _wait_until_blocked_in_a_pipe_write(proc.pid)
        _wait_until_idle(proc.pid)
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(held)
    assert took < 6, err
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert f"{fifo}: its reader took no data" in err
    assert 0 < probe(out)["frames"] < 600 and leftovers(tmp_path) == []


def test_a_tcp_peer_that_stops_reading(long_clip):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    held = []
    threading.Thread(target=lambda: held.append(server.accept()), daemon=True).start()
    port = server.getsockname()[1]
    try:
        res = cli(long_clip, "-o", f"tcp://127.0.0.1:{port}", "--format", "nut", "--stall-timeout", "1", "-q",
                  timeout=60)
    finally:
        server.close()
    assert res.returncode == 1 and "took no data for 1 s" in one_error(res.stderr)


# --- 7. every catchable signal, and a batch's workers ----------------------------------------------

# SIGSTKFLT, SIGTRAP and the real-time signals killed the run and left an unplayable partial file.
@pytest.mark.parametrize("sig", ["SIGHUP", "SIGQUIT", "SIGUSR1", "SIGALRM", "SIGTERM", "SIGSTKFLT", "SIGTRAP",
                                 "SIGRTMIN+2"])
def test_every_stop_signal_keeps_a_playable_file(tmp_path, batch_clip, sig):
    if not hasattr(signal, sig.partition("+")[0]):
        pytest.skip(f"{sig} is not on this platform")
    # The 40 s clip: the muxer writes its first 256 KB at once, 85 % into the 20 s one (under 2 s
    # of work now), so a signal sent when the partial file has grown could land after the end.
    out = tmp_path / "out.mp4"
    proc = start(batch_clip, "-o", out, "-q")
    wait_for_partial(tmp_path, "out")
    proc.send_signal(signal_number(sig))
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    line = [ln for ln in err.splitlines() if ln.strip()]
    assert len(line) == 1 and f"stopped by {sig}" in line[0] and "Traceback" not in err
    n = int(line[0].split("holds the ")[1].split()[0])
    assert 0 < n < 1200 and probe(out)["frames"] == n
    assert leftovers(tmp_path) == []


@pytest.mark.skipif(not hasattr(signal, "SIGRTMIN"), reason="no real-time signals here")
def test_a_real_time_signal_while_finalising_is_noted_by_name():
    """During finalising a signal is only noted; a real-time one raised ValueError there (the enum
    names only SIGRTMIN and SIGRTMAX), which could have discarded the finished video."""
    from stabcli.signals import deferred_signals

    noted = []
    with deferred_signals(noted.append):
        os.kill(os.getpid(), signal.SIGRTMIN + 2)
        time.sleep(0.05)  # the handler runs in the main thread, between bytecodes
    assert noted == ["SIGRTMIN+2"] and signal_number(noted[0]) == signal.SIGRTMIN + 2


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        kids.append(int(entry))
            except (OSError, IndexError, ValueError):
                pass
    return kids


def _alive(pids) -> list[int]:
    alive = []
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                    alive.append(p)
        except OSError:
            pass
    return alive


def _start_batch_of_three(tmp_path, clip) -> tuple:
    """(output folder, process, its stderr watched) of a 2-worker batch over x, y and z (z queued), in
    its own session."""
    src = tmp_path / "in"
    src.mkdir()
    for name in ("x.mp4", "y.mp4", "z.mp4"):
        os.link(clip, src / name)
    out = tmp_path / "out"
    proc = start(src, "-o", f"{out}/", "--jobs", "2", start_new_session=True)  # bars: the clock to stop by
    return out, proc, StderrWatch(proc)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PR_SET_PDEATHSIG are Linux")
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP", "SIGKILL"])
def test_a_stopped_batch_leaves_no_worker_behind(tmp_path, batch_clip, sig):
    out, proc, watch = _start_batch_of_three(tmp_path, batch_clip)
    assert watch.frames_done("x.mp4"), watch.finish()
    workers = _children(proc.pid)
    assert workers
    proc.send_signal(getattr(signal, sig))  # the batch process alone, not its group
    watch.finish()
    if sig != "SIGKILL":
        assert proc.returncode == 130
    deadline = time.time() + 30
    while _alive(workers) and time.time() < deadline:
        time.sleep(0.1)
    assert _alive(workers) == []
    assert leftovers(out) == []
    assert not (out / "z_stab.mp4").exists()  # never started
    assert 0 < probe(out / "x_stab.mp4")["frames"] < 1200


def _pool_workers(pid: int) -> list[int]:
    """The batch's pool workers among its children (not multiprocessing's resource tracker)."""
    def cmdline(p):
        try:
            with open(f"/proc/{p}/cmdline", "rb") as f:
                return f.read()
        except OSError:
            return b""
    return [p for p in _children(pid) if b"spawn_main" in cmdline(p)]


def _appears(folder, prefix: str, seconds: float) -> bool:
    """Does a file named ``prefix...`` show up in ``folder`` within ``seconds``?"""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if any(n.startswith(prefix) for n in os.listdir(folder)):
            return True
        time.sleep(0.02)
    return False


def _row(err: str, tmp_path, name: str) -> str:
    """The summary line of in/NAME.mp4 in a batch's stderr."""
    rows = [ln for ln in err.splitlines() if ln.startswith(f"{tmp_path}/in/{name}.mp4 ")]
    assert len(rows) == 1, err
    return rows[0]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PR_SET_PDEATHSIG are Linux")
def test_a_worker_sent_sigterm_finishes_its_file_and_takes_no_other(tmp_path, run_out_clip):
    """SIGKILL ends a process thread by thread, and PR_SET_PDEATHSIG's SIGTERM reaches a worker when the
    *thread* that spawned it ends: the batch process, its other threads still exiting, is then its parent
    yet. A worker that finalised its file on that SIGTERM took the queued z, and the kill's end cut z
    (the flaky SIGKILL case above). Here the two moments are pulled apart: SIGTERM to both workers while
    the batch lives. Each finalises its file and ends without taking z; the batch, alive, gives z to a
    new worker (a batch really dying starts none), and says the two files were stopped (exit 1)."""
    out, proc, watch = _start_batch_of_three(tmp_path, run_out_clip)
    try:
        assert watch.frames_done("x.mp4") and watch.frames_done("y.mp4"), watch.finish()
        workers = _pool_workers(proc.pid)
        assert len(workers) == 2
        for pid in workers:  # what the kernel sends as the batch's main thread ends
            os.kill(pid, signal.SIGTERM)
        err = watch.finish(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert _alive(workers) == [] and leftovers(out) == []
    for name in ("x", "y"):
        assert "interrupted" in _row(err, tmp_path, name), err
        assert 0 < probe(out / f"{name}_stab.mp4")["frames"] < 300
    assert probe(out / "z_stab.mp4")["frames"] == 300


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc is Linux")
def test_a_worker_killed_mid_file_costs_that_file_alone(tmp_path, run_out_clip):
    """The kernel's OOM killer sends SIGKILL to one worker: concurrent.futures' pool broke and failed every
    file of the batch, the one beside it (finished and written, yet reported failed) and the queued one."""
    out, proc, watch = _start_batch_of_three(tmp_path, run_out_clip)
    try:
        assert watch.frames_done("x.mp4"), watch.finish()
        victim = next(p for p in _pool_workers(proc.pid) if any(
            n.startswith(f".x_stab.partial.{p}.") for n in os.listdir(out)))
        os.kill(victim, signal.SIGKILL)
        err = watch.finish(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert "FAILED" in _row(err, tmp_path, "x") and "killed by SIGKILL" in _row(err, tmp_path, "x"), err
    assert [probe(out / f"{n}_stab.mp4")["frames"] for n in "yz"] == [300, 300]
    assert leftovers(out) == []  # an MP4 cut by a kill has no index: removed, not left hidden
    assert not (out / "x_stab.mp4").exists()


def test_a_second_stop_ends_a_batch_whose_file_never_looks_at_the_flag(tmp_path, clip):
    """A file blocked opening a FIFO nobody writes never polls the stop flag: the stopped batch waited
    for it for ever, and every later Ctrl-C was only noted. A second signal ends it (as the grace would)."""
    src = tmp_path / "in"
    src.mkdir()
    os.link(clip, src / "a.mp4")
    os.mkfifo(src / "b.mp4")
    out = tmp_path / "out"
    proc = start(src / "a.mp4", src / "b.mp4", "-o", f"{out}/", "--jobs", "2", start_new_session=True)
    with StderrWatch(proc) as watch:
        deadline = time.monotonic() + 60
        while not (out / "a_stab.mp4").exists():  # a is done; b waits for a writer
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        err = watch.finish(timeout=20)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert probe(out / "a_stab.mp4")["frames"] == 60 and leftovers(out) == []


def test_what_a_killed_worker_leaves_is_kept_if_it_plays(tmp_path, batch_clip):
    """A Matroska file cut by SIGKILL plays as far as it got: put in place, never over a file."""
    from stabcli.batch.local import _salvage
    from stabcli.batch.plan import Job
    from stabcli.io.target import partial_name

    whole = tmp_path / "whole.mkv"
    with av.open(str(batch_clip)) as src, av.open(str(whole), "w") as dst:
        v = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = v
                dst.mux(packet)
    cut = whole.read_bytes()[: whole.stat().st_size // 2]
    job = Job(0, str(batch_clip), str(tmp_path / "x_stab.mkv"), "x.mkv", transforms=str(tmp_path / "x.csv"))
    pid = 4_000_000  # no such process
    for path, data in ((job.output, cut), (job.transforms, b"frame,dx\n0,0.1\n")):
        with open(partial_name(path, pid), "wb") as f:
            f.write(data)
    tail = _salvage(job, pid)
    n = probe(tmp_path / "x_stab.mkv")["frames"]
    assert 0 < n < 1200 and tail == f"; {n} frames kept"
    assert leftovers(tmp_path) == [] and not (tmp_path / "x.csv").exists()
    # An MP4 cut so has no index and is removed; a file already at the name is never replaced.
    mp4 = Job(1, str(batch_clip), str(tmp_path / "y_stab.mp4"), "y.mp4")
    with open(partial_name(mp4.output, pid), "wb") as f:
        f.write(pathlib.Path(batch_clip).read_bytes()[:100_000])
    assert _salvage(mp4, pid) == "" and leftovers(tmp_path) == [] and not (tmp_path / "y_stab.mp4").exists()
    with open(partial_name(job.output, pid), "wb") as f:
        f.write(cut)
    before = sha(tmp_path / "x_stab.mkv")
    assert "frames kept in" in _salvage(job, pid) and sha(tmp_path / "x_stab.mkv") == before


# --- 8. stopped early: before the first frame, or during pass 1 ----------------------------------

def _loading_ffmpeg(pid: int) -> bool:
    """The process has got past the interpreter's own start-up into stabcli's imports."""
    try:
        with open(f"/proc/{pid}/maps") as f:
            maps = f.read()
        return "libavformat" in maps or "cv2" in maps
    except OSError:
        return False


def test_a_stop_inside_a_c_extension_import_is_one_line(monkeypatch, capsys):
    """A signal while a compiled module initialises comes out as that module's ImportError
    (pybind11: "initialization failed"), the stop as its cause: still an interrupt, 130."""
    import types

    from stabcli import entry
    from stabcli.signals import Stopped

    def main(**_):
        try:
            raise Stopped(signal.SIGINT)
        except Stopped as e:
            raise ImportError("initialization failed") from e

    monkeypatch.setattr(entry, "_prepare", lambda: None)  # no real handlers in the test process

    def cli_module(fn):
        command = types.SimpleNamespace(main=fn)
        monkeypatch.setitem(sys.modules, "stabcli._fake_cli", types.SimpleNamespace(main=command))

    cli_module(main)
    assert entry._run("stabilize", "_fake_cli") == 130
    assert capsys.readouterr().err == "stabilize: error: interrupted\n"

    def broken(**_):
        raise ImportError("a real import error")

    cli_module(broken)
    with pytest.raises(ImportError):  # not a stop: not passed off as one
        entry._run("stabilize", "_fake_cli")
    # A run's own failure line (a job of a batch, a run cut short) says the same.
    from stabcli.errors import failure_line, is_internal

    try:
        main()
    except ImportError as e:
        assert failure_line(e) == ("interrupted", 130) and not is_internal(e)


def test_a_stop_before_the_first_frame_leaves_nothing_and_is_an_interrupt(tmp_path, clip):
    """A signal inside the frame loop before any frame was written: the run ends as one stopped
    before it began (KeyboardInterrupt with the signal's name: "interrupted; nothing written", 130),
    not as "no frame could be stabilized"; a requested stop returns an interrupted, empty result."""
    from stabcli.job import stabilize_file
    from stabcli.signals import Stopped

    out = tmp_path / "out.mp4"

    def signal_now():
        raise Stopped(signal.SIGTERM)

    with pytest.raises(KeyboardInterrupt) as stopped:
        stabilize_file(str(clip), str(out), should_stop=signal_now)
    assert stopped.value.signame == "SIGTERM" and not out.exists() and leftovers(tmp_path) == []
    r = stabilize_file(str(clip), str(out), should_stop=lambda: True)
    assert r.interrupted and r.signal is None and r.frames_out == 0
    assert not out.exists() and leftovers(tmp_path) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/PID/maps")
@pytest.mark.parametrize("delay", [0.0, 0.1, 0.3])
def test_ctrl_c_at_start_up_is_one_line(tmp_path, clip, delay):
    proc = start(clip, "-o", tmp_path / "out.mp4")
    deadline = time.time() + 30
    while not _loading_ffmpeg(proc.pid) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.002)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    if proc.returncode == 0:  # finished before the signal came: nothing to check
        return
    assert proc.returncode == 130 and "Traceback" not in err, err
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    # Before the first frame: "error: interrupted; nothing written"; later, what the output holds.
    assert last.startswith(("stabilize: error: interrupted", "stabilize: interrupted: ")), err
    assert leftovers(tmp_path) == []


def test_sigterm_during_the_first_pass_says_so(tmp_path, long_clip):
    proc = start(long_clip, "-o", tmp_path / "out.mp4", "--smoother", "l1")
    seen, deadline = "", time.time() + 60
    while "pass 1/2" not in seen and time.time() < deadline:  # the first pass has begun (its bar)
        ch = proc.stderr.read(1)
        if not ch:
            break
        seen += ch
    proc.send_signal(signal.SIGTERM)
    err = seen + proc.communicate(timeout=30)[1]
    assert proc.returncode == 130, err
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert lines == ["stabilize: error: stopped by SIGTERM; nothing written"], err
    assert os.listdir(tmp_path) == []


def test_target_single_is_the_library_default():
    t = Target.single(os.devnull, "--transforms")
    assert t.in_place and t.write_path == os.devnull
