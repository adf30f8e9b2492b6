"""Read a source on its own thread, so decoding overlaps stabilizing and encoding.

Decoding releases the GIL (PyAV, OpenCV), so a reader thread keeps the next
frames ready while the main thread stabilizes and encodes. What happens when
the consumer is slower than the source depends on the source:

* a file is read as fast as it is consumed (the queue blocks, nothing lost);
* a live source (camera, network, pipe, ``--realtime``) must not pile up
  frames without bound: when the queue is full the *oldest* frame is dropped
  and counted, so what reaches the operator is always the freshest picture.

Copied audio packets travel through the same queue, in demux order, so all
muxing stays on the consumer's thread (PyAV containers are not thread-safe).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

from .sources import Frame


@dataclass
class Item:
    frame: Frame | None = None
    packet: object = None
    read_at: float = 0.0  # perf_counter() when the frame was decoded
    error: BaseException | None = None


class ThreadedReader:
    """Iterate over :class:`Item` objects produced by a reader thread.

    Parameters
    ----------
    source : a Source (``__iter__`` of Frames, ``on_packet`` hook).
    live : drop the oldest frame instead of waiting when the queue is full.
    realtime : pace the frames at their own timestamps (rehearse a live feed
        from a file): each packet is decoded at its time, as a live feed's
        would be (with a source that has a ``before_decode`` hook), and each
        frame handed over no earlier than its time.
    max_frames_queued : frames held at most; 2 keeps live latency to about
        one frame period and is enough to overlap decode with the work.
    warmup_frames : a live source's backlog allowed at the start, until the
        consumer has worked it off (or taken that many frames with no
        backlog). The frames a network input buffered while it was being
        probed arrive together, before the first one is stabilized; they are
        worked off (a fraction of a second when the work is faster than the
        feed) instead of dropped. A backlog beyond this is trimmed back to
        ``max_frames_queued`` at once, so a consumer that is never fast enough
        gets the usual low latency, not a lasting delay. A paced file
        (``realtime``) has no burst: there the allowance also ends as soon as
        the waiting frames grow by more than ``max_frames_queued`` (the
        consumer is slower than the feed), instead of keeping up to
        ``warmup_frames`` of delay.
    """

    def __init__(self, source, live: bool = False, realtime: bool = False, max_frames_queued: int = 2,
                 max_frames: int | None = None, warmup_frames: int = 60):
        self.source = source
        self.live = live or realtime
        self.realtime = realtime
        self.max_queued = max(1, max_frames_queued)
        self.max_frames = max_frames
        self.dropped = 0
        self.warmup_frames = max(self.max_queued, warmup_frames)
        self._warming = True  # until the consumer has worked off the start-up backlog
        self._peak = 0  # most frames queued at once so far
        self._q: deque[Item] = deque()
        self._frames_queued = 0
        self._cv = threading.Condition()
        self._done = False
        self._stop = False
        self._t0: float | None = None  # --realtime: perf_counter() at the stream's time 0
        self._thread = threading.Thread(target=self._run, name="stabcli-reader", daemon=True)

    def start(self) -> ThreadedReader:
        self.source.on_packet = self._on_packet
        if self.realtime and hasattr(self.source, "before_decode"):
            # A live feed sends frame n at its time and it is decoded then: decoding it as soon as
            # frame n - 1 is handed over (then holding it) would put the decode on top of the work
            # on frame n - 1, which no live feed does. Frames are still paced themselves as well,
            # for those that come out of the decoder before their time (B-frames).
            self.source.before_decode = self._pace
        self._thread.start()
        return self

    def _on_packet(self, packet) -> None:
        with self._cv:
            self._q.append(Item(packet=packet))
            self._cv.notify_all()

    def _pace(self, time_s: float) -> None:
        """``--realtime``: wait until ``time_s`` (s into the stream) on the clock the first frame started."""
        if self._t0 is None:
            self._t0 = time.perf_counter() - time_s
        delay = self._t0 + time_s - time.perf_counter()
        if delay > 0 and not self._stop:
            time.sleep(delay)

    def _run(self) -> None:
        n = 0
        try:
            for fr in self.source:
                if self._stop or (self.max_frames is not None and n >= self.max_frames):
                    break
                n += 1
                if self.realtime and fr.time_s is not None:
                    self._pace(fr.time_s)  # the frame's packet was paced already, unless it came out early
                item = Item(frame=fr, read_at=time.perf_counter())
                with self._cv:
                    while not self.live and self._frames_queued >= self.max_queued and not self._stop:
                        self._cv.wait()
                    if self.live and self._warming and self._frames_queued >= self.warmup_frames:
                        self._warming = False  # never caught up: back to the freshest picture now
                    if self.live and not self._warming:
                        while self._frames_queued >= self.max_queued:
                            self._drop_oldest_frame()
                    self._q.append(item)
                    self._frames_queued += 1
                    self._peak = max(self._peak, self._frames_queued)
                    self._cv.notify_all()
        except BaseException as e:  # handed to the consumer, raised there
            with self._cv:
                self._q.append(Item(error=e))
        finally:
            with self._cv:
                self._done = True
                self._cv.notify_all()

    def _drop_oldest_frame(self) -> None:
        for i, it in enumerate(self._q):
            if it.frame is not None:
                del self._q[i]
                self._frames_queued -= 1
                self.dropped += 1
                return

    def __iter__(self):
        n_taken = 0
        low = None  # --realtime: fewest frames found waiting at a take, from the second take on
        while True:
            with self._cv:
                if self._warming and self._frames_queued == 0 and (self._peak > self.max_queued
                                                                    or n_taken >= self.warmup_frames):
                    self._warming = False  # caught up with the source's start-up burst, or it had none
                if self._warming and self.realtime and n_taken >= 1:
                    # A paced file has no start-up burst: every frame comes at its time. The frames
                    # that wait are those that came during the consumer's slow first frames; if
                    # they grow instead of being worked off, the consumer is slower than the feed,
                    # and waiting for the queue to empty would keep up to warmup_frames of delay.
                    low = self._frames_queued if low is None else min(low, self._frames_queued)
                    if self._frames_queued > low + self.max_queued:
                        self._warming = False
                while not self._q and not self._done:
                    self._cv.wait(0.5)
                if not self._q:
                    return
                item = self._q.popleft()
                if item.frame is not None:
                    self._frames_queued -= 1
                    n_taken += 1
                self._cv.notify_all()
            if item.error is not None:
                raise item.error
            yield item

    def stop(self) -> bool:
        """Ask the thread to stop and wait briefly; False if it is still blocked in a read.

        The caller must then leave the source open: closing a container under a
        read in progress on another thread can crash FFmpeg.
        """
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=2.0)
        return not self._thread.is_alive()


def array_items(frames, fps: float = 30.0):
    """Items of pictures already in memory (an array source): frame ``i`` at pts ``i``, ``i / fps`` s.

    For :func:`stabcli.stream.run_stream` without a container: tests, benchmarks,
    a program that has its pictures from elsewhere.
    """
    for i, image in enumerate(frames):
        yield Item(frame=Frame(image, i, i / fps), read_at=time.perf_counter())
