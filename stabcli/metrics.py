"""Motion measured independently of the stabilizer, for tests and scores.

The stabilizer tracks corners with LK; these functions measure the picture's
global motion by dense intensity alignment instead: phase correlation
(Kuglin & Hines 1975) for a coarse start, refined by ECC (Evangelidis &
Psarakis 2008) to a Euclidean motion. Different method, different failure
modes, so a test built on them cannot pass just because both sides share a
bug. (Phase correlation alone is biased by up to 25 % at sub-pixel shifts.)
"""

from __future__ import annotations

import cv2
import numpy as np


def align(prev: np.ndarray, curr: np.ndarray, win: np.ndarray) -> tuple[float, float, float]:
    """Motion from ``prev`` to ``curr`` (float32 gray): dx, dy of the picture centre (px), angle (rad)."""
    (dx, dy), _ = cv2.phaseCorrelate(prev, curr, win)
    warp = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-5)
    try:
        _, warp = cv2.findTransformECC(prev, curr, warp, cv2.MOTION_EUCLIDEAN, criteria, None, 3)
    except cv2.error:
        return dx, dy, 0.0  # ECC did not converge (blank or cut): keep the coarse shift
    h, w = prev.shape
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    moved = warp[:, :2] @ c + warp[:, 2] - c
    return float(moved[0]), float(moved[1]), float(np.arctan2(warp[1, 0], warp[0, 0]))


class CentreShifts:
    """Motion of the picture centre from frame to frame, fed one gray frame at a time (constant memory).

    Only the centre of each frame is compared (``border`` trimmed from each
    side) so that a moving frame edge does not take part; at most ``width``
    pixels wide, the motion given in full-resolution pixels.
    """

    def __init__(self, width: int = 320, border: float = 0.15):
        self.width, self.border = width, border
        self._prev = None
        self._win = None

    def push(self, gray: np.ndarray) -> tuple[float, float, float] | None:
        """``(dx_px, dy_px, da_rad)`` from the previous frame to ``gray``; None for the first frame."""
        h, w = gray.shape
        y0, x0 = int(h * self.border), int(w * self.border)
        g = gray[y0:h - y0, x0:w - x0]
        size = metered_size(g.shape[1], g.shape[0], self.width)
        sx, sy = g.shape[1] / size[0], g.shape[0] / size[1]
        if size != (g.shape[1], g.shape[0]):
            g = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
        g = g.astype(np.float32)
        if self._win is None:
            self._win = cv2.createHanningWindow(g.shape[::-1], cv2.CV_32F)
        prev, self._prev = self._prev, g
        if prev is None:
            return None
        dx, dy, da = align(prev, g, self._win)
        return dx * sx, dy * sy, da


#: Fewest pixels a side of the measured picture keeps: the phase correlation's window needs two,
#: and a side of a few pixels holds no motion worth the name.
MIN_METERED_SIDE = 8


def metered_size(w: int, h: int, width: int) -> tuple[int, int]:
    """(width, height) a ``w`` x ``h`` centre is measured at: at most ``width`` wide, same shape.

    A side the shrink would take below :data:`MIN_METERED_SIDE` (a 2000x8
    strip made 320x1) keeps that many pixels, or all it has: the motion is
    then scaled back per axis.
    """
    if w <= width:
        return w, h
    return width, max(min(h, MIN_METERED_SIDE), round(h * width / w))


def gray_of(frame: np.ndarray) -> np.ndarray:
    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def frame_shifts(frames, width: int = 320, border: float = 0.15) -> np.ndarray:
    """Frame-to-frame translation (N-1, 2) of the picture centre, in full-resolution pixels (:class:`CentreShifts`)."""
    meter = CentreShifts(width, border)
    moves = (meter.push(gray_of(f)) for f in frames)
    return np.array([m[:2] for m in moves if m is not None], dtype=np.float64).reshape(-1, 2)


def highpass_residual(path: np.ndarray, fps: float, cutoff_s: float = 0.2) -> np.ndarray:
    """``path`` minus its Gaussian low-pass (sigma ``cutoff_s`` seconds): the jitter."""
    sigma = max(cutoff_s * fps, 0.5)
    radius = int(3 * sigma)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    padded = np.pad(path, ((radius, radius), (0, 0)), mode="edge")
    low = np.stack([np.convolve(padded[:, i], k, mode="valid") for i in range(path.shape[1])], axis=1)
    return path - low


def trimmed_jitter(path: np.ndarray, fps: float, cutoff_s: float = 0.2, trim: int = 5) -> np.ndarray:
    """:func:`highpass_residual` of ``path`` without ``trim`` frames at each end (the low-pass is one-sided there)."""
    res = highpass_residual(path, fps, cutoff_s)
    if len(res) > 2 * trim + 2:
        res = res[trim:-trim]
    return res


def jitter_px(frames, fps: float, cutoff_s: float = 0.2, trim: int = 5) -> float:
    """RMS high-frequency camera motion of a clip, in pixels (x and y together).

    The path is the running sum of phase-correlation shifts; its Gaussian
    low-pass (the intended motion) is removed and the rest is the jitter.
    ``trim`` frames at each end are ignored (the low-pass is one-sided there).
    """
    shifts = frame_shifts(frames)
    res = trimmed_jitter(np.vstack([[0.0, 0.0], np.cumsum(shifts, axis=0)]), fps, cutoff_s, trim)
    return float(np.sqrt((res**2).sum(axis=1).mean()))
