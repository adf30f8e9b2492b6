"""stabcli: frame-by-frame video stabilization for live feeds and files.

The names below are loaded on first use, so the command-line entry
(:mod:`stabcli.entry`) can take charge of signals and standard streams
before OpenCV, FFmpeg and NumPy are imported (a Ctrl-C during those imports
is then one line, not a traceback).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "Stabilizer": "pipeline", "stabilize_frames": "pipeline", "FrameRecord": "trace",
    "StabilizerConfig": "config", "FeatureConfig": "config", "MotionConfig": "config", "MotionModel": "config",
    "SmoothingConfig": "config", "RenderConfig": "config", "Border": "config",
    "PlannedStabilizer": "offline", "stabilize_two_pass": "offline", "stabilize_file": "job",
}

__all__ = ["Stabilizer", "stabilize_frames", "PlannedStabilizer", "stabilize_two_pass", "stabilize_file",
           "StabilizerConfig", "FeatureConfig", "MotionConfig",
           "MotionModel", "SmoothingConfig", "RenderConfig", "Border", "FrameRecord", "__version__"]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'stabcli' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
