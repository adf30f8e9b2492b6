"""Pyramidal Lucas-Kanade tracking and a robust similarity fit, frame to frame.

Bouguet (2001) "Pyramidal implementation of the Lucas Kanade feature
tracker"; Kalal, Mikolajczyk & Matas (2010) for the forward-backward check;
Fischler & Bolles (1981) RANSAC. Every failure is returned as a value with a
reason (and a fallback motion), never raised: a blank frame, a cut or a
violent jolt must not stop a live feed.
"""

from __future__ import annotations

import copy

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..config import FeatureConfig, MotionConfig, MotionModel
from ..geometry import matrix_to_params, shear
from .features import detect_bucketed, in_rects
from .fixed import FixedLayers

ZERO = np.zeros(4)


@dataclass(frozen=True)
class MotionEstimate:
    """Motion from the previous frame to this one.

    ``params`` is ``[dx_px, dy_px, da_rad, ds_log]`` in full-resolution,
    centred coordinates (see :mod:`stabcli.geometry`). When ``failure`` is
    set, ``params`` holds the fallback that was used instead (``method``
    says which) and the failure is counted in the run summary.
    """

    params: np.ndarray
    method: str  # "lk", "phase" (translation from phase correlation), "hold" (zero motion), "first"
    features: int = 0
    tracked: int = 0
    inliers: int = 0
    failure: str | None = None
    scene_cut: bool = False
    #: With ``estimate(..., keep_tracks=True)``: the points the fit used, in full-resolution
    #: pixels: (previous (N, 2), current (N, 2), inlier mask (N,)); None otherwise.
    tracks: tuple | None = field(default=None, repr=False, compare=False)
    #: Share of the frame found fixed to the camera (stabcli.motion.fixed) and left out of the fit.
    fixed_share: float = 0.0
    #: With ``keep_tracks``: those cells, (K, 4) x, y, w, h in full-resolution pixels (overlays).
    fixed_rects: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def ok(self) -> bool:
        return self.failure is None


