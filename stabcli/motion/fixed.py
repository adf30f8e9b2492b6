"""Camera-fixed layers: parts of the picture that move with the camera, found from the tracks.

On-screen telemetry, a logo, a timestamp, a car's hood or a robot's own arm
stay still in the frame while the scene behind them shakes. Their corners
track as "no motion", and when they are many (a hood over half the frame) the
robust fit takes them for the scene and the stabilizer does nothing. The user
can name such a region (``--ignore``); this finds them without being told.

The evidence is per cell of a coarse grid over the analysis frame, over about
a second of frames. A frame counts only when the rest of the picture moves
like a shaking camera:

- the points that moved are fitted by one similarity, and its inliers spread
  over much of the frame and nearly across it (a shaking camera's view goes on
  past the frame; one walker, a passing car or a board swinging in front of a
  tripod does not reach that far);
- that motion shakes: over the window, its mean at the frame's corners is
  small against its spread (a steady pan, or a car crossing a tripod's view,
  is not shake; a roll about the centre is).

On such a frame a point is "fixed" evidence when it stayed put where the
scene's fit says it should have moved, and "scene" evidence when it moved with
the fit. A cell is masked when most of its recent evidence says fixed; a cell
whose points start moving with the scene again is released the same way.

What it cannot tell apart: a band across the whole frame that shakes in front
of a still camera looks exactly like a shaking scene seen between a telemetry
bar and a hood. ``--no-auto-ignore`` is for that camera.
"""

from __future__ import annotations

import cv2
import numpy as np


