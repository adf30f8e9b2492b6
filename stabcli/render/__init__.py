"""Warp, crop/zoom and border policy."""

from .warp import Renderer

__all__ = ["Renderer"]