def similarity_lsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares similarity 2x3 mapping points ``a`` onto ``b`` (N x 2 each, N >= 2)."""
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    a0, b0 = a - ma, b - mb
    norm = float((a0**2).sum()) or 1e-9
    c = float((a0 * b0).sum()) / norm
    s = float((a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0]).sum()) / norm
    r = np.array([[c, -s], [s, c]])
    return np.hstack([r, (mb - r @ ma)[:, None]])


def _homography_fit(ac: np.ndarray, bc: np.ndarray, m, size: tuple[int, int]):
    """RANSAC homography (centred points): (similarity of its inliers, inlier mask, failure or None)."""
    hmat, inl = cv2.findHomography(ac, bc, cv2.RANSAC, m.ransac_threshold_px, maxIters=2000, confidence=0.995)
    if hmat is None or inl is None or abs(hmat[2, 2]) < 1e-9:
        return None, None, "robust fit found no consensus"
    hmat = hmat / hmat[2, 2]
    hw, hh = (size[0] - 1) / 2.0, (size[1] - 1) / 2.0
    corners = np.array([[-hw, -hh], [hw, -hh], [-hw, hh], [hw, hh]])
    persp = np.abs(corners @ hmat[2, :2])
    if persp.max() > m.max_perspective or np.linalg.det(hmat[:2, :2]) <= 0:
        return None, None, f"implausible perspective {persp.max():.2f}"
    keep = inl.ravel().astype(bool)
    if keep.sum() < 2:
        return None, None, "robust fit found no consensus"
    return similarity_lsq(ac[keep], bc[keep]), inl, None


def analysis_gray(frame: np.ndarray, width: int) -> tuple[np.ndarray, float]:
    """Grayscale copy at about ``width`` px wide and the full/analysis scale factor."""
    gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    if w <= width:
        return gray, 1.0
    scale = w / width
    small = cv2.resize(gray, (width, max(8, round(h / scale))), interpolation=cv2.INTER_AREA)
    return small, w / small.shape[1]


def _carried(*groups: np.ndarray) -> np.ndarray:
    """Points (N, 2) as OpenCV tracks them, (N, 1, 2) float32."""
    return np.concatenate([g.reshape(-1, 2) for g in groups]).astype(np.float32).reshape(-1, 1, 2)


def _stayed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(b - a, axis=1) < FixedLayers.STILL_PX


def _fit_motion(pts: np.ndarray, mat: np.ndarray, w: int, h: int, vector: bool = False) -> np.ndarray:
    """Where the fit ``mat`` (centred coordinates) moves ``pts`` (N, 2): the shift, or its length."""
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    shift = (pts - centre) @ mat[:, :2].T + mat[:, 2] - (pts - centre)
    return shift if vector else np.linalg.norm(shift, axis=1)


def _merge(kept: np.ndarray, offered: np.ndarray, min_px: float = 1.0) -> np.ndarray:
    """``kept`` then the ``offered`` points not within ``min_px`` of one already there (no twins)."""
    if not len(offered) or not len(kept):
        return np.concatenate([kept, offered])
    d = np.linalg.norm(offered[:, None] - kept[None], axis=2).min(axis=1)
    return np.concatenate([kept, offered[d >= min_px]])


def _hist(gray: np.ndarray) -> np.ndarray:
    hist = cv2.calcHist([gray], [0], None, [32], [0, 256])
    return cv2.normalize(hist, hist).flatten()


class MotionEstimator:
    """Stateful estimator: feed analysis frames in order, get one estimate each."""

    #: Standard deviation (grey levels) under which a frame has nothing to track.
    BLANK_STD = 3.0
    #: Histogram correlation under which two frames are different scenes.
    CUT_HIST_CORR = 0.5
    #: Phase-correlation peak strength under which its shift is not trusted.
    PHASE_MIN_RESPONSE = 0.08
    #: Inlier share under which the fit is checked against phase correlation: with
    #: blur or two motion layers (a dashboard and the road) RANSAC can settle on
    #: a small wrong consensus.
    WEAK_CONSENSUS = 0.5
    #: Disagreement (analysis px) beyond which the dense estimate wins.
    CROSS_CHECK_PX = 3.0

    def __init__(self, features: FeatureConfig | None = None, motion: MotionConfig | None = None):
        self.fcfg = features or FeatureConfig()
        self.mcfg = motion or MotionConfig()
        self._prev: np.ndarray | None = None
        self._prev_hist: np.ndarray | None = None
        self._pts = np.empty((0, 1, 2), np.float32)
        # Points tracked but left out of the fit (a camera-fixed layer, or maybe one).
        self._watch = np.empty((0, 1, 2), np.float32)
        self._lk = dict(
            winSize=(self.mcfg.lk_window_px, self.mcfg.lk_window_px),
            maxLevel=self.mcfg.lk_levels,
            criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03),
        )
        self._hann: np.ndarray | None = None
        # The points the current frame's fit used, analysis pixels (see MotionEstimate.tracks).
        self._tracks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._prev_std = 0.0
        # --ignore rectangles, input pixels; converted to analysis pixels per frame.
        self._ignore_px = np.array(self.fcfg.ignore_px, np.float64).reshape(-1, 4)
        self._ignore = self._ignore_px
        self.fixed = self._new_layers()

    def _new_layers(self) -> FixedLayers | None:
        # The margin (FixedLayers.margin_px): the LK window and a little more. Half the window
        # would do at the finest pyramid level, but the coarser levels see further: on
        # tests/test_camera_fixed.py's hood clip a margin of 8 px reduced the jitter 16x, 15 px
        # 23x (the clean clip 30x), from the 20th frame on.
        return FixedLayers(margin_px=self.mcfg.lk_window_px + 4) if self.fcfg.auto_ignore else None

    @property
    def points(self) -> np.ndarray:
        """Corners currently tracked, (N, 2) analysis pixels (for overlays)."""
        return self._pts.reshape(-1, 2)

    def snapshot(self) -> dict:
        """What :meth:`restore` needs to undo one :meth:`estimate` that raised.

        The estimator's attributes are replaced, never changed in place, except
        the camera-fixed layers' (small arrays, copied).
        """
        state = dict(self.__dict__)
        if self.fixed is not None:
            state["fixed"] = copy.deepcopy(self.fixed)
        return state

    def restore(self, state: dict) -> None:
        """Back to a :meth:`snapshot`: as if the frames since had never been given."""
        self.__dict__.clear()
        self.__dict__.update(state)

    def estimate(self, gray: np.ndarray, scale: float = 1.0, keep_tracks: bool = False) -> MotionEstimate:
        """Motion from the previous frame to ``gray``.

        ``scale`` converts analysis pixels to full-resolution pixels. With
        ``keep_tracks`` the estimate carries the points its fit used (overlays).
        """
        self._tracks = None
        est = self._estimate(gray, scale)
        if self.fixed is not None and self.fixed.mask.any():
            rects = self.fixed.rects(gray.shape, margin=False) * scale if keep_tracks else None
            est = replace(est, fixed_share=self.fixed.share, fixed_rects=rects)
        if keep_tracks and self._tracks is not None:
            a, b, inl = self._tracks
            est = replace(est, tracks=(a * scale, b * scale, inl.copy()))
        return est

    def _estimate(self, gray: np.ndarray, scale: float) -> MotionEstimate:
        prev, self._prev = self._prev, gray
        self._ignore = self._ignore_px / scale
        hist = _hist(gray)
        prev_hist, self._prev_hist = self._prev_hist, hist
        # Once per frame, by OpenCV: numpy's std() converts the picture to float64 first
        # (two of them cost 10 % of a 1080p frame's work).
        std = float(cv2.meanStdDev(gray)[1][0, 0])
        prev_std, self._prev_std = self._prev_std, std
        if prev is None:
            self._reseed(gray, keep=False)
            return MotionEstimate(ZERO, "first", features=len(self._pts))
        if gray.shape != prev.shape:
            self._forget()
            self.fixed = self._new_layers()
            self._reseed(gray, keep=False)
            return MotionEstimate(ZERO, "hold", failure="frame size changed", scene_cut=True)
        if std < self.BLANK_STD:
            self._forget()
            return MotionEstimate(ZERO, "hold", failure="blank or featureless frame")
        if prev_std < self.BLANK_STD:
            self._reseed(gray, keep=False)
            return MotionEstimate(ZERO, "hold", failure="previous frame blank")
        is_cut = float(cv2.compareHist(prev_hist, hist, cv2.HISTCMP_CORREL)) < self.CUT_HIST_CORR

        if len(self._pts) < max(self.mcfg.min_inliers, 8):
            self._reseed(prev, keep=False)
        n_feat = len(self._pts)
        est = self._track_and_fit(prev, gray, scale, n_feat)
        if est.ok and est.tracked and est.inliers < self.WEAK_CONSENSUS * est.tracked:
            est = self._cross_check(prev, gray, scale, est)
        if est.failure is not None:
            if is_cut:
                est = MotionEstimate(ZERO, "hold", n_feat, est.tracked, est.inliers, "scene cut", scene_cut=True)
            else:
                est = self._phase_fallback(prev, gray, scale, est)
        # Carry the surviving points on and top them up where the frame thinned out.
        if len(self._pts) < self.fcfg.reseed_ratio * self.fcfg.max_corners:
            self._reseed(gray, keep=True)
        return est

    def _reseed(self, gray: np.ndarray, keep: bool) -> None:
        existing = self._pts if keep else None
        ignore, avoid = self._ignore, None
        if self.fixed is not None and self.fixed.mask.any():
            # No new corners on a found layer (the fit would leave them out) nor on a watched
            # point; watched points do not fill a cell's quota, so the scene's corners come back.
            ignore = np.concatenate([ignore, self.fixed.rects(gray.shape)])
            avoid = self._watch
        new = detect_bucketed(gray, self.fcfg, existing, ignore, avoid)
        self._pts = np.concatenate([existing, new]) if keep and len(existing) else new

    def _forget(self) -> None:
        self._pts = np.empty((0, 1, 2), np.float32)
        self._watch = np.empty((0, 1, 2), np.float32)

    def _carry(self, fit: tuple, out: tuple, watched: tuple, mat, w: int, h: int) -> None:
        """Set the points to track into the next frame: the fit's and the watched ones.

        ``fit``, ``out`` and ``watched`` are (previous, current) point pairs (N x 2 each): the
        points the fit kept, its outliers, and the points watched so far; ``mat`` is the fit
        (centred coordinates) or None. Watched points are tracked but never fitted. While no
        layer is found, watching is pure observation: the points that stayed put (a logo's
        corners, which the fit drops as outliers) are watched so their evidence can gather,
        and the fit's points are what they would be without the detection. On a cell about to
        be found (``FixedLayers.suspected``) or found, the fit's points that stayed put where
        the fit moved the scene by a pixel or more are watched too (the RANSAC threshold lets a
        layer's points in when the shake is small, and they bias the fit; leaving them out
        early also lets the scene's points, which the layer's consensus would drop, come back
        at the next re-seed). Once a layer is found, a watched point that moved with the fit,
        off the layer, goes back into it. At most half the corner count is watched, so the
        cost per frame stays bounded.
        """
        (fa, fb), (oa, ob), (wa, wb) = fit, out, watched
        if self.fixed is None:
            self._pts = _carried(fb)
            return
        shape, found = (h, w), self.fixed.mask.any()
        on_layer, stayed = self.fixed.masked(wb, shape), _stayed(wa, wb)
        keep_fit, back = np.ones(len(fb), bool), np.zeros(len(wb), bool)
        if mat is not None:
            suspect = self.fixed.suspected(fb, shape)
            if suspect.any():
                keep_fit = ~(suspect & _stayed(fa, fb) & (_fit_motion(fa, mat, w, h) >= FixedLayers.MOVE_PX))
        if found and mat is not None and len(wb):
            err = np.linalg.norm(wa + _fit_motion(wa, mat, w, h, vector=True) - wb, axis=1)
            back = ~on_layer & ~stayed & (err < self.mcfg.ransac_threshold_px)
        kept = wb[(on_layer | stayed) & ~back]
        offered = np.concatenate([ob[self.fixed.masked(ob, shape) | _stayed(oa, ob)], fb[~keep_fit]])
        self._pts = _carried(fb[keep_fit], wb[back])
        self._watch = _carried(_merge(kept, offered)[: self.fcfg.max_corners // 2])

    def _track_and_fit(self, prev: np.ndarray, curr: np.ndarray, scale: float, n_feat: int) -> MotionEstimate:
        m = self.mcfg
        p0 = self._pts
        if len(p0) < m.min_inliers:
            self._forget()
            return MotionEstimate(ZERO, "hold", n_feat, failure=f"only {len(p0)} features")
        n_fit = len(p0)
        # The watched points (see _carry) ride along in the same LK call: LK tracks each point
        # on its own, so they change nothing for the others.
        p0 = np.concatenate([p0, self._watch]) if len(self._watch) else p0
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, curr, p0, None, **self._lk)
        good = st.ravel() == 1
        if m.backward_check:
            p0r, st_b, _ = cv2.calcOpticalFlowPyrLK(curr, prev, p1, None, **self._lk)
            fb = np.linalg.norm((p0 - p0r).reshape(-1, 2), axis=1)
            good &= (st_b.ravel() == 1) & (fb < m.fb_max_error_px)
        h, w = curr.shape
        inside = (p1[:, 0, 0] >= 0) & (p1[:, 0, 0] < w) & (p1[:, 0, 1] >= 0) & (p1[:, 0, 1] < h)
        good &= inside
        # A point that wandered into a camera-fixed region stops counting.
        good &= ~in_rects(p1.reshape(-1, 2), self._ignore)
        p0, p1 = p0.reshape(-1, 2), p1.reshape(-1, 2)
        in_fit = np.arange(len(p0)) < n_fit
        if self.fixed is not None:
            self.fixed.update(p0[good], p1[good], curr.shape)
            in_fit[good] &= ~self.fixed.masked(p1[good], curr.shape)
        watched = good & ~in_fit
        a, b = p0[good & in_fit], p1[good & in_fit]
        n_tr = len(a)

        def held(failure: str) -> MotionEstimate:
            # No fit: every tracked point goes on (as without the detection), the watched ones too.
            self._carry((a, b), (a[:0], b[:0]), (p0[watched], p1[watched]), None, w, h)
            return MotionEstimate(ZERO, "hold", n_feat, n_tr, failure=failure)

        if n_tr < m.min_inliers:
            return held(f"only {n_tr} points tracked")
        centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0], np.float32)
        ac, bc = a - centre, b - centre
        if m.model is MotionModel.HOMOGRAPHY:
            mat, inl, why = _homography_fit(ac, bc, m, (w, h))
            if why:
                return held(why)
        else:
            fit = cv2.estimateAffine2D if m.model is MotionModel.AFFINE else cv2.estimateAffinePartial2D
            mat, inl = fit(ac, bc, method=cv2.RANSAC, ransacReprojThreshold=m.ransac_threshold_px,
                           maxIters=2000, confidence=0.995, refineIters=10)
        if mat is None or inl is None:
            return held("robust fit found no consensus")
        inl = inl.ravel().astype(bool)
        n_in = int(inl.sum())
        self._tracks = (a, b, inl)
        # Keep only inliers: outliers sit on movers and would drag the next fit. The outliers
        # that stayed put are watched: they may be a layer fixed to the camera (a logo).
        self._carry((a[inl], b[inl]), (a[~inl], b[~inl]), (p0[watched], p1[watched]), mat, w, h)
        if n_in < m.min_inliers:
            return MotionEstimate(ZERO, "hold", n_feat, n_tr, n_in, failure=f"only {n_in} inliers")
        p = matrix_to_params(mat)
        if abs(p[3]) > math.log1p(m.max_scale_change):
            return MotionEstimate(ZERO, "hold", n_feat, n_tr, n_in, failure=f"implausible zoom {math.exp(p[3]):.2f}x")
        if m.model is MotionModel.AFFINE and shear(mat) > m.max_shear:
            return MotionEstimate(ZERO, "hold", n_feat, n_tr, n_in, failure=f"implausible shear {shear(mat):.2f}")
        if m.model is MotionModel.TRANSLATION:
            d = np.median(bc[inl] - ac[inl], axis=0)
            p = np.array([d[0], d[1], 0.0, 0.0])
        elif m.model is MotionModel.RIGID:
            p[3] = 0.0
        p[:2] *= scale
        return MotionEstimate(p, "lk", n_feat, n_tr, n_in)

    def _phase(self, prev: np.ndarray, curr: np.ndarray) -> tuple[float, float, float]:
        if self._hann is None or self._hann.shape != curr.shape:
            self._hann = cv2.createHanningWindow(curr.shape[::-1], cv2.CV_32F)
        (sx, sy), resp = cv2.phaseCorrelate(prev.astype(np.float32), curr.astype(np.float32), self._hann)
        return sx, sy, resp

    def _cross_check(self, prev: np.ndarray, curr: np.ndarray, scale: float, lk: MotionEstimate) -> MotionEstimate:
        """A weak LK consensus that the whole picture contradicts gives way to the picture."""
        sx, sy, resp = self._phase(prev, curr)
        dx, dy = lk.params[0] / scale, lk.params[1] / scale
        if resp >= self.PHASE_MIN_RESPONSE and np.hypot(sx - dx, sy - dy) > self.CROSS_CHECK_PX:
            self._reseed(curr, keep=False)
            return MotionEstimate(np.array([sx * scale, sy * scale, 0.0, 0.0]), "phase", lk.features, lk.tracked,
                                  lk.inliers, failure=f"weak consensus ({lk.inliers}/{lk.tracked}) contradicted")
        return lk

    def _phase_fallback(self, prev: np.ndarray, curr: np.ndarray, scale: float, lk: MotionEstimate) -> MotionEstimate:
        """Translation by phase correlation when tracking fails (blur, jolts)."""
        sx, sy, resp = self._phase(prev, curr)
        h, w = curr.shape
        if resp >= self.PHASE_MIN_RESPONSE and abs(sx) < w / 3 and abs(sy) < h / 3:
            self._reseed(curr, keep=False)
            return MotionEstimate(np.array([sx * scale, sy * scale, 0.0, 0.0]), "phase",
                                  lk.features, lk.tracked, lk.inliers, failure=lk.failure)
        return lk
