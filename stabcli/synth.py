"""Shaky clips with known camera motion, rendered from an image a dependency ships.

Used by the tests, the benchmarks and ``scripts/make_samples.py``. The scene
is matplotlib's ``grace_hopper.jpg`` mirrored into a larger canvas with
deterministic shapes over it, so corners cover the whole frame; a virtual
camera moves over it along a path with a chosen pan and hand-shake, and
every frame carries sensor noise.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import numpy as np


def scene_image() -> np.ndarray:
    """The base photo (BGR) shipped inside matplotlib's package data."""
    import matplotlib

    path = os.path.join(matplotlib.get_data_path(), "sample_data", "grace_hopper.jpg")
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:  # pragma: no cover - matplotlib always ships it
        raise RuntimeError(f"cannot read {path}")
    return img


def make_canvas(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A textured BGR canvas of the given size with no near-black pixels."""
    base = scene_image()
    tile = np.vstack([np.hstack([base, base[:, ::-1]]), np.hstack([base[::-1], base[::-1, ::-1]])])
    # The same detail per frame at any size: the mirrored tile spans ~ half the canvas.
    f = max(width, height) / 2.0 / max(tile.shape[:2])
    tile = cv2.resize(tile, (max(8, round(tile.shape[1] * f)), max(8, round(tile.shape[0] * f))),
                      interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)
    reps = (math.ceil(height / tile.shape[0]), math.ceil(width / tile.shape[1]))
    canvas = np.tile(tile, (reps[0], reps[1], 1))[:height, :width].copy()
    rng = np.random.default_rng(seed)
    overlay = canvas.copy()
    n = max(40, width * height // 6000)
    for _ in range(n):
        color = tuple(int(c) for c in rng.integers(30, 226, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        r = int(rng.integers(4, max(6, min(width, height) // 25)))
        if rng.random() < 0.5:
            cv2.rectangle(overlay, (x - r, y - r), (x + r, y + int(r * rng.uniform(0.4, 1.6))), color, -1)
        else:
            cv2.circle(overlay, (x, y), r, color, -1)
    canvas = cv2.addWeighted(canvas, 0.45, overlay, 0.55, 0)
    # Keep every pixel well away from black so a black border is detectable.
    return np.clip(canvas, 40, 235).astype(np.uint8)


@dataclass(frozen=True)
class CameraPath:
    """Camera pose per frame over the canvas: x_px, y_px (centre) and angle_rad."""

    x_px: np.ndarray
    y_px: np.ndarray
    angle_rad: np.ndarray

    def __len__(self) -> int:
        return len(self.x_px)


def band_noise(n: int, fps: float, amp: float, f_lo: float, f_hi: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean sum of sinusoids between f_lo and f_hi Hz, RMS ~ ``amp``."""
    t = np.arange(n) / fps
    if n < 2 or amp == 0:
        return np.zeros(n)
    freqs = rng.uniform(f_lo, f_hi, 12)
    phases = rng.uniform(0, 2 * np.pi, 12)
    sig = np.sin(2 * np.pi * freqs[:, None] * t[None, :] + phases[:, None]).sum(0)
    return amp * sig / max(sig.std(), 1e-9)


def pan_profile(n: int, fps: float, speed_px_s: float, start_s: float = 0.0, duration_s: float | None = None,
                ease_s: float = 0.8) -> np.ndarray:
    """Camera x of a deliberate pan: still, eased up to ``speed_px_s``, held, eased to a stop."""
    t = np.arange(n) / fps
    end = t[-1] + 1.0 if duration_s is None else start_s + duration_s

    def smoothstep(u):
        u = np.clip(u, 0.0, 1.0)
        return u * u * (3 - 2 * u)

    v = speed_px_s * smoothstep((t - start_s) / ease_s) * (1 - smoothstep((t - end + ease_s) / ease_s))
    return np.concatenate([[0.0], np.cumsum(v[1:] / fps)])


def shaky_path(n: int, fps: float, shake_px: float = 6.0, shake_deg: float = 0.4,
               pan_px_per_s: float = 0.0, seed: int = 1, f_lo: float = 1.5, f_hi: float = 8.0,
               pan_start_s: float = 0.0, pan_duration_s: float | None = None, pan_ease_s: float = 0.8) -> CameraPath:
    """Hand-held-like shake (RMS ``shake_px``, ``shake_deg``) over an optional eased pan."""
    rng = np.random.default_rng(seed)
    pan = pan_profile(n, fps, pan_px_per_s, pan_start_s, pan_duration_s, pan_ease_s)
    x = pan + band_noise(n, fps, shake_px, f_lo, f_hi, rng)
    y = band_noise(n, fps, shake_px * 0.8, f_lo, f_hi, rng)
    a = np.deg2rad(band_noise(n, fps, shake_deg, f_lo, f_hi, rng)) if shake_deg else np.zeros(n)
    return CameraPath(x, y, a)


def hover_path(n: int, fps: float, seed: int = 11) -> CameraPath:
    """A hovering drone: small, fast jitter (props and wind, 5-12 Hz, 1.2 px RMS at 320 px
    wide, 0.15 deg) over a slow drift of its position hold (0.1-0.4 Hz, 4 px)."""
    rng = np.random.default_rng(seed)
    jit = shaky_path(n, fps, shake_px=1.2, shake_deg=0.15, seed=seed, f_lo=5.0, f_hi=12.0)
    drift_x = band_noise(n, fps, 4.0, 0.1, 0.4, rng)
    drift_y = band_noise(n, fps, 3.0, 0.1, 0.4, rng)
    return CameraPath(jit.x_px + drift_x, jit.y_px + drift_y, jit.angle_rad)


def render(canvas: np.ndarray, path: CameraPath, size: tuple[int, int], noise_sigma: float = 2.0,
           seed: int = 2):
    """Yield BGR frames of ``size`` (w, h) seen by the camera along ``path``.

    Sensor noise comes from a bank of 8 pre-drawn noise frames, picked at
    random per frame: drawing fresh Gaussian noise cost ~90 % of the render
    time at 1080p, and 8 independent frames are plenty to defeat any
    frame-to-frame correlation a tracker could lock on to.
    """
    w, h = size
    ch, cw = canvas.shape[:2]
    rng = np.random.default_rng(seed)
    bank = None
    if noise_sigma > 0:
        bank = [rng.normal(0.0, noise_sigma, (h, w, canvas.shape[2])).astype(np.int16) for _ in range(8)]
    for x, y, a in zip(path.x_px, path.y_px, path.angle_rad):
        # Canvas point at the camera centre lands at the frame centre, turned by -angle.
        cx, cy = cw / 2.0 + x, ch / 2.0 + y
        c, s = math.cos(-a), math.sin(-a)
        m = np.array([[c, -s, 0.0], [s, c, 0.0]])
        m[:, 2] = np.array([(w - 1) / 2.0, (h - 1) / 2.0]) - m[:, :2] @ np.array([cx, cy])
        frame = cv2.warpAffine(canvas, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        if bank is not None:
            noisy = frame.astype(np.int16)
            noisy += bank[int(rng.integers(len(bank)))]
            frame = np.clip(noisy, 0, 255).astype(np.uint8)
        yield frame


def shaky_clip(n: int = 90, size: tuple[int, int] = (320, 180), fps: float = 30.0, preset: str | None = None,
               **path_kw):
    """Frames and ground truth of a shaky clip: ``(list_of_frames, CameraPath)``.

    ``preset="hover"`` takes :func:`hover_path` instead of :func:`shaky_path` (``seed`` only).
    """
    if preset == "hover":
        path = hover_path(n, fps, **path_kw)
    elif preset is None:
        path = shaky_path(n, fps, **path_kw)
    else:
        raise ValueError(f"unknown preset {preset!r} (hover)")
    w, h = size
    span = int(abs(path.x_px).max() + abs(path.y_px).max()) + 2
    canvas = make_canvas(int(w * 1.6) + 2 * span, int(h * 1.6) + 2 * span, seed=path_kw.get("seed", 1))
    return list(render(canvas, path, size)), path


def write_clip(path: str, frames, fps: float = 30.0, audio: bool = False, codec: str = "libx264",
               crf: int = 18, preset: str = "veryfast", tone_hz: float = 440.0) -> int:
    """Encode ``frames`` (BGR) to ``path`` with PyAV; optionally with an AAC sine tone.

    Returns the number of frames written.
    """
    from fractions import Fraction

    import av

    frames = iter(frames)
    first = next(frames)
    h, w = first.shape[:2]
    rate = Fraction(fps).limit_denominator(1001)
    with av.open(path, "w") as out:
        vs = out.add_stream(codec, rate=rate)
        vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
        if codec == "libx264":
            vs.options = {"crf": str(crf), "preset": preset}
        astream = out.add_stream("aac", rate=48000, layout="mono") if audio else None
        n = 0
        samples_done = 0
        for img in _chain(first, frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="bgr24")
            vf.pts = n
            vf.time_base = 1 / rate
            for p in vs.encode(vf):
                out.mux(p)
            n += 1
            if astream is not None:
                # Audio up to the end of this frame, so the streams interleave.
                upto = int(round(n / fps * 48000))
                while samples_done + 1024 <= upto:
                    t = (samples_done + np.arange(1024)) / 48000.0
                    pcm = (0.2 * np.sin(2 * np.pi * tone_hz * t)).astype(np.float32)[None, :]
                    af = av.AudioFrame.from_ndarray(pcm, format="fltp", layout="mono")
                    af.sample_rate, af.pts = 48000, samples_done
                    for p in astream.encode(af):
                        out.mux(p)
                    samples_done += 1024
        for p in vs.encode(None):
            out.mux(p)
        if astream is not None:
            for p in astream.encode(None):
                out.mux(p)
    return n


def _chain(first, rest):
    yield first
    yield from rest
