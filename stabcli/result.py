"""What one run reports: frames in and out, time, latency, what was dropped, lost, chosen and warned about."""

from __future__ import annotations

from dataclasses import dataclass, field

from .latency import LatencyStats
from .trace import RunStats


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
    #: the stop signal that ended the run (SIGINT for Ctrl-C), if one did
    signal: str | None = None
    #: the output took no data for the stall limit (its reader stopped reading)
    stalled: bool = False
    #: one line per diagnostics output that failed ("PATH: reason"); the video was kept
    tap_errors: list[str] = field(default_factory=list)
    #: what was chosen for the user (a live encoder preset), one sentence each
    notes: list[str] = field(default_factory=list)
    downstream_closed: bool = False
    dropped_streams: list[str] = field(default_factory=list)
    output: str = ""
    #: frames the input's container declares but that did not decode (truncated or damaged file)
    frames_missing: int = 0
    #: magnification of the output (1 / (1 - crop)); chosen per clip by --crop auto
    zoom: float = 1.0
    #: the frames stayed in their YUV 4:2:0 planes from decoder to encoder (stabcli.picture)
    planar: bool = False
    #: what the user should know about the input beyond the summary, one sentence each
    warnings: list[str] = field(default_factory=list)
    #: the one of ``warnings`` that says the input stopped before its declared end ("" if it did not)
    ended_early: str = ""
    #: the run was live (frames dropped when late, no look-ahead)
    live: bool = False
    #: --crop auto stopped at its bound: the zoom it would have chosen with more room (0: it did not)
    zoom_wanted: float = 0.0
    #: the input as opened (:class:`~stabcli.io.StreamInfo`): size, fps, declared frames
    info: object = None

    @property
    def fps(self) -> float:
        return self.frames_out / self.seconds if self.seconds > 0 else 0.0
