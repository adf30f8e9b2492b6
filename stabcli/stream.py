"""The frame loop: items from a reader -> stabilizer -> writer, with the rules for stopping.

A frame travels one way: the reader's item (picture, pts, read time) goes
into ``push_tagged`` with its pts and read time as the tag, and comes out as
an :class:`~stabcli.frames.Output` carrying that tag to the writer. Nothing
here opens a file, chooses a mode or knows a codec (that is
:mod:`stabcli.job`); so the loop runs as well over an array of pictures into
a sink that throws them away (the tests do), as over a camera into a muxer.

Stopping: an interrupt (Ctrl-C or any catchable stop signal, turned into
``KeyboardInterrupt`` by :mod:`stabcli.signals`), ``should_stop`` saying
yes (no exception involved), the video's reader leaving (:class:`DownstreamClosed`) and an output
that takes no data (:class:`~stabcli.io.writer.OutputStalled`) all end the
loop with what was written kept; an interrupt still flushes the frames a
look-ahead smoother holds, with further signals deferred meanwhile.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from dataclasses import dataclass, field

import av

from .errors import StabError
from .frames import PlanMismatch
from .io.damage import TimeSpan
from .io.target import write_reason, written_in_place
from .io.writer import OutputStalled
from .latency import LatencyStats
from .signals import deferred_signals


class DownstreamClosed(Exception):
    """The video's reader went away (a closed pipe or connection): the run ends quietly."""


def _is_broken_pipe(e: BaseException) -> bool:
    if isinstance(e, BrokenPipeError):
        return True
    return isinstance(e, (OSError, av.error.FFmpegError)) and getattr(e, "errno", None) in (errno.EPIPE,
                                                                                          errno.ECONNRESET)


@contextmanager
def writing(output: str):
    """Turn a failed encode or write into one StabError that names the output, not its temporary file.

    A closed pipe becomes :class:`DownstreamClosed`: only the video's own
    writes can say its reader left (a failing progress line on stderr cannot).
    """
    try:
        yield
    except (OSError, av.error.FFmpegError) as e:
        if _is_broken_pipe(e):
            raise DownstreamClosed() from e
        where = "stdout" if output == "-" else output
        kept = f"; {output} left as it was" if not written_in_place(output) else ""
        raise StabError(f"{where}: write failed ({write_reason(e)}){kept}") from e


@dataclass
class StreamEnd:
    """How the loop ended and what went through it."""

    frames_in: int = 0
    frames_out: int = 0  # handed to the writer
    span: TimeSpan = field(default_factory=TimeSpan)
    #: a stop signal ended it: its name (SIGINT for Ctrl-C)
    signal: str | None = None
    #: ``should_stop`` said yes (a batch being cancelled, a program's own stop)
    stop_requested: bool = False
    downstream_closed: bool = False
    stalled: bool = False
    #: pass 2 met a frame pass 1 did not see there: the output stops before it
    plan_mismatch: bool = False
    #: ... and that frame was past the last the plan (or motion file) has: the motion ran out
    plan_ran_out: bool = False

    @property
    def interrupted(self) -> bool:
        """Stopped before the input's end, by a signal or on request (what was written is kept)."""
        return self.signal is not None or self.stop_requested


class NullWriter:
    """A writer that keeps nothing, only counts: the loop measured or tested without a container."""

    def __init__(self):
        self.frames = 0
        self.packets = 0

    def write(self, image, pts, read_at) -> None:
        self.frames += 1

    def copy_packet(self, packet) -> None:
        self.packets += 1


def run_stream(items: Iterable, stab, writer, output: str = "the output", latency: LatencyStats | None = None,
               progress: Callable[[int], None] | None = None, should_stop: Callable[[], bool] | None = None,
               on_stop: Callable[[str], None] | None = None) -> StreamEnd:
    """Run every item of ``items`` through ``stab`` into ``writer``.

    Parameters
    ----------
    items : :class:`~stabcli.io.reader.Item` objects (``frame`` or ``packet``, ``read_at``).
    stab : a :class:`~stabcli.pipeline.Stabilizer` or :class:`~stabcli.offline.PlannedStabilizer`.
    writer : ``write(image, pts, read_at)`` and ``copy_packet(packet)``
        (:class:`~stabcli.io.writer.ThreadedWriter`, :class:`NullWriter`).
    output : the output's name, for the messages of a failed write.
    latency : per-frame work and read-to-encoder times are added to it.
    progress : called with the number of frames written after each one.
    should_stop : polled once per frame; yes ends the loop as Ctrl-C does (the
        frames a look-ahead holds are flushed), with no signal involved.
    on_stop : called as soon as a stop is noticed (so the writer can hurry),
        with the signal's name, or None for a requested stop; and again for
        signals deferred during the flush.
    """
    end = StreamEnd()
    lat = latency or LatencyStats()

    def stopped(name: str | None) -> None:
        if name is None:
            end.stop_requested = True
        else:
            end.signal = end.signal or name
        if on_stop is not None:
            on_stop(name)

    def emit(outputs) -> None:
        for o in outputs:
            pts, read_at = o.tag
            lat.to_encoder.add((time.perf_counter() - read_at) * 1e3)
            with writing(output):
                writer.write(o.image, pts, read_at)
            end.frames_out += 1
            if progress:
                progress(end.frames_out)

    try:
        try:
            for item in items:
                if item.packet is not None:
                    with writing(output):
                        writer.copy_packet(item.packet)
                    continue
                fr = item.frame
                if should_stop is not None and should_stop():
                    stopped(None)
                    break
                end.frames_in += 1  # counted before the work: an interrupt inside it still read the frame
                w0 = time.perf_counter()
                try:
                    outs = stab.push_tagged(fr.image, fr.time_s, fr.luma, (fr.pts, item.read_at))
                except PlanMismatch as e:
                    end.frames_in -= 1
                    end.plan_mismatch, end.plan_ran_out = True, e.ran_out
                    break
                lat.work.add((time.perf_counter() - w0) * 1e3)
                end.span.add(fr.time_s)
                emit(outs)
            if end.stop_requested:
                with deferred_signals(stopped):
                    emit(stab.flush_tagged())
            else:
                emit(stab.flush_tagged())
        except KeyboardInterrupt as e:
            stopped(getattr(e, "signame", "SIGINT"))
            with deferred_signals(stopped):
                emit(stab.flush_tagged())
    except DownstreamClosed:
        end.downstream_closed = True
    except OutputStalled:
        end.stalled = True
    return end
