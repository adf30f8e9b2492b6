"""Apply a correction to a full-resolution frame, zoomed so no border shows."""

from __future__ import annotations

import cv2
import numpy as np

from ..config import Border, RenderConfig
from ..geometry import frame_warp
from ..picture import YUV420, warp_yuv420

_BORDER = {Border.BLACK: cv2.BORDER_CONSTANT, Border.REPLICATE: cv2.BORDER_REPLICATE,
           Border.REFLECT: cv2.BORDER_REFLECT}
_INTERP = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}


class Renderer:
    """Warps frames of one fixed size; reuses its output buffer when asked to."""

    def __init__(self, cfg: RenderConfig, size: tuple[int, int]):
        self.cfg = cfg
        self.size = size  # (width, height)
        self.zoom = cfg.zoom
        self._flags = _INTERP[cfg.interpolation]
        self._border = _BORDER[cfg.border]

    def warp(self, frame: np.ndarray | YUV420, correction: np.ndarray, out: np.ndarray | None = None,
             zoom: float | None = None) -> np.ndarray | YUV420:
        """Frame moved by ``correction`` (``[dx_px, dy_px, da_rad, ds_log]``) and zoomed (by ``zoom``
        when given: the adaptive crop's current value). A :class:`~stabcli.picture.YUV420`
        frame is warped plane by plane and comes back as one."""
        zoom = self.zoom if zoom is None else zoom
        if zoom == 1.0 and not np.any(correction):
            return frame if out is None else np.copyto(out, frame) or out
        m = frame_warp(correction, zoom, self.size)
        if isinstance(frame, YUV420):
            return warp_yuv420(frame, m, self._flags, self._border, out)
        return cv2.warpAffine(frame, m, self.size, dst=out, flags=self._flags, borderMode=self._border)
