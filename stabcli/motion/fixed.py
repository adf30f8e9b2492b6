"""Camera-fixed layers: parts of the picture that move with the camera, found from the tracks.

On-screen telemetry, a logo, a timestamp, a car's dashboard or a robot's own
arm stay still in the frame while the scene behind them shakes. Their corners
track as "no motion", and when they are many (a dashboard over half the frame)
the robust fit takes them for the scene and the stabilizer does nothing. The
user can name such a region (``--ignore``); this finds them without being told.

The evidence is per cell of a coarse grid over the analysis frame, over about
a second of frames. A frame counts only when the rest of the picture moves
like a shaking camera:

- the points that moved are fitted by one similarity, and its inliers spread
  over much of the frame and across it from edge to edge (one walker, a
  passing car or a big sign swinging in front of a tripod is not the scene);
- that motion shakes: over the window its mean is small against its spread
  (a constant pan, or a car crossing a tripod's view, is not taken as shake,
  so a tripod's still background is never called camera-fixed because
  something moves in front of it).

On such a frame a point is camera-fixed evidence when it stayed put where the
scene's fit says it should have moved, and scene evidence when it moved with
the fit. A cell is masked when most of its recent evidence says fixed; a cell
whose points start moving with the scene again is released the same way.
Masked cells are left out of the motion fit, but their points are still
tracked so the evidence goes on.
"""

from __future__ import annotations

import cv2
import numpy as np


