"""Encode on a thread of its own, so the next frame is stabilized meanwhile.

The BGR -> YUV conversion, the encoder call and the muxing of a frame take
about as long as stabilizing it at 1080p; on a second thread (PyAV and
libswscale release the GIL) they overlap with the work on the next frame.
The queue is short, so memory stays flat and a slow output slows the run
down instead of piling frames up. Every sink call happens on this one
thread, in order, so frames and copied audio packets interleave as given,
and so does the final ``close`` (encoder flush, container trailer).

A receiver that stops reading (a paused ``| ffplay``, a FIFO, a TCP peer)
blocks the worker inside a write the kernel will not complete. The caller
never waits on that without a limit: once one sink call has been blocked for
``stall_timeout_s`` the caller gets :class:`OutputStalled`, and after an
interrupt the limit drops to :data:`INTERRUPT_PATIENCE_S`, so Ctrl-C and
SIGTERM end the run within a second or two. An error on the worker is raised,
as it was, by the caller's next call.
"""

from __future__ import annotations

import threading
import time
from collections import deque

#: Seconds a blocked sink call is waited for once the run has been told to stop.
INTERRUPT_PATIENCE_S = 1.5
#: Default seconds a receiver may take no data before the run gives up on it.
STALL_TIMEOUT_S = 10.0


class OutputStalled(Exception):
    """The output took no data for ``seconds``: its reader stopped reading."""

    def __init__(self, seconds: float):
        super().__init__(f"the output took no data for {seconds:g} s")
        self.seconds = seconds


class ThreadedWriter:
    """Front ``sink`` (``write``, ``copy_packet``, ``close``) with a worker thread.

    Parameters
    ----------
    sink : the sink every call is made on, from the worker thread.
    max_queued : items waiting at most.
    on_written : called on the worker as ``on_written(seconds since read)``
        once each frame's bytes are out: an encoder that holds frames back
        (x264's frame threads, B-frames) reports them later, and the delay counts.
    stall_timeout_s : seconds one sink call may block before the caller gets
        :class:`OutputStalled`; None waits for ever.
    """

    def __init__(self, sink, max_queued: int = 2, on_written=None, stall_timeout_s: float | None = None):
        self.sink = sink
        self.max_queued = max(1, max_queued)
        self.on_written = on_written
        self.stall_timeout_s = stall_timeout_s
        self.stalled = False
        self._q: deque = deque()
        self._cv = threading.Condition()
        self._error: BaseException | None = None
        self._stop = False
        self._closed = False
        self._busy_since: float | None = None  # monotonic time the current sink call began
        self._held: deque = deque()  # read times of frames the encoder took but has not given out yet
        self._thread = threading.Thread(target=self._run, name="stabcli-writer", daemon=True)
        self._thread.start()

    def write(self, image, pts, read_at: float | None = None) -> None:
        self._put(("frame", image, pts, read_at))

    def copy_packet(self, packet) -> None:
        self._put(("packet", packet, None, None))

    def hurry(self) -> None:
        """The run was told to stop: wait at most :data:`INTERRUPT_PATIENCE_S` for a blocked output from now on."""
        with self._cv:
            limit = self.stall_timeout_s
            self.stall_timeout_s = INTERRUPT_PATIENCE_S if limit is None else min(limit, INTERRUPT_PATIENCE_S)
            self._cv.notify_all()

    def _wait(self) -> None:
        """One bounded wait on the condition (held); raises OutputStalled once the worker is stuck too long."""
        self._cv.wait(0.1)
        limit = self.stall_timeout_s
        if limit is not None and self._busy_since is not None and time.monotonic() - self._busy_since > limit:
            self.stalled = True
            raise OutputStalled(limit)

    def _put(self, item) -> None:
        with self._cv:
            while len(self._q) >= self.max_queued and self._error is None:
                self._wait()
            self._raise()
            self._q.append(item)
            self._cv.notify_all()

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def _written(self, n: int) -> None:
        """``n`` more frames came out of the encoder, oldest first (no B-frames reorder a live stream)."""
        now = time.perf_counter()
        for _ in range(min(n, len(self._held))):
            read_at = self._held.popleft()
            if self.on_written is not None and read_at is not None:
                self.on_written(now - read_at)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    self._cv.wait()
                if not self._q:
                    return
                kind, payload, pts, read_at = self._q[0]
                self._busy_since = time.monotonic()
            try:
                if kind == "frame":
                    self._held.append(read_at)
                    out = self.sink.write(payload, pts)
                    self._written(len(self._held) if out is None else out)
                elif kind == "packet":
                    self.sink.copy_packet(payload)
                else:
                    self.sink.close()
                    self._written(len(self._held))  # the encoder's flush gave out the rest
            except BaseException as e:  # handed to the caller's thread
                with self._cv:
                    self._busy_since = None
                    self._error = e
                    self._q.clear()
                    self._cv.notify_all()
                return
            with self._cv:
                self._busy_since = None
                if self._q:  # abort() may have emptied it meanwhile
                    self._q.popleft()
                self._cv.notify_all()
                if kind == "close":
                    self._closed = True
                    return

    def close(self) -> None:
        """Write everything queued, then close the sink (flush, index) on the worker; wait for both.

        Raises :class:`OutputStalled` if the output blocks longer than the
        stall limit; the worker is then abandoned (a daemon thread blocked in
        a write the process is about to leave behind).
        """
        with self._cv:
            self._q.append(("close", None, None, None))
            self._cv.notify_all()
            while not self._closed and self._error is None and self._thread.is_alive():
                self._wait()
            self._raise()

    def abort(self) -> None:
        """Drop what is queued and stop the worker (the run failed); the sink stays open."""
        with self._cv:
            self._q.clear()
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=INTERRUPT_PATIENCE_S)

    def abandon(self) -> None:
        """The output stalled and is given up: drop what is queued behind the sink call under way, and
        close the sink on the worker once that call returns; never wait for it (it may never return)."""
        with self._cv:
            under_way = [self._q[0]] if self._q and self._busy_since is not None else []  # _run pops it
            self._q = deque(under_way + [("close", None, None, None)])
            self._cv.notify_all()

    @property
    def running(self) -> bool:
        """The worker has not ended: it will still make the calls queued (a close among them)."""
        return self._thread.is_alive()

    @property
    def blocked(self) -> bool:
        """The worker is inside a sink call right now (after :meth:`abort`: it could not be stopped)."""
        return self._thread.is_alive() and self._busy_since is not None
