"""Frame-to-frame camera motion: features, tracking and a robust fit."""

from .estimator import MotionEstimate, MotionEstimator, analysis_gray

__all__ = ["MotionEstimate", "MotionEstimator", "analysis_gray"]
