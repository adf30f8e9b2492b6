"""A 4:2:0 picture kept in its planes, so a file is stabilized without leaving YUV.

Decoders hand out YUV 4:2:0 and H.264 encoders take it. Converting every frame
to BGR for the warp and back for the encoder moves 3 bytes a pixel through
two colour conversions and a three-channel warp; warping the planes moves 1.5
and converts nothing (``benchmarks/speed.py`` prints both paths). The
stabilizer takes either kind of frame and gives back the same kind.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class YUV420:
    """One ``(3 h / 2) x w`` uint8 array: the Y plane, then U, then V (PyAV's ``yuv420p`` ndarray layout).

    ``w`` and ``h`` are even.
    """

    data: np.ndarray

    @classmethod
    def empty(cls, width: int, height: int) -> YUV420:
        return cls(np.empty((height * 3 // 2, width), np.uint8))

    @property
    def width(self) -> int:
        return self.data.shape[1]

    @property
    def height(self) -> int:
        return self.data.shape[0] * 2 // 3

    @property
    def shape(self) -> tuple[int, int, int]:
        """As a BGR frame of the same picture would have it."""
        return (self.height, self.width, 3)

    @property
    def y(self) -> np.ndarray:
        return self.data[:self.height]

    def chroma(self) -> tuple[np.ndarray, np.ndarray]:
        """U and V as ``h/2 x w/2`` views of ``data`` (flat runs of it: with ``h/2`` odd they split a row)."""
        h, w = self.height, self.width
        flat = self.data.reshape(-1)  # a view: data is contiguous
        n = (h // 2) * (w // 2)
        return flat[h * w:h * w + n].reshape(h // 2, w // 2), flat[h * w + n:].reshape(h // 2, w // 2)

    def to_bgr(self) -> np.ndarray:
        return cv2.cvtColor(self.data, cv2.COLOR_YUV2BGR_I420)


def chroma_warp(m: np.ndarray) -> np.ndarray:
    """The 2x3 warp of the half-size chroma planes that matches luma warp ``m``.

    Chroma sample ``c`` sits at luma position ``2 c + 0.5`` (centred siting), so
    the chroma map is ``S^-1 m S`` with ``S(c) = 2 c + 0.5``.
    """
    s = np.array([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]])
    s_inv = np.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25], [0.0, 0.0, 1.0]])
    return (s_inv @ np.vstack([m, [0.0, 0.0, 1.0]]) @ s)[:2]


def warp_yuv420(frame: YUV420, m: np.ndarray, flags: int, border: int, out: YUV420 | None = None) -> YUV420:
    """Warp every plane of ``frame`` by the luma warp ``m``."""
    out = out or YUV420.empty(frame.width, frame.height)
    w, h = frame.width, frame.height
    cv2.warpAffine(frame.y, m, (w, h), dst=out.y, flags=flags, borderMode=border)
    mc = chroma_warp(m)
    for src, dst in zip(frame.chroma(), out.chroma()):
        cv2.warpAffine(src, mc, (w // 2, h // 2), dst=dst, flags=flags, borderMode=border)
    return out
