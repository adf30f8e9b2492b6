"""Per-frame latency statistics in constant memory, for ``--stats``.

A stream may run for days, so latencies go into a fixed log-spaced
histogram (0.01 ms to 100 s, 2 % wide bins) instead of a list; percentiles
are read off it to within one bin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_LO_MS, _HI_MS, _BINS = 0.01, 100_000.0, 820  # ratio per bin: (1e7) ** (1/820) = 1.02


@dataclass
class LatencyHistogram:
    counts: np.ndarray = field(default_factory=lambda: np.zeros(_BINS + 2, np.int64))
    n: int = 0
    max_ms: float = 0.0
    _sum_ms: float = 0.0

    def add(self, ms: float) -> None:
        if not math.isfinite(ms):
            return
        ms = max(ms, 0.0)
        if ms < _LO_MS:
            b = 0
        elif ms >= _HI_MS:
            b = _BINS + 1
        else:
            b = 1 + int(_BINS * math.log(ms / _LO_MS) / math.log(_HI_MS / _LO_MS))
        self.counts[b] += 1
        self.n += 1
        self._sum_ms += ms
        self.max_ms = max(self.max_ms, ms)

    @property
    def sum_ms(self) -> float:
        """Sum of every value added (a running mean over an interval is a difference of two)."""
        return self._sum_ms

    def percentile(self, q: float) -> float:
        """The q-th percentile (0-100) in ms: upper edge of the bin holding it."""
        if self.n == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q / 100.0 * self.n)))
        if k == 0:
            return _LO_MS
        edge = _LO_MS * (_HI_MS / _LO_MS) ** (k / _BINS)
        return min(edge, self.max_ms)

    def summary(self) -> dict:
        return {"p50_ms": self.percentile(50), "p95_ms": self.percentile(95), "p99_ms": self.percentile(99),
                "max_ms": self.max_ms, "mean_ms": self._sum_ms / self.n if self.n else float("nan"),
                "frames": self.n}


@dataclass
class LatencyStats:
    """Where a frame's time goes, from the moment it was read."""

    work: LatencyHistogram = field(default_factory=LatencyHistogram)  # stabilization alone
    to_encoder: LatencyHistogram = field(default_factory=LatencyHistogram)  # read -> handed to the encoder
    to_written: LatencyHistogram = field(default_factory=LatencyHistogram)  # read -> encoder returned, bytes out
    dropped: int = 0
    frames: int = 0
    seconds: float = 0.0
    #: the run was live (paced by its source, stale frames dropped); a file run reads ahead
    live: bool = False
    #: the input's frame rate (0: unknown)
    feed_fps: float = 0.0

    def as_dict(self) -> dict:
        return {"frames": self.frames, "dropped": self.dropped, "seconds": self.seconds,
                "fps": self.frames / self.seconds if self.seconds > 0 else 0.0,
                "live": self.live, "feed_fps": self.feed_fps,
                "work_ms": self.work.summary(), "read_to_encoder_ms": self.to_encoder.summary(),
                "read_to_written_ms": self.to_written.summary()}

    def lines(self) -> list[str]:
        """The ``--stats`` lines: throughput, then each latency's percentiles.

        A live run is judged against its frame period (the time the next frame
        arrives in); a file run is read ahead as fast as the work goes, so its
        read-to-written time is mostly the queue, not a delay anyone sees.
        """
        d = self.as_dict()
        rate = f"{d['fps']:.1f} fps achieved"
        if self.feed_fps > 0:
            period = 1000.0 / self.feed_fps
            rate += (f" (the feed's {self.feed_fps:g} fps: one frame every {period:.1f} ms)" if self.live
                     else f", {d['fps'] / self.feed_fps:.2f}x the clip's {self.feed_fps:g} fps")
        dropped = f", {d['dropped']} dropped" if self.live else ""  # a file run waits for the work, drops none
        out = [f"stats: {'live' if self.live else 'file'} run: {d['frames']} frames, {rate}{dropped}"]
        for key, label in (("work_ms", "stabilization work"), ("read_to_encoder_ms", "read -> encoder"),
                           ("read_to_written_ms", "read -> written")):
            s = d[key]
            out.append(f"stats: {label:18s} p50 {s['p50_ms']:7.2f}  p95 {s['p95_ms']:7.2f}  "
                       f"p99 {s['p99_ms']:7.2f}  max {s['max_ms']:7.2f} ms")
        if not self.live:
            out.append("stats: (a file is read ahead of the work: read -> written is the queue; "
                       "--realtime rehearses a live feed)")
        return out
