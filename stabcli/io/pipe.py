"""The FIFO of a tap, written under the video's stall rule.

``-o FIFO`` goes through :class:`~stabcli.io.writer.ThreadedWriter`, which never
waits longer than the stall timeout on a reader that stopped reading. The taps
(``--transforms``, ``--stats-json``, ``--compare``, ``--show-tracks``, the
``--plot`` figures) write theirs through a file object on the run's own
thread, and a plain one blocked the run for ever. :func:`open_guarded` gives
them the same writer: their bytes are written on its worker thread, and a
write the reader has not taken within the limit fails as an :class:`OSError`
(``ETIMEDOUT``) saying so. Every tap already takes a failed write as its own
failure: it is dropped and named, the video goes on and is kept, and the run
ends with that line (exit 1), as for a full disk under ``--transforms``.

The pipe is then given up: later writes fail at once, and its worker closes the
descriptor once the blocked write returns (the reader read, or went away),
never the run's thread under it. After a stop signal the limit drops to
:data:`~stabcli.io.writer.INTERRUPT_PATIENCE_S`, as the video's does
(:func:`hurry_pipes`).
"""

from __future__ import annotations

import errno
import io
import os
import threading
import weakref

from .writer import OutputStalled, ThreadedWriter

#: Pipes open now, hurried together when the run is told to stop.
_OPEN: weakref.WeakSet = weakref.WeakSet()


class _FdSink:
    """The sink :class:`ThreadedWriter` calls on its worker: every byte of each write to ``fd``, then a close."""

    def __init__(self, fd: int):
        self._fd: int | None = fd
        self._lock = threading.Lock()
        #: the pipe was given up while a write was blocked: whatever that write ends in, the worker closes
        self.given_up = False

    def write(self, data: bytes, pts=None) -> None:
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self._fd, view):]
        except BaseException:
            if self.given_up:  # no close is queued behind a failed call: the descriptor is closed here
                self.close()
            raise

    def close(self) -> None:
        with self._lock:  # the worker, or the caller once the worker is gone
            fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)


class GuardedPipe(io.RawIOBase):
    """A write-only raw file on the FIFO ``fd`` (owned from here) whose writes wait at most ``stall_timeout_s``.

    Parameters
    ----------
    fd : the FIFO's write end, opened once its reader was there.
    stall_timeout_s : seconds the reader may take no data before a write or the close fails; None: for ever.
    """

    def __init__(self, fd: int, stall_timeout_s: float | None):
        super().__init__()
        self._sink = _FdSink(fd)
        self._writer = ThreadedWriter(self._sink, max_queued=4, stall_timeout_s=stall_timeout_s)
        self._stalled: str | None = None  # the reason, once given up
        self._broken: OSError | None = None  # the worker's failed write (EPIPE: the reader left)
        _OPEN.add(self)

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        if self._stalled:
            raise OSError(errno.ETIMEDOUT, self._stalled)
        if self._broken is not None:  # the worker has ended: nothing queued now would ever be written
            raise OSError(self._broken.errno, self._broken.strerror)
        data = bytes(b)  # a copy: the caller reuses its buffer (BufferedWriter, PyAV) once this returns
        if data:
            try:
                self._writer.write(data, None)
            except OutputStalled as e:
                raise self._give_up(e) from None
            except OSError as e:
                self._broken = e
                raise
        return len(data)

    def close(self) -> None:
        """Hand the last bytes over and close, at most the limit; after a stall, at once."""
        if self.closed:
            return
        try:
            if not self._stalled:
                try:
                    self._writer.close()  # the worker writes what is queued, then closes the descriptor
                except OutputStalled as e:
                    raise self._give_up(e) from None
        finally:
            if not self._writer.running:
                self._sink.close()  # the worker failed (EPIPE: the reader left) before its close
            _OPEN.discard(self)
            super().close()

    def hurry(self) -> None:
        self._writer.hurry()

    def _give_up(self, e: OutputStalled) -> OSError:
        self._stalled = f"its reader took no data for {e.seconds:g} s; --stall-timeout sets the limit"
        self._sink.given_up = True
        self._writer.abandon()
        return OSError(errno.ETIMEDOUT, self._stalled)


def open_guarded(fd: int, mode: str, stall_timeout_s: float | None, buffering: int = -1,
                 encoding: str | None = None, newline: str | None = None):
    """A file object on the FIFO ``fd`` as ``open(fd, mode, ...)`` gives, its writes on a :class:`GuardedPipe`."""
    raw = GuardedPipe(fd, stall_timeout_s)
    if buffering == 0:
        return raw
    buffered = io.BufferedWriter(raw)
    if "b" in mode:
        return buffered
    return io.TextIOWrapper(buffered, encoding=encoding, newline=newline)


def hurry_pipes() -> None:
    """The run was told to stop: every tap's pipe waits at most the interrupt patience from now on."""
    for pipe in list(_OPEN):
        pipe.hurry()
