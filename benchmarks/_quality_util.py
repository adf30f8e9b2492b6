"""Helpers for benchmarks/quality.py: clip discovery, cutting, ffmpeg baselines, scoring, traces.

Nothing here imports from stabcli except the independent metric
(:func:`stabcli.metrics.jitter_px`), so the scores do not depend on the
stabilizer's own motion estimate.
"""

from __future__ import annotations

import csv
import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from fractions import Fraction

import av
import numpy as np

from stabcli.metrics import jitter_px

#: Extensions counted as videos in the shared clip folder.
VIDEO_EXTS = (".mp4", ".mkv", ".avi", ".mov", ".m4v", ".webm", ".ts", ".mts", ".y4m", ".mpg", ".mpeg", ".flv")
#: Ring width (share of each side) and darkness threshold of the black-border score.
RING_SHARE = 0.02
BLACK_MAX = 12


def find_clips(folder: str, exts: tuple[str, ...] = VIDEO_EXTS) -> list[str]:
    if not os.path.isdir(folder):
        return []
    out = []
    for name in sorted(os.listdir(folder)):
        p = os.path.join(folder, name)
        if os.path.isfile(p) and not name.startswith(".") and name.lower().endswith(exts):
            out.append(p)
    return out


def probe(path: str) -> dict:
    """Width, height, fps (as PyAV / stabcli see it) and declared frame count."""
    with av.open(path) as c:
        v = c.streams.video[0]
        rate = v.average_rate or v.guessed_rate or v.base_rate
        fps = float(rate) if rate else 30.0
        if not (0 < fps < 1000):
            fps = 30.0
        return {"width": v.codec_context.width, "height": v.codec_context.height, "fps": fps,
                "frames": v.frames or None, "pix_fmt": str(v.codec_context.pix_fmt)}


def cut_clip(src: str, dst: str, max_frames: int) -> int:
    """First ``max_frames`` frames of ``src`` into ``dst`` (x264 lossless, source pixel format, no audio)."""
    with av.open(src) as ic:
        iv = ic.streams.video[0]
        iv.thread_type = "AUTO"
        rate = iv.average_rate or iv.guessed_rate or Fraction(30)
        pix = str(iv.codec_context.pix_fmt)
        supported = {f.name for f in av.codec.Codec("libx264", "w").video_formats}
        if pix not in supported:
            pix = "yuv444p"
        with av.open(dst, "w") as oc:
            rate = Fraction(rate).limit_denominator(1001)
            ov = oc.add_stream("libx264", rate=rate)
            tb = 1 / rate
            ov.width, ov.height = iv.codec_context.width, iv.codec_context.height
            ov.pix_fmt = pix
            ov.options = {"qp": "0", "preset": "ultrafast"}
            n = 0
            for f in ic.decode(iv):
                if n >= max_frames:
                    break
                f = f.reformat(format=pix) if str(f.format.name) != pix else f
                f.pts = n
                f.time_base = tb
                for pkt in ov.encode(f):
                    oc.mux(pkt)
                n += 1
            for pkt in ov.encode(None):
                oc.mux(pkt)
    return n


# --------------------------------------------------------------------- scoring

@dataclass
class Score:
    jitter_px: float
    black_share: float  # mean share of the outer ring that is black, 0..1
    frames: int
    width: int
    height: int


def ring_black_share(img: np.ndarray, share: float = RING_SHARE, thr: int = BLACK_MAX) -> float:
    """Share of the outer ring (``share`` of the height top and bottom, of the width left and right) that is black.

    Black: every channel below ``thr``. Only the four strips are looked at.
    """
    h, w = img.shape[:2]
    by, bx = max(1, round(share * h)), max(1, round(share * w))
    strips = (img[:by], img[h - by:], img[by:h - by, :bx], img[by:h - by, w - bx:])
    n_black = 0
    for s in strips:
        n_black += int(np.count_nonzero((s < thr).all(axis=-1) if s.ndim == 3 else s < thr))
    n_ring = 2 * by * w + 2 * (h - 2 * by) * bx
    return n_black / n_ring


