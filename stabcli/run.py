"""Stabilize one input into one output: the library call behind the CLI.

Output safety: frames go to a hidden ``.NAME.partial.EXT`` beside the
target. On success, and on an interrupt (Ctrl-C, SIGTERM, end of input), the
container is finalised and renamed onto the target, so the target is always
either absent, the previous file, or a complete playable video. On a real
failure (encoder error, disk full) the partial file is removed and the
target is left as it was.
"""

from __future__ import annotations

import os
import signal
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from .config import StabilizerConfig
from .errors import StabError
from .io import FileSink, SinkOptions, open_source
from .io.sinks import partial_path
from .pipeline import Stabilizer
from .trace import FrameRecord, RunStats


@dataclass
class RunResult:
    frames_in: int = 0
    frames_out: int = 0
    seconds: float = 0.0
    stats: RunStats = field(default_factory=RunStats)
    decode_errors: int = 0
    interrupted: bool = False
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


def check_paths(input_spec: str, output: str, overwrite: bool) -> None:
    """Refuse to clobber the input or an existing output (without ``overwrite``)."""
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


def stabilize_file(input_spec: str, output: str, config: StabilizerConfig | None = None,
                   sink_opts: SinkOptions | None = None, overwrite: bool = False,
                   on_frame: Callable[[FrameRecord], None] | None = None,
                   progress: Callable[[int], None] | None = None,
                   on_start: Callable[[object], None] | None = None,
                   max_frames: int | None = None, taps: list | None = None) -> RunResult:
    """Stabilize ``input_spec`` (path or URL) into the file ``output``.

    ``progress`` is called with the number of frames written after each one;
    ``on_start`` with the source's :class:`~stabcli.io.StreamInfo` once open;
    ``max_frames`` stops after that many input frames (a preview).
    ``taps`` are objects with ``start(info)``, ``frame(record, source, output)`` and
    ``close()`` (dumps, plots, overlay videos); each sees every output frame.
    """
    sink_opts = sink_opts or SinkOptions()
    check_paths(input_spec, output, overwrite)
    src = open_source(input_spec, copy_audio=sink_opts.copy_audio)
    info = src.info
    if on_start:
        on_start(info)
    tmp = partial_path(output)
    result = RunResult(output=output)
    t0 = time.perf_counter()
    sink = None
    old_term = None
    try:
        sink = FileSink(tmp, info, sink_opts)
        result.dropped_streams = list(sink.dropped_streams)
        src.on_packet = sink.copy_packet
        taps = list(taps or [])
        for tap in taps:
            tap.start(info)

        def on_output(rec, source, out):
            for tap in taps:
                tap.frame(rec, source, out)

        stab = Stabilizer(config, fps=info.fps, on_frame=on_frame,
                          record_tracks=any(getattr(t, "needs_tracks", False) for t in taps),
                          on_output=on_output if taps else None)
        result.stats = stab.stats
        pts_queue: deque = deque()

        def emit(images):
            for img in images:
                sink.write(img, pts_queue.popleft())
                result.frames_out += 1
                if progress:
                    progress(result.frames_out)

        def on_term(signum, frame):
            raise _Terminate()

        try:
            old_term = signal.signal(signal.SIGTERM, on_term)
        except ValueError:  # not the main thread: the caller handles signals
            old_term = None
        try:
            for fr in src:
                if max_frames is not None and result.frames_in >= max_frames:
                    break
                result.frames_in += 1
                pts_queue.append(fr.pts)
                t = fr.time_s if fr.time_s == fr.time_s else None  # NaN -> use fps
                emit(stab.push(fr.image, t))
        except (KeyboardInterrupt, _Terminate):
            result.interrupted = True
        emit(stab.flush())
        result.decode_errors = src.decode_errors
        sink.close()
        for tap in taps:
            tap.close()
    except BaseException:
        if sink is not None:
            try:
                sink.close()
            except Exception:
                pass
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    finally:
        src.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    result.seconds = time.perf_counter() - t0
    if result.frames_out == 0:
        os.remove(tmp)
        raise StabError(f"{input_spec}: no frame could be stabilized")
    os.replace(tmp, output)
    return result