class FixedLayers:
    """Per-cell evidence that a part of the analysis frame is fixed to the camera.

    Parameters
    ----------
    cols, rows : grid over the analysis frame.
    memory : frames of memory of the evidence (about a second of video).
    """

    #: Analysis px: a point that moved less than this stayed put (compression noise on a
    #: rendered overlay or a dashboard is a few hundredths of a pixel to a tenth).
    STILL_PX = 0.3
    #: Analysis px: the scene's fit must move a point at least this much for the point to
    #: tell anything (near the centre of a roll, the scene itself barely moves).
    MOVE_PX = 1.0
    #: Share of a cell's evidence that must say "fixed" for the cell to be masked.
    FIXED_SHARE = 0.75
    #: Evidence (points, decayed) a cell needs before it can be masked: a logo gives that in a
    #: few frames; a patch of sky whose odd corner sticks does not (car_speedbumps).
    MIN_EVIDENCE = 8.0
    #: The scene's fit: at least this many inliers, their bounding box this share of the
    #: frame (the sky and road above a dashboard: half of it; a person waving: a fifth)
    #: and across it from edge to edge one way or the other. A shaking camera's view goes on
    #: past the frame's edges; a big rigid thing swinging in front of a tripod does not.
    MIN_SCENE_POINTS = 12
    MIN_SCENE_AREA = 0.3
    MIN_SCENE_SPAN = 0.8
    #: Shake, not a pan: |mean motion| under this share of its RMS over the window.
    MAX_DRIFT_SHARE = 0.7
    #: At most this share of the grid is masked: the rest must be the scene.
    MAX_MASKED_SHARE = 0.6

    def __init__(self, cols: int = 16, rows: int = 12, memory: float = 30.0):
        self.cols, self.rows = cols, rows
        self._decay = 1.0 - 1.0 / memory
        self._fixed = np.zeros((rows, cols))
        self._scene = np.zeros((rows, cols))
        # Decayed sums of the scene's motion (vector) and of its squared length.
        self._m = np.zeros(2)
        self._m2 = 0.0
        self._w = 0.0
        self.mask = np.zeros((rows, cols), bool)
        # The mask grown by one cell: what the fit leaves out (see update).
        self._out = self.mask

    def _cells(self, pts: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        h, w = shape
        c = np.clip((pts[:, 0] * self.cols / w).astype(int), 0, self.cols - 1)
        r = np.clip((pts[:, 1] * self.rows / h).astype(int), 0, self.rows - 1)
        return r, c

    def masked(self, pts: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """(N,) True where a point of ``pts`` (N, 2, analysis px) is left out: on a masked cell or beside one."""
        if not self.mask.any() or not len(pts):
            return np.zeros(len(pts), bool)
        r, c = self._cells(pts, shape)
        return self._out[r, c]

    def rects(self, shape: tuple[int, int], grown: bool = True) -> np.ndarray:
        """Cells as (K, 4) rectangles x, y, w, h in analysis px: those left out (see :meth:`masked`),
        or with ``grown=False`` only the masked ones (the layer itself, for overlays)."""
        if not self.mask.any():
            return np.empty((0, 4))
        h, w = shape
        r, c = np.nonzero(self._out if grown else self.mask)
        cw, ch = w / self.cols, h / self.rows
        return np.stack([c * cw, r * ch, np.full(len(r), cw), np.full(len(r), ch)], axis=1)

    def update(self, a: np.ndarray, b: np.ndarray, shape: tuple[int, int]) -> None:
        """Learn from one frame's tracks: ``a`` (N, 2) in the previous frame, ``b`` in this one."""
        self._fixed *= self._decay
        self._scene *= self._decay
        self._m *= self._decay
        self._m2 *= self._decay
        self._w *= self._decay
        moved = np.linalg.norm(b - a, axis=1)
        if not self.mask.any() and np.count_nonzero(moved < self.STILL_PX) < 2:
            return  # nothing stayed put and nothing is masked: nothing to learn (the usual frame)
        scene = self._scene_fit(a, b, moved, shape)
        if scene is not None:
            mat, inl = scene
            pred = a @ mat[:, :2].T + mat[:, 2]
            expected = np.linalg.norm(pred - a, axis=1)
            tells = expected >= self.MOVE_PX
            # The scene's motion at the frame centre, for the shake test.
            centre = np.array([shape[1] / 2.0, shape[0] / 2.0])
            v = centre @ mat[:, :2].T + mat[:, 2] - centre
            self._m += v
            self._m2 += float(v @ v)
            self._w += 1.0
            if self._shaking():
                r, c = self._cells(a, shape)
                still = tells & (moved < self.STILL_PX)
                along = tells & inl
                np.add.at(self._fixed, (r[still], c[still]), 1.0)
                np.add.at(self._scene, (r[along], c[along]), 1.0)
        total = self._fixed + self._scene
        mask = (total >= self.MIN_EVIDENCE) & (self._fixed >= self.FIXED_SHARE * total)
        self.mask = mask if mask.mean() <= self.MAX_MASKED_SHARE else np.zeros_like(mask)
        # Scene points just beside a layer are left out too: their LK window sees the layer's
        # still edges, which pull their flow towards zero across the edge (0.2 px on a hood's).
        self._out = cv2.dilate(self.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) \
            if self.mask.any() else self.mask

    @property
    def looking(self) -> bool:
        """The scene shakes like a camera: points that stay put are worth watching."""
        return self._shaking()

    def _shaking(self) -> bool:
        if self._w < 3.0:
            return False
        mean = self._m / self._w
        rms2 = self._m2 / self._w
        return rms2 > self.MOVE_PX**2 and float(mean @ mean) < self.MAX_DRIFT_SHARE**2 * rms2

    def _scene_fit(self, a: np.ndarray, b: np.ndarray, moved: np.ndarray, shape: tuple[int, int]):
        """The similarity of the points that moved, if they are the scene: (2x3, inlier mask) or None."""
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
        span = am[inl].max(axis=0) - am[inl].min(axis=0)
        if span[0] * span[1] < self.MIN_SCENE_AREA * w * h or max(span[0] / w, span[1] / h) < self.MIN_SCENE_SPAN:
            return None
        # Inliers among all points (the still ones too), at the fit's threshold.
        err = np.linalg.norm(a @ mat[:, :2].T + mat[:, 2] - b, axis=1)
        return mat, err < 1.0
