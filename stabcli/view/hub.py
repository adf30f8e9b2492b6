"""What the pages are shown: shared between the run's threads and the server's.

The run side puts in rows of numbers (one per output frame), the newest
JPEG picture and a status; each page's handler thread takes what is newer
than what it already sent. Nothing here ever waits for a page: a page that
is slow, or never reads, only holds up its own handler thread.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from itertools import islice


class Hub:
    """Rows, the newest picture, the status and the end of the stream, under one condition variable.

    Parameters
    ----------
    window_s : float or None
        Stream time kept for a page that connects mid-run (None: every row,
        for a finished run's trace). Memory stays flat over any stream length.
    max_rows : int
        Rows kept at most, whatever their times (a fast file run).
    """

    def __init__(self, window_s: float | None = 12.0, max_rows: int = 4096):
        self.cv = threading.Condition()
        self.window_s = window_s
        self.info: dict | None = None
        self._rows: deque = deque(maxlen=max_rows if window_s is not None else None)
        self.row_seq = 0  # rows ever added; row k has sequence number k + 1
        self.jpeg: bytes | None = None
        self.jpeg_seq = 0
        self.jpeg_frame = -1
        self.status: dict = {}
        self.ended = False
        self.last_wanted = float("-inf")  # monotonic time a page last asked for a picture

    # ------------------------------------------------------------------ run side

    def set_info(self, info: dict) -> None:
        with self.cv:
            self.info = info
            self.cv.notify_all()

    def add_rows(self, rows: list[dict]) -> None:
        if not rows:
            return
        with self.cv:
            for row in rows:
                self.row_seq += 1
                self._rows.append((self.row_seq, row))
            if self.window_s is not None:
                last = rows[-1]["t"]
                while self._rows and self._rows[0][1]["t"] < last - self.window_s:
                    self._rows.popleft()
            self.cv.notify_all()

    def put_jpeg(self, data: bytes, frame: int) -> None:
        with self.cv:
            self.jpeg, self.jpeg_frame = data, frame
            self.jpeg_seq += 1
            self.cv.notify_all()

    def set_status(self, status: dict) -> None:
        with self.cv:
            self.status = status
            self.cv.notify_all()

    def end(self) -> None:
        with self.cv:
            self.ended = True
            self.cv.notify_all()

    def wanted(self, within_s: float = 3.0) -> bool:
        """Has a page asked for a picture lately? (No page watching: no JPEG work at all.)"""
        return time.monotonic() - self.last_wanted < within_s

    # ------------------------------------------------------------------ page side

    def rows_after(self, seq: int) -> tuple[list[dict], int]:
        """Rows newer than ``seq`` still kept, and the sequence number to ask after next."""
        with self.cv:
            if not self._rows:
                return [], self.row_seq
            # Sequence numbers are consecutive: the first newer row is found by arithmetic.
            skip = max(0, seq + 1 - self._rows[0][0])
            return [r for _, r in islice(self._rows, skip, None)], self.row_seq

    def wait_rows(self, seq: int, timeout: float) -> None:
        """Until a row newer than ``seq`` is in, the stream ends, or ``timeout`` s pass."""
        with self.cv:
            self.cv.wait_for(lambda: self.row_seq > seq or self.ended, timeout)

    def wait_jpeg(self, after: int, timeout: float) -> tuple[int, int, bytes] | None:
        """The newest picture if newer than ``after`` (waiting up to ``timeout`` s for one), else None."""
        with self.cv:
            self.last_wanted = time.monotonic()
            self.cv.notify_all()  # the encoder may be idle for want of a page
            self.cv.wait_for(lambda: self.jpeg_seq > after or self.ended, timeout)
            if self.jpeg_seq > after and self.jpeg is not None:
                return self.jpeg_seq, self.jpeg_frame, self.jpeg
            return None
