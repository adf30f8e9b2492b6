"""Score a stabilized video against its input with the standard metrics.

Every number is measured on the pictures by the project's independent
motion estimate (phase correlation refined by ECC, see
:mod:`stabcli.metrics`), never taken from the stabilizer's own trace, so any
stabilizer's output can be scored the same way, and a bug shared by the
stabilizer and its score cannot hide.

Frames are compared by position (frame i of the output against frame i of
the input), which holds for stabcli and for ffmpeg's vid.stab and deshake:
all keep the frame count. Both files are decoded once, side by side, in
constant memory.

Metrics (the first three after Liu et al. 2013, "Bundled camera paths for
video stabilization", SIGGRAPH):

stability (0..1, higher is steadier)
    For each axis of the output's measured frame-to-frame motion (dx, dy
    in pixels, d angle in radians): the share of its spectral energy in
    the five lowest non-zero frequencies, ``sum |X_k|^2 for k = 1..5``
    over ``sum |X_k|^2 for k = 1..N/2`` with ``X = rfft(motion)`` (bins
    2..6 counting DC as bin 1; DC excluded from both). Shake is broadband,
    a deliberate camera move lives in the lowest bins. ``stability`` is
    the *mean* over the translation axes x and y; ``stability_x``,
    ``stability_y`` and ``stability_angle`` are reported apart. Not the
    minimum over all three as in Liu et al.: the ratio is blind to
    amplitude, so an axis that hardly moves (the roll of a tripod, or of a
    well-stabilized clip) is scored on its measurement noise alone, and a
    minimum would then report that noise instead of the picture.
    The five bins span ``5 / duration`` Hz (1.7 Hz for 3 s, 0.6 Hz for
    8 s), so the score falls as clips get longer: compare the scores of
    one clip (input against output, or stabilizer against stabilizer),
    not scores of clips of different lengths.
cropping_ratio (1.0 = nothing cropped, 0.9 = 10 % zoom)
    The area scale ``sqrt(|det A|)`` of the affine ``A`` that maps output
    pixel positions to input pixel positions (ECC, ``MOTION_AFFINE``,
    coarse to fine, on every ``sample_every``-th frame pair), i.e.
    ``1 / zoom`` of the input -> output transform; mean over the sampled
    frames whose fit registered them (final ECC correlation >= 0.95: a
    dark or blank frame can end in a wild fit that is no property of the
    video; ``pairs_fitted`` counts the fits kept).
distortion (1.0 = none)
    Ratio of the smaller to the larger singular value of that ``A``'s
    2x2 part (anisotropic scale or shear; a similarity gives 1.0); the
    minimum over the sampled frames, i.e. the worst frame.
itf_psnr_db (higher is steadier)
    Inter-frame transformation fidelity: mean PSNR between consecutive
    output frames, on the luma (``cv2.COLOR_BGR2GRAY``) at full size,
    ``10 log10(255^2 / MSE)``; identical frames count as 100 dB.
jitter_px
    RMS of the high-frequency part of the output's measured camera path
    (x and y together, Gaussian high-pass with sigma 0.2 s, 5 frames
    trimmed at each end): exactly :func:`stabcli.metrics.jitter_px`.
jitter_deg
    The same for the measured angle path, in degrees.
black_border_share (fraction, 0 = no border added)
    Share of the pixels in the outer ring of the output (2 % of the height
    at top and bottom, 2 % of the width at left and right) whose largest
    channel is below 12, minus the same share for the input frame (black
    bars already in the source are not the stabilizer's), floored at 0 per
    frame, mean over all frames. A crop that zooms a dark edge out of view
    removes no border the stabilizer drew, so it does not earn a negative
    share that would hide a border drawn in other frames.

The ``input_*`` entries are the same single-clip metrics for the input,
so one call shows before and after. Scoring a clip against itself gives
cropping 1.0, distortion 1.0 and black border 0 (a negative control).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .errors import StabError
from .io import open_source
from .io.sources import SourceOptions
from .metrics import CentreShifts, gray_of, trimmed_jitter

#: Pixels whose largest channel is below this count as black (H.264 lifts pure black to ~1-4).
BLACK_MAX = 12
RING_SHARE = 0.02
#: A fit whose ECC correlation ends below this did not register the frames (a dark
#: or blank frame, a scene the crop moved out of): it says nothing about crop or distortion.
MIN_FIT_CC = 0.95
LOW_BINS = 5  # bins 1..5 (the 2nd to 6th, counting DC)
PSNR_CAP_DB = 100.0
CUTOFF_S = 0.2  # as stabcli.metrics.jitter_px
TRIM = 5


class ClipMeter:
    """Single-clip measurements, fed one frame at a time in constant memory.

    Motion is measured like :func:`stabcli.metrics.frame_shifts`: the centre
    of each frame (``border`` trimmed from each side), at most ``width``
    pixels wide, in full-resolution pixels.
    """

    def __init__(self, width: int = 320, border: float = 0.15):
        self._shifts = CentreShifts(width, border)
        self._prev_luma = None
        self.motion: list[tuple[float, float, float]] = []  # (dx_px, dy_px, da_rad) per frame pair
        self.psnr_db: list[float] = []
        self.ring_black: list[float] = []

    def push(self, img: np.ndarray) -> None:
        luma = gray_of(img)
        self.ring_black.append(ring_black_share(img))
        if self._prev_luma is not None:
            self.psnr_db.append(psnr_db(self._prev_luma, luma))
        self._prev_luma = luma
        move = self._shifts.push(luma)
        if move is not None:
            self.motion.append(move)

    def result(self, fps: float) -> dict:
        m = np.array(self.motion, np.float64).reshape(-1, 3)
        path = np.vstack([np.zeros((1, 3)), np.cumsum(m, axis=0)])
        res = trimmed_jitter(path, fps, CUTOFF_S, TRIM)
        st = [stability_score(m[:, i]) for i in range(3)]
        return {
            "stability": float(np.mean(st[:2])),
            "stability_x": st[0], "stability_y": st[1], "stability_angle": st[2],
            "itf_psnr_db": float(np.mean(self.psnr_db)) if self.psnr_db else float("nan"),
            "jitter_px": float(np.sqrt((res[:, :2] ** 2).sum(axis=1).mean())) if len(res) else float("nan"),
            "jitter_deg": float(np.degrees(np.sqrt((res[:, 2] ** 2).mean()))) if len(res) else float("nan"),
            "ring_black_share": float(np.mean(self.ring_black)) if self.ring_black else float("nan"),
        }


def stability_score(motion: np.ndarray, low_bins: int = LOW_BINS) -> float:
    """Share of a motion signal's energy in its ``low_bins`` lowest non-zero frequencies (0..1).

    ``motion`` is one axis of the frame-to-frame motion. NaN when the
    signal is too short to have more than ``low_bins`` frequencies, or has
    no energy at all besides its mean.
    """
    motion = np.asarray(motion, np.float64)
    energy = np.abs(np.fft.rfft(motion)) ** 2
    energy = energy[1:]  # DC: the mean motion (a steady pan) says nothing about shake
    total = float(energy.sum())
    if len(energy) <= low_bins or total <= 0:
        return float("nan")
    return float(energy[:low_bins].sum() / total)


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR between two 8-bit images of the same size, in dB (capped at 100 dB for identical ones)."""
    mse = cv2.norm(a, b, cv2.NORM_L2SQR) / a.size
    if mse <= 0:
        return PSNR_CAP_DB
    return min(PSNR_CAP_DB, 10.0 * math.log10(255.0**2 / mse))


