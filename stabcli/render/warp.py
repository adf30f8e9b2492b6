"""Apply a correction to a full-resolution frame, zoomed so no border shows."""

from __future__ import annotations

import sys

import av
import cv2
import numpy as np

from ..config import Border, RenderConfig
from ..geometry import frame_warp
from ..picture import YUV420, warp_yuv420

_BORDER = {Border.BLACK: cv2.BORDER_CONSTANT, Border.REPLICATE: cv2.BORDER_REPLICATE,
           Border.REFLECT: cv2.BORDER_REFLECT}
_INTERP = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}


#: Output pictures a renderer keeps for reuse (the encoder's queue and a tap hold a few at once).
POOL_SIZE = 4


class _Outputs:
    """Output pictures reused once nothing outside the pool holds them.

    A fresh 720p picture is 1.4 MB of memory the kernel maps page by page as
    the warp first writes it (about 140 page faults a frame): 0.3 ms of the
    warp's 1.7 at the median and 1 ms at the p99 (on one core). A picture is
    reused only when its reference count says the pool alone holds it
    (CPython's counts: a kept output, one of its planes or a view of it all
    count), so an output the caller, a tap or the writer's queue still has is
    never written over; the encoder has copied a frame by the time it lets it
    go. With every pooled picture held, a new one is made and not pooled.
    """

    def __init__(self, make):
        self._make = make
        self._pool: list = []

    def take(self):
        pool = self._pool
        for i in range(len(pool)):
            if sys.getrefcount(pool[i]) == 2:  # the list's reference and the argument's
                return pool[i]
        item = self._make()
        if len(pool) < POOL_SIZE:
            pool.append(item)
        return item


class Renderer:
    """Warps frames of one fixed size, into output pictures it reuses once they are let go."""

    def __init__(self, cfg: RenderConfig, size: tuple[int, int]):
        self.cfg = cfg
        self.size = size  # (width, height)
        self.zoom = cfg.zoom
        self._flags = _INTERP[cfg.interpolation]
        self._border = _BORDER[cfg.border]
        w, h = size
        # A planar output is kept as its PyAV frame (the YUV420 and its planes refer to it);
        # a BGR output per channel count (a BGR or a grey frame).
        self._planar = _Outputs(lambda: av.VideoFrame(w, h, "yuv420p"))
        self._packed: dict[tuple, _Outputs] = {}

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
            if out is None and (frame.width, frame.height) == self.size:
                out = YUV420.from_av(self._planar.take())
            return warp_yuv420(frame, m, self._flags, self._border, out)
        if out is None and frame.shape[1::-1] == self.size and frame.dtype == np.uint8:
            shape = frame.shape
            pool = self._packed.get(shape)
            if pool is None:
                pool = self._packed[shape] = _Outputs(lambda: np.empty(shape, np.uint8))
            out = pool.take()
        return cv2.warpAffine(frame, m, self.size, dst=out, flags=self._flags, borderMode=self._border)
