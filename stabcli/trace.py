"""The per-frame trace: what the stabilizer measured and did, as data.

One :class:`FrameRecord` per output frame. Plots and dumps are made from
these records afterwards; nothing in the pipeline draws anything.
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FrameRecord:
    index: int
    time_s: float
    motion: np.ndarray  # raw frame-to-frame motion [dx_px, dy_px, da_rad, ds_log]
    raw_path: np.ndarray  # accumulated motion (the shaky camera)
    smoothed_path: np.ndarray  # what the smoother wanted
    correction: np.ndarray  # what was applied (after the crop limit)
    limit_factor: float  # 1.0 = correction as wanted, < 1 = cut back by the crop budget
    features: int
    tracked: int
    inliers: int
    method: str
    failure: str | None
    scene_cut: bool
    #: The smoother's own view, per axis, where it has one (NaN where not: a planned pass, or a
    #: smoother without a gain): the share of each new measurement it took, and measurement minus
    #: prediction.
    gain: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    innovation: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    #: How far the smoother's plan followed its motion model's forecast, per axis (0..1; NaN for a
    #: smoother without one): planner-hp's check of its forecast against a held pose.
    trust: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    #: Only with ``Stabilizer(record_tracks=True)``: (previous (N, 2), current (N, 2),
    #: inlier mask (N,)) of the tracked points in full-resolution pixels.
    tracks: tuple | None = None
    #: magnification this frame was rendered with (1 / (1 - crop)); varies with --max-zoom,
    #: chosen per clip by --crop auto
    zoom: float = float("nan")
    #: share of the frame found fixed to the camera and left out of the motion fit (--auto-ignore)
    fixed_share: float = 0.0
    #: Only with ``Stabilizer(record_tracks=True)``: those cells, (K, 4) x, y, w, h in pixels.
    fixed_rects: np.ndarray | None = None


#: A frame counts as held by the crop budget when more than this share of its correction was cut:
#: a trim to 0.99 moves the picture by a pixel's fraction and shows nothing worth a count.
HELD_CUT = 0.05


def failure_kind(failure: str) -> str:
    """A fallback reason without its figures, which vary frame by frame: one line per kind in the summary.

    "only 7 inliers" reads "too few inliers", "implausible zoom 1.31x"
    "implausible zoom", and "weak consensus (12/40) contradicted" "weak
    consensus contradicted" (not a blanked template such as "(N/N)").
    """
    text = re.sub(r"\s*\([\d.,/ %x]*\)", "", failure)
    text = re.sub(r"^only \d+ ", "too few ", text)
    text = re.sub(r"\s*\d+(\.\d+)?x?\b", "", text)
    return " ".join(text.split())


@dataclass
class RunStats:
    """Running totals for the end-of-run summary; constant memory over any stream."""

    frames: int = 0
    fallbacks: Counter = field(default_factory=Counter)
    limited: int = 0
    scene_cuts: int = 0
    #: frames with a part found fixed to the camera left out of the fit, and the largest share
    fixed_frames: int = 0
    fixed_share_max: float = 0.0
    _corr_sum: float = 0.0
    corr_max_px: float = 0.0

    def add(self, rec: FrameRecord) -> None:
        self.frames += 1
        if rec.failure:
            self.fallbacks[failure_kind(rec.failure)] += 1
        if rec.limit_factor < 1.0 - HELD_CUT:
            self.limited += 1
        self.scene_cuts += rec.scene_cut
        if rec.fixed_share > 0:
            self.fixed_frames += 1
            self.fixed_share_max = max(self.fixed_share_max, rec.fixed_share)
        mag = float(np.hypot(rec.correction[0], rec.correction[1]))
        self._corr_sum += mag
        self.corr_max_px = max(self.corr_max_px, mag)

    @property
    def fallback_frames(self) -> int:
        return sum(self.fallbacks.values())

    @property
    def corr_mean_px(self) -> float:
        return self._corr_sum / self.frames if self.frames else 0.0
