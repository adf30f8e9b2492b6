"""Camera-path smoothers, registered by name with a declared look-ahead.

A smoother takes the raw camera path one frame at a time and gives back the
smoothed path for frames it has finished with. ``lag_frames`` is how many
frames it holds before answering: 0 for the live (causal) ones, so frame t
leaves before frame t+1 arrives. The pipeline buffers exactly that many
frames and nothing else.
"""

from . import imm as _imm  # noqa: F401  (registers "imm")
from . import kalman as _kalman  # noqa: F401  (registers "kalman", "kalman-cv")
from . import l1 as _l1  # noqa: F401  (registers "l1")
from . import lag as _lag  # noqa: F401  (registers "lag", "tripod")
from . import planner as _planner  # noqa: F401  (registers "planner")
from . import window as _window  # noqa: F401  (registers "none", "gaussian")
from .base import REGISTRY, WHOLE_STREAM, Smoothed, Smoother, Stream, is_offline, make_smoother, register

#: Smoothers that take ``--delay`` (SmoothingConfig.delay_frames): a few measured frames of
#: look-ahead, still a live mode.
DELAY_SMOOTHERS = ("kalman", "planner", "planner-hp")

__all__ = ["DELAY_SMOOTHERS", "REGISTRY", "WHOLE_STREAM", "Smoothed", "Smoother", "Stream", "is_offline",
           "make_smoother", "register"]