def ring_black_share(img: np.ndarray, share: float = RING_SHARE, thr: int = BLACK_MAX) -> float:
    """Share of the outer ring (``share`` of each side) whose largest channel is below ``thr``."""
    h, w = img.shape[:2]
    by, bx = max(1, round(h * share)), max(1, round(w * share))
    # The four strips only: a max over channels of the whole frame cost more than the ECC.
    strips = (img[:by], img[h - by:], img[by:h - by, :bx], img[by:h - by, w - bx:])
    n_black = n_ring = 0
    for s in strips:
        peak = s if s.ndim == 2 else s.max(axis=2)
        n_black += int(np.count_nonzero(peak < thr))
        n_ring += peak.size
    return n_black / n_ring if n_ring else 0.0


def fit_affine(output_img: np.ndarray, input_img: np.ndarray, width: int = 320, levels: int = 3) -> np.ndarray | None:
    """Affine 2x3 ``A`` with ``input(A @ p) ~ output(p)``: output pixel positions -> input positions.

    ECC (``MOTION_AFFINE``) coarse to fine over ``levels`` halvings of a
    ``width``-pixel-wide copy (at most four times as tall); pixels of the output that are black (a border
    the stabilizer added) are left out of the fit. Returns ``None`` when
    ECC does not converge, or ends with a correlation below ``MIN_FIT_CC``
    (the frames were not registered). Translations are in pixels of the ``width`` copy
    (only the 2x2 part is used by the scores, and it has no unit).
    """
    def gray(img):
        g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        # ``width`` wide, and at most four times that tall: made 320 wide, an 8x2000 strip was
        # 320x80000, and its ECC took 7 s a frame.
        s = min(width / g.shape[1], 4 * width / g.shape[0])
        return cv2.resize(g, (max(8, round(g.shape[1] * s)), max(8, round(g.shape[0] * s))),
                          interpolation=cv2.INTER_AREA)

    out_g, in_g = gray(output_img), gray(input_img)
    if in_g.shape != out_g.shape:
        in_g = cv2.resize(in_g, out_g.shape[::-1], interpolation=cv2.INTER_AREA)
    mask = (out_g >= BLACK_MAX).astype(np.uint8)
    warp = np.eye(2, 3, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 80, 1e-6)
    for lvl in reversed(range(levels)):
        f = 0.5**lvl
        size = (max(8, round(out_g.shape[1] * f)), max(8, round(out_g.shape[0] * f)))
        t = cv2.resize(out_g, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        i = cv2.resize(in_g, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        m = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
        w = warp.copy()
        w[:, 2] *= f
        try:
            cc, w = cv2.findTransformECC(t, i, w, cv2.MOTION_AFFINE, criteria, m, 3)
        except cv2.error:
            return None
        w[:, 2] /= f
        warp = w
    if cc < MIN_FIT_CC:
        return None
    return warp.astype(np.float64)


def crop_and_distortion(a: np.ndarray) -> tuple[float, float]:
    """(area scale ``sqrt|det|``, singular-value ratio min/max) of a 2x3 affine's 2x2 part."""
    sv = np.linalg.svd(a[:, :2], compute_uv=False)
    return float(math.sqrt(abs(sv[0] * sv[1]))), float(sv[1] / sv[0]) if sv[0] > 0 else float("nan")


def _frames(spec: str):
    src = open_source(spec, SourceOptions(copy_audio=False))
    return src, (f.image for f in src)


def score_pair(input_path: str, output_path: str, max_frames: int | None = None, sample_every: int = 5) -> dict:
    """Score ``output_path`` (stabilized) against ``input_path`` (its source).

    Parameters
    ----------
    input_path, output_path : str
        Video files (anything FFmpeg reads) with frames in correspondence.
    max_frames : int, optional
        Compare only the first N frames.
    sample_every : int
        Fit the input -> output transform (cropping, distortion) on every
        n-th frame pair; the other metrics use every frame.

    Returns
    -------
    dict
        ``frames``, ``fps``, ``frames_differ`` (True when one file has more
        frames than the other), ``pairs_fitted``, and the metrics defined
        in the module docstring: ``stability``, ``stability_x``,
        ``stability_y``, ``stability_angle``, ``itf_psnr_db``,
        ``jitter_px``, ``jitter_deg`` of the output, the same with an
        ``input_`` prefix for the input, ``cropping_ratio``,
        ``distortion`` and ``black_border_share``.

    Raises
    ------
    StabError
        A file is missing or not a video, or the frame sizes differ.
    """
    src_in, frames_in = _frames(input_path)
    try:
        src_out, frames_out = _frames(output_path)
    except BaseException:
        src_in.close()
        raise
    try:
        (wi, hi), (wo, ho) = (src_in.info.width, src_in.info.height), (src_out.info.width, src_out.info.height)
        # An odd side lost to 4:2:0 is the same picture; anything more is not comparable by position.
        if abs(wi - wo) > 2 or abs(hi - ho) > 2:
            raise StabError(f"{output_path}: frame size {wo}x{ho} differs from the input's {wi}x{hi}")
        w, h = min(wi, wo), min(hi, ho)
        fps = src_out.info.fps or src_in.info.fps or 30.0
        meter_in, meter_out = ClipMeter(), ClipMeter()
        crops, distortions = [], []
        n = 0
        ended_together = True
        for a in frames_in:
            if max_frames is not None and n >= max_frames:
                break
            b = next(frames_out, None)
            if b is None:
                ended_together = False
                break
            a, b = a[:h, :w], b[:h, :w]
            meter_in.push(a)
            meter_out.push(b)
            if n % sample_every == 0:
                fit = fit_affine(b, a)
                if fit is not None:
                    c, d = crop_and_distortion(fit)
                    crops.append(c)
                    distortions.append(d)
            n += 1
        else:  # the input ran out: the output should have too
            ended_together = next(frames_out, None) is None
    finally:
        src_in.close()
        src_out.close()
    if n < 2:
        raise StabError(f"{output_path}: fewer than 2 frames to compare")
    out, inp = meter_out.result(fps), meter_in.result(fps)
    result = {"frames": n, "fps": float(fps), "frames_differ": not ended_together, "pairs_fitted": len(crops)}
    result.update({k: v for k, v in out.items() if k != "ring_black_share"})
    result.update({f"input_{k}": v for k, v in inp.items() if k != "ring_black_share"})
    result["cropping_ratio"] = float(np.mean(crops)) if crops else float("nan")
    result["distortion"] = float(np.min(distortions)) if distortions else float("nan")
    added = np.maximum(0.0, np.subtract(meter_out.ring_black, meter_in.ring_black))
    result["black_border_share"] = float(added.mean()) if len(added) else float("nan")
    return result
