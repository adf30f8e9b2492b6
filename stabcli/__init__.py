"""stabcli: frame-by-frame video stabilization for live feeds and files."""

from .config import Border, FeatureConfig, MotionConfig, MotionModel, RenderConfig, SmoothingConfig, StabilizerConfig
from .pipeline import Stabilizer, stabilize_frames
from .trace import FrameRecord

__version__ = "0.1.0"

__all__ = ["Stabilizer", "stabilize_frames", "StabilizerConfig", "FeatureConfig", "MotionConfig",
           "MotionModel", "SmoothingConfig", "RenderConfig", "Border", "FrameRecord", "__version__"]
