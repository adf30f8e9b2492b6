"""Typed, validated parameters for every stage of the pipeline.

One frozen dataclass per stage, grouped in :class:`StabilizerConfig`. Every
value is checked when the object is built, so a bad name or range fails
before the first frame is read, not deep in a run. Each default carries its
reason.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields, replace


class MotionModel(str, enum.Enum):
    """Degrees of freedom of the frame-to-frame fit."""

    TRANSLATION = "translation"  # dx, dy
    RIGID = "rigid"  # dx, dy, angle
    SIMILARITY = "similarity"  # dx, dy, angle, scale (zoom)
    AFFINE = "affine"  # full 2x3; shear is measured but only its similarity part smoothed
    # Perspective 3x3 for a plane seen at an angle (a drone over the ground): RANSAC
    # keeps every point of the plane, where a similarity would keep one band of it;
    # the path is the similarity fitted to those inliers.
    HOMOGRAPHY = "homography"


class Border(str, enum.Enum):
    """How pixels outside the source frame are filled (only visible with crop 0)."""

    BLACK = "black"
    REPLICATE = "replicate"
    REFLECT = "reflect"


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ValueError(message)


def _check_finite(config) -> None:
    """Refuse NaN and infinity in any number of ``config``, with a message that says so.

    A range check is a comparison, and NaN compares false with everything: it
    passes a check written as a refusal (``if x > limit``) and fails one written
    as a requirement with a misleading "must be > 0". Checked first, by name.
    """
    for f in fields(config):
        value = getattr(config, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{f.name.replace('_', ' ')} must be a finite number, not {value}")


@dataclass(frozen=True)
class FeatureConfig:
    """Shi-Tomasi corner detection on the analysis copy of each frame."""

    # Analysis width: 640 px keeps LK cheap at 1080p/4K while leaving enough
    # detail for sub-pixel tracking; the warp itself is done at full size.
    analysis_width: int = 640
    # 120 corners: RANSAC on a similarity needs few, but foreground movers and
    # blur eat many. 300 cost 15 % more tracking time than 200 and changed no
    # measured jitter on the shared real clips. 120 with the 11 px LK window
    # below: 0.55x the motion estimate's CPU of 200 corners and 15 px, and
    # every real clip's output jitter within 1.5 % (one 11 % lower; issue 14).
    max_corners: int = 120
    # Bucketing grid: one textured object can own at most one cell's share.
    grid_cols: int = 6
    grid_rows: int = 4
    quality_level: float = 0.01
    # In analysis pixels: denser than ~8 px adds corners on the same edge.
    min_distance_px: float = 8.0
    block_size: int = 7
    # Re-seed when fewer than this share of max_corners survive tracking.
    reseed_ratio: float = 0.6
    # Rectangles (x, y, w, h in pixels of the input) fixed to the camera, left out of the
    # motion fit (--ignore): on-screen telemetry, a logo, a hood or a robot's own arm
    # move with the camera and would pull the estimate towards "no motion".
    ignore_px: tuple[tuple[int, int, int, int], ...] = ()
    # Find such parts by themselves (--no-auto-ignore turns it off): cells of the frame
    # whose points stay put while the rest shakes like a camera (stabcli.motion.fixed).
    auto_ignore: bool = True

    def __post_init__(self) -> None:
        _check_finite(self)
        _check(self.analysis_width >= 64, "analysis width must be >= 64 px")
        _check(self.max_corners >= 8, "max corners must be >= 8")
        _check(self.grid_cols >= 1 and self.grid_rows >= 1, "feature grid must be >= 1x1")
        _check(0 < self.quality_level < 1, "quality level must be in (0, 1)")
        _check(0 < self.reseed_ratio <= 1, "re-seed ratio must be in (0, 1]")
        object.__setattr__(self, "ignore_px", tuple(tuple(int(v) for v in r) for r in self.ignore_px))
        for r in self.ignore_px:
            _check(len(r) == 4 and r[2] > 0 and r[3] > 0 and r[0] >= 0 and r[1] >= 0,
                   f"ignore rectangle {r} must be x,y,w,h with x, y >= 0 and w, h > 0")


@dataclass(frozen=True)
class MotionConfig:
    """Pyramidal Lucas-Kanade tracking and the robust fit between frames."""

    model: MotionModel = MotionModel.SIMILARITY
    # 11 px window, 4 levels (16x): follows ~80 px/frame at the 640 px
    # analysis size (violent hand shake); beyond that phase correlation takes
    # over. A 21 px window cost 15 % more CPU than 15 px for no jitter change
    # on the shared real clips; 11 px alone 0.7x the estimate's CPU of 15 px,
    # every clip's jitter within 1.5 % (issue 14). 3 levels lost the 70 px
    # jolts of tests/test_motion.py.
    lk_window_px: int = 11
    lk_levels: int = 4
    # Forward-backward check (Kalal et al. 2010): each point is tracked back, and must land
    # within fb_max_error_px analysis pixels of where it started. Off by default: the robust
    # fit already rejects the points LK lost, and on the 12 real clips (first 100 frames) the
    # median jitter ratio@1x was 1.41 with the check and 1.43 without, every clip within 3 %
    # but car_speedbumps (+11 %), for half of LK's time (file runs 1.35x faster; issue 14).
    backward_check: bool = False
    fb_max_error_px: float = 1.0
    ransac_threshold_px: float = 1.5
    min_inliers: int = 12
    # Beyond these a fit is a mis-registration, not a camera move.
    max_scale_change: float = 0.15
    max_shear: float = 0.1
    # Homography: the perspective may change the scale at a corner by at most this share.
    max_perspective: float = 0.1

    def __post_init__(self) -> None:
        _check_finite(self)
        object.__setattr__(self, "model", MotionModel(self.model))
        _check(self.lk_window_px >= 5, "LK window must be >= 5 px")
        _check(0 <= self.lk_levels <= 8, "LK pyramid levels must be in 0..8")
        _check(self.fb_max_error_px > 0, "forward-backward threshold must be > 0")
        _check(self.ransac_threshold_px > 0, "RANSAC threshold must be > 0")
        _check(self.min_inliers >= 3, "min inliers must be >= 3")


@dataclass(frozen=True)
class SmoothingConfig:
    """Camera-path smoothing.

    Strength is a time constant in seconds so the same setting behaves the
    same at 10 fps and at 60 fps.
    """

    # The live default: the high-pass planner (smoothing/planner.py), steadier than the
    # kalman filter on the real clips at zero delay (benchmarks/quality.py; issue 16's note).
    method: str = "planner-hp"
    # 0.4 s: corner frequency 1/(2 pi 0.4) = 0.4 Hz, below hand shake
    # (1.5-12 Hz) and vehicle vibration, while a deliberate pan that eases in
    # over ~1 s is followed within ~0.45 s (pinned in tests/test_quality.py).
    time_constant_s: float = 0.4
    # Below this residual jitter (px RMS, full resolution) the feed counts as
    # steady and is passed through instead of "smoothed" (the original design
    # kept correcting estimation noise on a tripod feed).
    steady_jitter_px: float = 0.25
    lag_frames: int = 15  # used by look-ahead smoothers only
    # Time constant of the lag smoother; None: half its look-ahead (see smoothing/lag.py).
    lag_time_constant_s: float | None = None
    # Frames the kalman or a planner smoother waits for before showing one (--delay): 0 is
    # live; each frame of look-ahead is measured, not predicted (33 ms at 30 fps).
    delay_frames: int = 0

    def __post_init__(self) -> None:
        _check_finite(self)
        from .smoothing import REGISTRY  # the registry sits above the configs; its names are the rule

        _check(self.method in REGISTRY, f"unknown smoother {self.method!r} (choose from {', '.join(sorted(REGISTRY))})")
        _check(self.time_constant_s > 0, "smoothing time constant must be > 0 s")
        _check(self.steady_jitter_px >= 0, "steady threshold must be >= 0")
        _check(self.lag_frames >= 0, "lag must be >= 0 frames")
        _check(0 <= self.delay_frames <= 5, "delay must be 0 to 5 frames")
        from .smoothing import DELAY_SMOOTHERS

        _check(self.delay_frames == 0 or self.method in DELAY_SMOOTHERS,
               f"--delay: only the {', '.join(DELAY_SMOOTHERS[:-1])} and {DELAY_SMOOTHERS[-1]} smoothers take a delay, "
               f"not {self.method}")
        _check(self.lag_time_constant_s is None or self.lag_time_constant_s > 0, "lag time constant must be > 0 s")


@dataclass(frozen=True)
class RenderConfig:
    """Warp, crop and zoom."""

    # Share of width and height cut off (half on each side) and zoomed back:
    # 10 % is the report's budget for hand-held shake at 30 fps.
    crop_percent: float = 10.0
    border: Border = Border.REPLICATE
    interpolation: str = "linear"
    # Adaptive crop for violent shake: the zoom may grow (at 0.1x per second)
    # up to this factor and relaxes back; None keeps the crop fixed.
    max_zoom: float | None = None
    # Offline (two passes over a file): the smallest zoom that holds 99 % of the
    # frames' corrections (the rest eased off), at most the crop's zoom; a calm
    # clip keeps more of its picture than a fixed crop would leave it.
    auto_crop: bool = False

    def __post_init__(self) -> None:
        _check_finite(self)
        object.__setattr__(self, "border", Border(self.border))
        _check(0 <= self.crop_percent <= 50, "crop must be between 0 and 50 percent")
        _check(self.interpolation in ("nearest", "linear", "cubic"), "interpolation must be nearest, linear or cubic")
        _check(self.max_zoom is None or 1.0 <= self.max_zoom <= 4.0, "max zoom must be between 1 and 4")

    @property
    def zoom(self) -> float:
        return 1.0 / (1.0 - self.crop_percent / 100.0)


@dataclass(frozen=True)
class StabilizerConfig:
    """Everything :class:`stabcli.Stabilizer` needs, one typed object."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def with_(self, **stages) -> StabilizerConfig:
        """Copy with some stage configs replaced, e.g. ``cfg.with_(render=RenderConfig(crop_percent=5))``."""
        return replace(self, **stages)
