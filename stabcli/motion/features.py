"""Shi-Tomasi corners spread over the frame by a grid of buckets."""

from __future__ import annotations

import cv2
import numpy as np

from ..config import FeatureConfig


def in_rects(pts: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """(N,) True where a point of ``pts`` (N, 2) lies in one of ``rects`` (K, 4: x, y, w, h)."""
    if not len(rects) or not len(pts):
        return np.zeros(len(pts), bool)
    x, y = pts[:, 0, None], pts[:, 1, None]
    r = rects[None]
    return ((x >= r[..., 0]) & (x < r[..., 0] + r[..., 2]) & (y >= r[..., 1]) & (y < r[..., 1] + r[..., 3])).any(1)


def detect_bucketed(gray: np.ndarray, cfg: FeatureConfig, existing: np.ndarray | None = None,
                    ignore: np.ndarray | None = None, avoid: np.ndarray | None = None) -> np.ndarray:
    """Detect up to ``cfg.max_corners`` corners, at most an equal share per grid cell.

    Shi & Tomasi (1994) "Good features to track". A single call over the whole
    frame lets one textured object (foliage, a checkered shirt) take every
    corner, and then that object's motion is taken for the camera's; a quota
    per cell keeps the fit anchored across the whole scene.

    Parameters
    ----------
    gray : (H, W) uint8 analysis image.
    cfg : feature parameters.
    existing : (N, 1, 2) float32 points already tracked; new corners avoid them
        and the quota counts them.
    ignore : (K, 4) rectangles (x, y, w, h, analysis pixels) where no corner is taken.
    avoid : (M, 1, 2) float32 points new corners keep away from, without counting in the
        quota (points tracked for another purpose: ``stabcli.motion.fixed``).

    Returns
    -------
    (M, 1, 2) float32 array of new corners (may be empty).
    """
    h, w = gray.shape
    mask = np.full((h, w), 255, np.uint8)
    for x, y, rw, rh in (ignore if ignore is not None else ()):
        mask[max(0, int(y)):max(0, int(np.ceil(y + rh))), max(0, int(x)):max(0, int(np.ceil(x + rw)))] = 0
    per_cell = max(1, cfg.max_corners // (cfg.grid_cols * cfg.grid_rows))
    counts = np.zeros((cfg.grid_rows, cfg.grid_cols), np.int32)
    r = max(1, int(cfg.min_distance_px))
    for x, y in (avoid.reshape(-1, 2) if avoid is not None else ()):
        cv2.circle(mask, (int(x), int(y)), r, 0, -1)
    if existing is not None and len(existing):
        pts = existing.reshape(-1, 2)
        for x, y in pts:
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
        cols = np.clip((pts[:, 0] * cfg.grid_cols / w).astype(int), 0, cfg.grid_cols - 1)
        rows = np.clip((pts[:, 1] * cfg.grid_rows / h).astype(int), 0, cfg.grid_rows - 1)
        np.add.at(counts, (rows, cols), 1)
    found = []
    xs = np.linspace(0, w, cfg.grid_cols + 1).astype(int)
    ys = np.linspace(0, h, cfg.grid_rows + 1).astype(int)
    for i in range(cfg.grid_rows):
        for j in range(cfg.grid_cols):
            want = per_cell - counts[i, j]
            if want <= 0:
                continue
            y0, y1, x0, x1 = ys[i], ys[i + 1], xs[j], xs[j + 1]
            corners = cv2.goodFeaturesToTrack(
                gray[y0:y1, x0:x1],
                maxCorners=int(want),
                qualityLevel=cfg.quality_level,
                minDistance=cfg.min_distance_px,
                mask=mask[y0:y1, x0:x1],
                blockSize=cfg.block_size,
            )
            if corners is not None:
                corners[:, 0, 0] += x0
                corners[:, 0, 1] += y0
                found.append(corners)
    if not found:
        return np.empty((0, 1, 2), np.float32)
    return np.concatenate(found).astype(np.float32)
