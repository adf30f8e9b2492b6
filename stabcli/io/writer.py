"""Encode on a thread of its own, so the next frame is stabilized meanwhile.

The BGR -> YUV conversion, the encoder call and the muxing of a frame take
about as long as stabilizing it at 1080p; on a second thread (PyAV and
libswscale release the GIL) they overlap with the work on the next frame.
The queue is short, so memory stays flat and a slow output slows the run
down instead of piling frames up. Every sink call happens on this one
thread, in order, so frames and copied audio packets interleave as given.
An error on the worker is raised, as it was, by the caller's next call.
"""

from __future__ import annotations

import threading
import time
from collections import deque


class ThreadedWriter:
    """Front ``sink`` (``write``, ``copy_packet``, ``close``) with a worker thread.

    ``on_written(read_at)`` is called on the worker after each frame has been
    encoded and muxed, with the ``perf_counter()`` time its source frame was read.
    """

    def __init__(self, sink, max_queued: int = 2, on_written=None):
        self.sink = sink
        self.max_queued = max(1, max_queued)
        self.on_written = on_written
        self._q: deque = deque()
        self._cv = threading.Condition()
        self._error: BaseException | None = None
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="stabcli-writer", daemon=True)
        self._thread.start()

    def write(self, image, pts, read_at: float | None = None) -> None:
        self._put((True, image, pts, read_at))

    def copy_packet(self, packet) -> None:
        self._put((False, packet, None, None))

    def _put(self, item) -> None:
        with self._cv:
            while len(self._q) >= self.max_queued and self._error is None:
                self._cv.wait(0.5)
            self._raise()
            self._q.append(item)
            self._cv.notify_all()

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    self._cv.wait()
                if not self._q:
                    return
                is_frame, payload, pts, read_at = self._q[0]
            try:
                if is_frame:
                    self.sink.write(payload, pts)
                    if self.on_written is not None and read_at is not None:
                        self.on_written(time.perf_counter() - read_at)
                else:
                    self.sink.copy_packet(payload)
            except BaseException as e:  # handed to the caller's thread
                with self._cv:
                    self._error = e
                    self._q.clear()
                    self._cv.notify_all()
                return
            with self._cv:
                if self._q:  # abort() may have emptied it meanwhile
                    self._q.popleft()
                self._cv.notify_all()

    def close(self) -> None:
        """Write everything queued, stop the worker, then close the sink (flush, index)."""
        with self._cv:
            while self._q and self._error is None:
                self._cv.wait(0.5)
            self._stop = True
            self._cv.notify_all()
        self._thread.join()
        with self._cv:
            self._raise()
        self.sink.close()

    def abort(self) -> None:
        """Drop what is queued and stop the worker (the run failed); the sink stays open."""
        with self._cv:
            self._q.clear()
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=5.0)
