"""Shared fixtures: synthetic clips with known motion, and the real clips beside the repo."""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import os
import pathlib
import re
import threading

import av
import numpy as np
import pytest

from stabcli.synth import shaky_clip, write_clip

REPO = pathlib.Path(__file__).resolve().parent.parent
SHARED_VIDEOS = REPO.parent / "shared" / "videos"
FPS = 30.0
SIZE = (320, 180)


@contextlib.contextmanager
def _turn(folder: pathlib.Path, alone: bool):
    """A test's turn on the machine: shared with the other workers' tests, or ``alone``.

    A readers-writer lock on two files (flock). A test that must run alone first
    takes the gate, so no other test starts while it waits for the running ones
    to end; every other test passes through the gate and shares the lock.
    """
    with open(folder / "realtime.gate", "a") as gate, open(folder / "realtime.lock", "a") as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        finally:
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Under pytest-xdist a test marked ``realtime`` runs while no other test does.

    Such a test keeps pace with the clock (a --realtime run, a UDP stream) and
    bounds what a busy machine may cost it (frames dropped as stale, late
    wake-ups); those bounds were set with the whole machine to itself, as in a
    serial run, and another worker's x264 or fuzz runs would eat into them.
    The lock spans setup and teardown, so a module fixture being made on
    another worker counts as a running test. A serial run (-n 0) takes no lock.
    """
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        yield
        return
    # The run's own temporary root, shared by its workers (each has basetemp ROOT/popen-gwN).
    folder = item.config._tmp_path_factory.getbasetemp().parent
    with _turn(folder, alone=item.get_closest_marker("realtime") is not None):
        yield


@pytest.fixture(scope="session")
def handheld():
    """3 s of hand-held-like shake (3 px, 0.4 deg RMS) at 320x180: (frames, truth).

    3 px at 320 px wide is 6 px at 640: a firm hand-held wobble that the default
    10 % crop can absorb (its budget here is 16 x 9 px).
    """
    return shaky_clip(90, SIZE, FPS, shake_px=3.0, shake_deg=0.4, seed=3)


@pytest.fixture(scope="session")
def tripod():
    """3 s from a camera on a tripod: sensor noise only."""
    return shaky_clip(90, SIZE, FPS, shake_px=0.0, shake_deg=0.0, seed=4)


@pytest.fixture(scope="session")
def clip_with_audio(tmp_path_factory, handheld):
    """The hand-held clip as an H.264 + AAC MP4 file."""
    path = tmp_path_factory.mktemp("clips") / "shaky.mp4"
    write_clip(str(path), handheld[0], FPS, audio=True)
    return path


def read_frames(path, max_frames: int | None = None) -> list[np.ndarray]:
    """The decoded frames of ``path`` (BGR), the first ``max_frames`` only when given (the rest is not decoded)."""
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="bgr24") for f in itertools.islice(c.decode(video=0), max_frames)]


def probe(path) -> dict:
    """What a user checks with ffprobe: streams, frame count, rate, duration."""
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        n = sum(1 for _ in c.decode(video=0))
        return {
            "frames": n,
            "fps": float(v.average_rate),
            "width": v.codec_context.width,
            "height": v.codec_context.height,
            "duration_s": c.duration / 1e6 if c.duration else None,
            "audio": [s.codec_context.name for s in c.streams.audio],
        }


def shared_clips() -> list[pathlib.Path]:
    if not SHARED_VIDEOS.is_dir():
        return []
    return sorted(p for p in SHARED_VIDEOS.iterdir() if p.suffix.lower() in (".mp4", ".mkv", ".avi", ".mov"))


def cut_clip(src, dst, max_frames: int) -> int:
    """Re-encode the first ``max_frames`` frames of ``src`` to ``dst`` (H.264, no audio)."""
    frames = []
    with av.open(str(src)) as c:
        fps = float(c.streams.video[0].average_rate or 25)
        for f in c.decode(video=0):
            frames.append(f.to_ndarray(format="bgr24"))
            if len(frames) >= max_frames:
                break
    return write_clip(str(dst), frames, fps, crf=18), fps


def stop_reading(fifo) -> int:
    """Open ``fifo`` as a reader that never reads, its buffer filled: a writer's next write blocks. The
    reader's descriptor (close it to end the stall)."""
    r = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    w = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
    try:
        while True:
            os.write(w, b"\0" * 4096)
    except BlockingIOError:
        pass
    os.close(w)
    return r


def default_sigint() -> None:
    """``preexec_fn`` for a child that must see Ctrl-C: a job started in the
    background (``cmd &``, nohup, some CI runners) inherits SIGINT ignored, and
    Python then never turns it into KeyboardInterrupt."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


class StderrWatch:
    """A child's stderr, read on a thread as it comes, so a test acts on what the run has printed.

    A progress bar's count is the clock to stop a run by: the muxer writes a file in 256 KiB
    blocks, and on a loaded machine a batch's second file had finished (its queued third one
    started) before the first block of the file beside it landed.
    """

    def __init__(self, proc):
        self.proc = proc
        self._chunks: list[str] = []
        self._ended = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        fd = self.proc.stderr.fileno()
        for chunk in iter(lambda: os.read(fd, 65536), b""):
            with self._cond:
                self._chunks.append(chunk.decode(errors="replace"))
                self._cond.notify_all()
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def wait_for(self, pattern: str, timeout: float = 60.0) -> bool:
        """Has ``pattern`` shown up within ``timeout`` s (False if the run ended first)?"""
        def seen():
            return re.search(pattern, "".join(self._chunks)) is not None
        with self._cond:
            self._cond.wait_for(lambda: seen() or self._ended, timeout)
            return seen()

    def frames_done(self, name: str, timeout: float = 60.0) -> bool:
        """Has the bar of file ``name`` counted a frame (the run is inside its frame loop)?"""
        # "x.mp4:  3%|# | 27/900 [...]", or "x.mkv: 27frame [...]" when the length is unknown
        return self.wait_for(rf"{re.escape(name)}:( |[^\n]*?\| *)[1-9]\d*(/\d+|frame)", timeout)

    def __enter__(self) -> StderrWatch:
        return self

    def __exit__(self, *exc) -> None:
        """A run a failed assertion left going is killed, never left to the next test."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def finish(self, timeout: float = 60.0) -> str:
        """Wait for the run's end; all it printed."""
        self.proc.wait(timeout=timeout)
        self._thread.join(timeout)
        with self._cond:
            return "".join(self._chunks)


def needs_env(var: str):
    return pytest.mark.skipif(not os.environ.get(var), reason=f"set {var}=1 to run")