def score_video(path: str, fps: float, max_frames: int | None = None) -> Score:
    """Decode ``path`` with PyAV (bgr24, full size) once; jitter (stabcli.metrics) and black-border share."""
    black: list[float] = []
    shape = [0, 0]

    def frames():
        with av.open(path) as c:
            v = c.streams.video[0]
            v.thread_type = "AUTO"
            n = 0
            for f in c.decode(v):
                if max_frames is not None and n >= max_frames:
                    break
                img = f.to_ndarray(format="bgr24")
                shape[:] = [img.shape[1], img.shape[0]]
                black.append(ring_black_share(img))
                n += 1
                yield img

    j = jitter_px(frames(), fps)
    return Score(j, float(np.mean(black)) if black else float("nan"), len(black), shape[0], shape[1])


# ------------------------------------------------------------- ffmpeg baselines

def have_ffmpeg() -> bool:
    return shutil.which("ffmpeg") is not None


def ffmpeg_filters() -> set[str]:
    try:
        out = subprocess.run(["ffmpeg", "-hide_banner", "-filters"], capture_output=True, text=True, timeout=30).stdout
    except Exception:
        return set()
    names = set()
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2:
            names.add(parts[1])
    return names


ENCODE = ["-an", "-c:v", "libx264", "-crf", "20", "-preset", "veryfast", "-pix_fmt", "yuv420p"]


def _ffmpeg(args: list[str], loglevel: str = "error") -> str:
    cmd = ["ffmpeg", "-nostdin", "-hide_banner", "-v", loglevel, "-y", *args]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"ffmpeg exited {p.returncode}: {' '.join(cmd)}\n{p.stderr.strip()[-2000:]}")
    return p.stderr


def _filter_path(p: str) -> str:
    """Escape a path for use as a filter option value."""
    return p.replace("\\", "\\\\").replace(":", "\\:").replace("'", "\\'").replace(",", "\\,")


#: libvidstab 1.1 aborts on 4:4:4 input (``vsFrameAllocate: Assertion `fi->planes==1' failed``,
#: e.g. the yuvj444p phone clips), so both passes see 4:2:0; a no-op for 4:2:0 sources.
VIDSTAB_PRE = "format=yuv420p,"


def run_vidstab(inp: str, out: str, trf: str, crop_percent: float | None = None) -> tuple[float, float]:
    """vid.stab two-pass, default settings; returns (wall seconds of both passes, output magnification).

    The defaults include ``optzoom=1``: a static zoom just large enough that no
    border shows, which vid.stab logs as ``Final zoom: P`` (percent). With
    ``crop_percent`` the zoom is fixed instead (``optzoom=0:zoom=P``) to the
    magnification of that crop, stabcli's ``1 / (1 - crop)``: both tools at one crop.
    """
    t0 = time.perf_counter()
    _ffmpeg(["-i", inp, "-vf", f"{VIDSTAB_PRE}vidstabdetect=result={_filter_path(trf)}", "-f", "null", "-"])
    opts = f"input={_filter_path(trf)}"
    if crop_percent is not None:
        zoom = 1.0 / (1.0 - crop_percent / 100.0)
        opts += f":optzoom=0:zoom={100.0 * (zoom - 1.0):.4f}"
    log = _ffmpeg(["-i", inp, "-vf", f"{VIDSTAB_PRE}vidstabtransform={opts}", *ENCODE, out], loglevel="info")
    secs = time.perf_counter() - t0
    if crop_percent is not None:
        return secs, 1.0 / (1.0 - crop_percent / 100.0)
    m = re.findall(r"Final zoom:\s*(-?[0-9.]+)", log)
    return secs, (1.0 + float(m[-1]) / 100.0) if m else float("nan")


def run_deshake(inp: str, out: str) -> tuple[float, float]:
    """ffmpeg deshake with its defaults (edge=mirror, no zoom): (wall seconds, magnification 1)."""
    t0 = time.perf_counter()
    _ffmpeg(["-i", inp, "-vf", "deshake", *ENCODE, out])
    return time.perf_counter() - t0, 1.0


# ------------------------------------------------------------------ the trace

