"""Stabilize one input into one output: the library call behind the CLI.

Output safety for files: frames go to a hidden ``.NAME.partial.EXT`` beside
the target. On success, and on an interrupt (Ctrl-C, SIGTERM, end of
input), the container is finalised and renamed onto the target, so the
target is always either absent, the previous file, or a complete playable
video. On a real failure (encoder error, disk full) the partial file is
removed and the target is left as it was. Stdout and network outputs are
written directly; a reader that goes away (closed pipe) ends the run quietly.
"""

from __future__ import annotations

import errno
import os
import signal
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import av

from .config import StabilizerConfig
from .errors import StabError
from .io.reader import ThreadedReader
from .io.sinks import SinkOptions, open_sink, partial_path
from .io.sources import SourceOptions, is_url, open_source
from .latency import LatencyStats
from .pipeline import Stabilizer
from .trace import FrameRecord, RunStats


@dataclass
class RunResult:
    frames_in: int = 0
    frames_out: int = 0
    seconds: float = 0.0
    stats: RunStats = field(default_factory=RunStats)
    latency: LatencyStats = field(default_factory=LatencyStats)
    decode_errors: int = 0
    dropped: int = 0  # live frames skipped because processing fell behind
    interrupted: bool = False
    downstream_closed: bool = False
    dropped_streams: list[str] = field(default_factory=list)
    output: str = ""

    @property
    def fps(self) -> float:
        return self.frames_out / self.seconds if self.seconds > 0 else 0.0


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.exists(b) and os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def is_file_target(output: str) -> bool:
    return output != "-" and not is_url(output)


def check_paths(input_spec: str, output: str, overwrite: bool) -> None:
    """Refuse to clobber the input or an existing output (without ``overwrite``)."""
    if not is_file_target(output):
        return
    if os.path.exists(input_spec) and _same_file(input_spec, output):
        raise StabError(f"{output}: output is the input file; choose another name")
    if os.path.isdir(output):
        raise StabError(f"{output}: is a directory; give an output file name")
    if os.path.exists(output) and not overwrite:
        raise StabError(f"{output}: already exists (use -y to overwrite)")
    parent = os.path.dirname(os.path.abspath(output))
    if not os.path.isdir(parent):
        raise StabError(f"{parent}: output folder does not exist")
    if not os.access(parent, os.W_OK):
        raise StabError(f"{parent}: output folder is not writable")


class _Terminate(Exception):
    pass


def _is_broken_pipe(e: BaseException) -> bool:
    if isinstance(e, BrokenPipeError):
        return True
    return isinstance(e, (OSError, av.error.FFmpegError)) and getattr(e, "errno", None) in (errno.EPIPE,
                                                                                          errno.ECONNRESET)


def stabilize_file(input_spec: str, output: str, config: StabilizerConfig | None = None,
                   sink_opts: SinkOptions | None = None, overwrite: bool = False,
                   on_frame: Callable[[FrameRecord], None] | None = None,
                   progress: Callable[[int], None] | None = None,
                   on_start: Callable[[object], None] | None = None,
                   max_frames: int | None = None, taps: list | None = None,
                   source_opts: SourceOptions | None = None, live: bool | None = None,
                   realtime: bool = False) -> RunResult:
    """Stabilize ``input_spec`` into ``output``.

    Parameters
    ----------
    input_spec : a file, ``-`` (stdin), a camera (``0``, ``/dev/video0``) or an URL.
    output : a file, ``-`` (stdout) or an URL.
    live : zero look-ahead, low-latency encoding, stale frames dropped; ``None``
        decides from the input (cameras, URLs and stdin are live).
    realtime : pace a file at its own frame rate (rehearse a live feed); implies live.
    progress : called with the number of frames written after each one.
    on_start : called with the source's :class:`~stabcli.io.StreamInfo` once open.
    max_frames : stop after that many input frames (a preview).
    taps : objects with ``start(info)``, ``frame(record, source, output)`` and
        ``close()`` (dumps, plots, overlay videos); each sees every output frame.
    """
    sink_opts = sink_opts or SinkOptions()
    source_opts = source_opts or SourceOptions(copy_audio=sink_opts.copy_audio)
    check_paths(input_spec, output, overwrite)
    src = open_source(input_spec, source_opts)
    info = src.info
    live = bool(info.live or realtime) if live is None else (live or realtime)
    taps = list(taps or [])

    def on_output(rec, source, out):
        for tap in taps:
            tap.frame(rec, source, out)

    stab = Stabilizer(config, fps=info.fps, on_frame=on_frame,
                      record_tracks=any(getattr(t, "needs_tracks", False) for t in taps),
                      on_output=on_output if taps else None)
    if live and stab.lag_frames:
        src.close()
        raise StabError(f"live input needs a causal smoother (kalman or none); "
                        f"{stab.config.smoothing.method} looks {stab.lag_frames} frames ahead")
    if live:
        from dataclasses import replace

        sink_opts = replace(sink_opts, live=True)
    if on_start:
        on_start(info)
    file_out = is_file_target(output)
    target = partial_path(output) if file_out else output
    result = RunResult(output=output)
    lat = result.latency
    t0 = time.perf_counter()
    sink = None
    reader = None
    old_term = None
    try:
        sink = open_sink(target, info, sink_opts)
        result.dropped_streams = list(sink.dropped_streams)
        for tap in taps:
            tap.start(info)
        result.stats = stab.stats
        pending: deque = deque()  # (pts, read_at) of frames inside the stabilizer

        def emit(images):
            for img in images:
                pts, read_at = pending.popleft()
                lat.to_encoder.add((time.perf_counter() - read_at) * 1e3)
                sink.write(img, pts)
                lat.to_written.add((time.perf_counter() - read_at) * 1e3)
                result.frames_out += 1
                if progress:
                    progress(result.frames_out)

        def on_term(signum, frame):
            raise _Terminate()

        try:
            old_term = signal.signal(signal.SIGTERM, on_term)
        except ValueError:  # not the main thread: the caller handles signals
            old_term = None
        reader = ThreadedReader(src, live=live, realtime=realtime, max_frames=max_frames).start()
        try:
            for item in reader:
                if item.packet is not None:
                    sink.copy_packet(item.packet)
                    continue
                fr = item.frame
                result.frames_in += 1
                pending.append((fr.pts, item.read_at))
                t = fr.time_s if fr.time_s == fr.time_s else None  # NaN -> use fps
                w0 = time.perf_counter()
                outs = stab.push(fr.image, t)
                lat.work.add((time.perf_counter() - w0) * 1e3)
                emit(outs)
            emit(stab.flush())
        except (KeyboardInterrupt, _Terminate):
            result.interrupted = True
            emit(stab.flush())
        except BaseException as e:
            if not _is_broken_pipe(e):
                raise
            result.downstream_closed = True
        result.dropped = lat.dropped = reader.dropped
        result.decode_errors = src.decode_errors
        try:
            sink.close()
        except BaseException as e:
            if not _is_broken_pipe(e):
                raise
            result.downstream_closed = True
        for tap in taps:
            tap.close()
    except BaseException:
        if sink is not None:
            try:
                sink.close()
            except BaseException:
                pass
        if file_out and os.path.exists(target):
            os.remove(target)
        raise
    finally:
        if reader is not None:
            reader.stop()
        src.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    result.seconds = lat.seconds = time.perf_counter() - t0
    lat.frames = result.frames_out
    if file_out:
        if result.frames_out == 0:
            os.remove(target)
            raise StabError(f"{input_spec}: no frame could be stabilized")
        os.replace(target, output)
    return result
