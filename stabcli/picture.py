"""A 4:2:0 picture kept in its planes, so a file is stabilized without leaving YUV.

Decoders hand out YUV 4:2:0 and H.264 encoders take it. Converting every frame
to BGR for the warp and back for the encoder moves 3 bytes a pixel through
two colour conversions and a three-channel warp; warping the planes moves 1.5
and converts nothing. The planes are views of PyAV frames: the decoded frame
is read where the decoder put it, and the warp writes straight into the frame
the encoder will take (``av.VideoFrame.from_ndarray`` alone cost 2.6-3.6 ms a
1080p frame). ``benchmarks/speed.py`` prints both paths. The stabilizer takes
either kind of frame and gives back the same kind.
"""

from __future__ import annotations

import av
import cv2
import numpy as np


def _plane_views(frame: av.VideoFrame) -> list[np.ndarray]:
    """Y, U, V of a yuv420p PyAV frame as (writable) numpy views, without their row padding."""
    w = frame.width
    widths = (w, (w + 1) // 2, (w + 1) // 2)
    views = []
    for plane, pw in zip(frame.planes, widths):
        rows = np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)
        views.append(rows[:plane.height, :pw])
    return views


class YUV420:
    """A picture as its Y (``h x w``), U and V (``h/2 x w/2``) planes; ``w`` and ``h`` even.

    ``frame``, when set, is the PyAV frame whose memory the planes are: the
    encoder takes it as it is.
    """

    def __init__(self, y: np.ndarray, u: np.ndarray, v: np.ndarray, frame: av.VideoFrame | None = None):
        h, w = y.shape
        if h % 2 or w % 2 or u.shape != (h // 2, w // 2) or v.shape != u.shape:
            raise ValueError(f"YUV420 needs even sides and half-size chroma, got Y {w}x{h}, "
                             f"U {u.shape[1]}x{u.shape[0]}, V {v.shape[1]}x{v.shape[0]}")
        self.y, self.u, self.v, self.frame = y, u, v, frame

    @classmethod
    def from_av(cls, frame: av.VideoFrame) -> YUV420:
        """Views of a ``yuv420p`` frame (converted first if it is in another format, e.g. full-range yuvj420p)."""
        if frame.format.name != "yuv420p":
            frame = frame.reformat(format="yuv420p")
        return cls(*_plane_views(frame), frame=frame)

    @classmethod
    def empty(cls, width: int, height: int) -> YUV420:
        """A new picture backed by a PyAV frame, ready for the encoder."""
        return cls.from_av(av.VideoFrame(width, height, "yuv420p"))

    @classmethod
    def from_packed(cls, data: np.ndarray) -> YUV420:
        """From one ``(3 h / 2) x w`` array (OpenCV's I420, PyAV's ``yuv420p`` ndarray layout)."""
        h, w = data.shape[0] * 2 // 3, data.shape[1]
        if data.shape[0] != h * 3 // 2 or h % 2 or w % 2:
            raise ValueError(f"a packed I420 picture has 3/2 h rows of w with h and w even, got {data.shape}")
        flat = np.ascontiguousarray(data).reshape(-1)
        n = (h // 2) * (w // 2)
        return cls(flat[:h * w].reshape(h, w), flat[h * w:h * w + n].reshape(h // 2, w // 2),
                   flat[h * w + n:h * w + 2 * n].reshape(h // 2, w // 2))

    @property
    def width(self) -> int:
        return self.y.shape[1]

    @property
    def height(self) -> int:
        return self.y.shape[0]

    @property
    def shape(self) -> tuple[int, int, int]:
        """As a BGR frame of the same picture would have it."""
        return (self.height, self.width, 3)

    def chroma(self) -> tuple[np.ndarray, np.ndarray]:
        return self.u, self.v

    def packed(self) -> np.ndarray:
        """The ``(3 h / 2) x w`` I420 array (a copy)."""
        return np.concatenate([self.y.reshape(-1), self.u.reshape(-1), self.v.reshape(-1)]).reshape(-1, self.width)

    def to_bgr(self) -> np.ndarray:
        return cv2.cvtColor(self.packed(), cv2.COLOR_YUV2BGR_I420)

    def to_av(self) -> av.VideoFrame:
        """A PyAV frame of this picture: its own frame when it has one (no copy)."""
        if self.frame is not None:
            return self.frame
        return av.VideoFrame.from_ndarray(self.packed(), format="yuv420p")


def chroma_warp(m: np.ndarray) -> np.ndarray:
    """The 2x3 warp of the half-size chroma planes that matches luma warp ``m``.

    Chroma sample ``c`` sits at luma position ``2 c + 0.5`` (centred siting), so
    the chroma map is ``S^-1 m S`` with ``S(c) = 2 c + 0.5``.
    """
    s = np.array([[2.0, 0.0, 0.5], [0.0, 2.0, 0.5], [0.0, 0.0, 1.0]])
    s_inv = np.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25], [0.0, 0.0, 1.0]])
    return (s_inv @ np.vstack([m, [0.0, 0.0, 1.0]]) @ s)[:2]


def warp_yuv420(frame: YUV420, m: np.ndarray, flags: int, border: int, out: YUV420 | None = None) -> YUV420:
    """Warp every plane of ``frame`` by the luma warp ``m`` (into ``out``, or a new encoder-ready picture)."""
    out = out or YUV420.empty(frame.width, frame.height)
    w, h = frame.width, frame.height
    cv2.warpAffine(frame.y, m, (w, h), dst=out.y, flags=flags, borderMode=border)
    mc = chroma_warp(m)
    for src, dst in zip(frame.chroma(), out.chroma()):
        cv2.warpAffine(src, mc, (w // 2, h // 2), dst=dst, flags=flags, borderMode=border)
    return out