@dataclass
class TraceSummary:
    frames: int = 0
    limited: int = 0
    limit_factor_mean: float = 1.0  # over limited frames
    limit_factor_min: float = 1.0
    failures: int = 0
    methods: dict = field(default_factory=dict)
    inliers_median: float = 0.0
    inliers_p10: float = 0.0
    corr_mean_px: float = 0.0
    corr_max_px: float = 0.0
    # Trace-based view of what stabcli itself believes (its own LK motion, not the metric):
    raw_hf_px: float = 0.0  # RMS high-pass of the raw path (x, y)
    shown_hf_px: float = 0.0  # RMS high-pass of the shown path raw + correction (x, y)
    shown_hf_limited_px: float = 0.0  # same, counted on limited frames only
    shown_hf_free_px: float = 0.0  # same, on unlimited frames only
    worst_segments: list = field(default_factory=list)  # [(start_s, end_s, limited frames)]


def _hp(path: np.ndarray, fps: float) -> np.ndarray:
    from stabcli.metrics import highpass_residual

    return highpass_residual(path, fps)


def summarize_trace(records: list, fps: float) -> TraceSummary:
    s = TraceSummary()
    if not records:
        return s
    s.frames = len(records)
    lf = np.array([r.limit_factor for r in records])
    lim = lf < 1.0
    s.limited = int(lim.sum())
    if s.limited:
        s.limit_factor_mean = float(lf[lim].mean())
        s.limit_factor_min = float(lf[lim].min())
    s.failures = sum(1 for r in records if r.failure)
    meth: dict[str, int] = {}
    for r in records:
        key = r.method + ("!" if r.failure else "")
        meth[key] = meth.get(key, 0) + 1
    s.methods = meth
    inl = np.array([r.inliers for r in records[1:]] or [0])
    s.inliers_median = float(np.median(inl))
    s.inliers_p10 = float(np.percentile(inl, 10))
    corr = np.array([np.hypot(r.correction[0], r.correction[1]) for r in records])
    s.corr_mean_px, s.corr_max_px = float(corr.mean()), float(corr.max())
    raw = np.array([r.raw_path[:2] for r in records])
    shown = raw + np.array([r.correction[:2] for r in records])
    if len(raw) > 12:
        hr, hs = _hp(raw, fps)[5:-5], _hp(shown, fps)[5:-5]
        l5 = lim[5:-5]
        s.raw_hf_px = float(np.sqrt((hr**2).sum(1).mean()))
        s.shown_hf_px = float(np.sqrt((hs**2).sum(1).mean()))
        if l5.any():
            s.shown_hf_limited_px = float(np.sqrt((hs[l5] ** 2).sum(1).mean()))
        if (~l5).any():
            s.shown_hf_free_px = float(np.sqrt((hs[~l5] ** 2).sum(1).mean()))
    # Runs of limited frames (gaps of < 5 frames merged), longest first.
    segs = []
    i = 0
    n = len(lim)
    while i < n:
        if lim[i]:
            j = i
            last = i
            while j < n and j - last < 5:
                if lim[j]:
                    last = j
                j += 1
            segs.append((records[i].time_s, records[last].time_s, int(lim[i:last + 1].sum())))
            i = last + 1
        else:
            i += 1
    s.worst_segments = sorted(segs, key=lambda t: -t[2])[:3]
    return s


TRACE_FIELDS = ["index", "time_s", "motion_dx", "motion_dy", "motion_da", "motion_ds", "raw_x", "raw_y",
                "smooth_x", "smooth_y", "corr_x", "corr_y", "corr_a", "corr_s", "limit_factor", "gain_x",
                "innov_x", "innov_y", "features", "tracked", "inliers", "method", "failure", "scene_cut"]


def write_trace_csv(path: str, records: list) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRACE_FIELDS)
        for r in records:
            w.writerow([r.index, f"{r.time_s:.4f}", *(f"{v:.4f}" for v in r.motion), f"{r.raw_path[0]:.3f}",
                        f"{r.raw_path[1]:.3f}", f"{r.smoothed_path[0]:.3f}", f"{r.smoothed_path[1]:.3f}",
                        *(f"{v:.5f}" for v in r.correction), f"{r.limit_factor:.4f}", f"{r.gain[0]:.4f}",
                        f"{r.innovation[0]:.3f}", f"{r.innovation[1]:.3f}", r.features, r.tracked, r.inliers,
                        r.method, r.failure or "", int(r.scene_cut)])