class FixedLayers:
    """Per-cell evidence that a part of the analysis frame is fixed to the camera.

    Parameters
    ----------
    cols, rows : int
        Grid over the analysis frame.
    memory : float
        Frames of memory of the evidence (about a second of video).

    Attributes
    ----------
    margin_px : float
        Analysis px around the masked cells also left out of the fit: a scene point just beside
        a layer has the layer's still edge in its LK window, which pulls its flow towards zero
        across the edge (0.2 px beside a hood's edge). About the LK window.

    Attributes
    ----------
    mask : (rows, cols) bool
        Cells found fixed to the camera; they and ``margin_px`` around them are left out.
    """

    #: Analysis px: a point that moved less than this stayed put (compression noise on a
    #: rendered overlay or a dashboard is a few hundredths of a pixel to a tenth).
    STILL_PX = 0.3
    #: Analysis px: the scene's fit must move a point at least this much for the point to
    #: tell anything (near the centre of a roll, the scene itself barely moves).
    MOVE_PX = 1.0
    #: Share of a cell's evidence that must say "fixed" for the cell to be masked.
    FIXED_SHARE = 0.75
    #: Evidence a cell needs before it can be masked, in point-frames, decayed (one point stuck
    #: for 8 frames, or 8 points for one): a logo's few corners give it in a few frames, a
    #: patch of sky whose odd corner sticks now and then does not (car_speedbumps).
    MIN_EVIDENCE = 8.0
    #: The scene's fit: at least this many inliers, their bounding box this share of the frame
    #: (the sky and road above a dashboard: half of it; a person waving: a fifth), and across
    #: this share of its width or height: corners are seldom found right at the frame's edges
    #: (a hovering drone's scene: 0.91 of the width, median; between a bar and a hood: 0.96),
    #: while a board 80 % of the width wide in front of a tripod spans 0.78.
    MIN_SCENE_POINTS = 12
    MIN_SCENE_AREA = 0.3
    MIN_SCENE_SPAN = 0.88
    #: Shake, not a pan: |mean motion| under this share of its RMS over the window.
    MAX_DRIFT_SHARE = 0.7
    #: At most this share of the frame is masked: the rest must be the scene.
    MAX_MASKED_SHARE = 0.6

    def __init__(self, cols: int = 16, rows: int = 12, memory: float = 30.0, margin_px: float = 8.0):
        self.cols, self.rows = cols, rows
        self.margin_px = margin_px
        m = margin_px
        self._offsets = np.array([[0.0, 0.0], [-m, -m], [m, -m], [-m, m], [m, m]])
        self._decay = 1.0 - 1.0 / memory
        self._fixed = np.zeros((rows, cols))
        self._scene = np.zeros((rows, cols))
        # Decayed sums of the scene's motion at the frame's four corners (an 8-vector, so a
        # roll counts as well as a shift) and of its squared length.
        self._m = np.zeros(8)
        self._m2 = 0.0
        self._w = 0.0
        self.mask = np.zeros((rows, cols), bool)

    @property
    def share(self) -> float:
        """Share of the frame found fixed to the camera."""
        return float(self.mask.mean())

    def _cells(self, pts: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        h, w = shape
        c = np.clip((pts[:, 0] * self.cols / w).astype(int), 0, self.cols - 1)
        r = np.clip((pts[:, 1] * self.rows / h).astype(int), 0, self.rows - 1)
        return r, c

    def masked(self, pts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """(N,) True where a point of ``pts`` (N, 2, finite analysis px) is left out of the fit:
        on a masked cell, or within ``margin_px`` of one."""
        if not self.mask.any() or not len(pts):
            return np.zeros(len(pts), bool)
        out = np.zeros(len(pts), bool)
        for d in self._offsets:
            r, c = self._cells(pts + d, shape)
            out |= self.mask[r, c]
        return out

    def suspected(self, pts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """(N,) True where a point of ``pts`` (N, 2) lies on a cell with half the evidence a mask
        needs, nearly all of it "fixed" (or on a masked cell): about to be found."""
        total = self._fixed + self._scene
        cells = (self._fixed >= self.MIN_EVIDENCE / 2) & (self._fixed >= self.FIXED_SHARE * total)
        if not cells.any() or not len(pts):
            return np.zeros(len(pts), bool)
        r, c = self._cells(pts, shape)
        return cells[r, c]

    def rects(self, shape: tuple[int, int], margin: bool = True) -> np.ndarray:
        """The masked cells as (K, 4) rectangles x, y, w, h in analysis px, grown by ``margin_px``
        (what the fit leaves out) unless ``margin`` is False (the layer itself)."""
        h, w = shape
        r, c = np.nonzero(self.mask)
        cw, ch = w / self.cols, h / self.rows
        m = self.margin_px if margin else 0.0
        return np.stack([c * cw - m, r * ch - m, np.full(len(r), cw + 2 * m), np.full(len(r), ch + 2 * m)], axis=1)

    @property
    def looking(self) -> bool:
        """The scene shakes like a camera (over the window): this frame's points are evidence."""
        if self._w < 3.0:
            return False
        mean = self._m / self._w
        rms2 = self._m2 / self._w
        return rms2 > self.MOVE_PX**2 and float(mean @ mean) < self.MAX_DRIFT_SHARE**2 * rms2

    def update(self, a: np.ndarray, b: np.ndarray, shape: tuple[int, int]) -> None:
        """Learn from one frame's tracks: ``a`` (N, 2) in the previous frame, ``b`` in this one."""
        for s in (self._fixed, self._scene, self._m):
            s *= self._decay
        self._m2 *= self._decay
        self._w *= self._decay
        moved = np.linalg.norm(b - a, axis=1)
        if not self.mask.any() and np.count_nonzero(moved < self.STILL_PX) < 2:
            return  # nothing stayed put and nothing is masked: nothing to learn (the usual frame)
        scene = self._scene_fit(a, b, moved, shape)
        if scene is not None:
            mat, along = scene
            self._learn_shake(mat, shape)
            if self.looking:
                expected = np.linalg.norm(a @ mat[:, :2].T + mat[:, 2] - a, axis=1)
                tells = expected >= self.MOVE_PX
                r, c = self._cells(a, shape)
                still, along = tells & (moved < self.STILL_PX), tells & along
                np.add.at(self._fixed, (r[still], c[still]), 1.0)
                np.add.at(self._scene, (r[along], c[along]), 1.0)
        self._update_mask()

    def _learn_shake(self, mat: np.ndarray, shape: tuple[int, int]) -> None:
        h, w = shape
        corners = np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])
        v = (corners @ mat[:, :2].T + mat[:, 2] - corners).ravel()
        self._m += v
        self._m2 += float(v @ v) / 4.0  # per corner, so MOVE_PX reads as one point's motion
        self._w += 1.0

    def _update_mask(self) -> None:
        total = self._fixed + self._scene
        mask = (total >= self.MIN_EVIDENCE) & (self._fixed >= self.FIXED_SHARE * total)
        self.mask = mask if mask.mean() <= self.MAX_MASKED_SHARE else np.zeros_like(mask)

    def _scene_fit(self, a: np.ndarray, b: np.ndarray, moved: np.ndarray, shape: tuple[int, int]):
        """The similarity of the points that moved, if they are the scene: (2x3, "moved with it" mask) or None."""
        moving = moved >= self.STILL_PX
        if moving.sum() < self.MIN_SCENE_POINTS:
            return None
        am, bm = a[moving], b[moving]
        mat, inl = cv2.estimateAffinePartial2D(am, bm, method=cv2.RANSAC, ransacReprojThreshold=1.0,
                                               maxIters=200, confidence=0.99, refineIters=0)
        if mat is None or inl is None:
            return None
        inl = inl.ravel().astype(bool)
        if inl.sum() < self.MIN_SCENE_POINTS:
            return None
        h, w = shape
        span = (am[inl].max(axis=0) - am[inl].min(axis=0)) / np.array([w, h])
        if span[0] * span[1] < self.MIN_SCENE_AREA or span.max() < self.MIN_SCENE_SPAN:
            return None
        # Moved with the fit, among all points (the still ones too), at the fit's threshold.
        err = np.linalg.norm(a @ mat[:, :2].T + mat[:, 2] - b, axis=1)
        return mat, err < 1.0
