"""How closely the live smoothers follow a deliberate pan: lag, overshoot at the stop, frames cut back.

    python benchmarks/pan_follow.py [--modes planner-hp,kalman] [--sizes 640x360,1920x1080]
                                    [--speed 150] [--crops 10,30]

A synthetic camera path (no video: the smoother and the crop limiter exactly as the pipeline
runs them, ``benchmarks/replay.py``'s ``replay``): still for 2 s, a pan easing in over 1 s to
``--speed`` px/s, easing out from 8 s to a stop at 9 s, then still to 12 s, with 1 px RMS white
shake on x and y, at 30 fps. Per mode, size and crop: the lag (the shift, in s, that best lines
the shown path up with the pan during its steady part), the most the shown path runs past the
stop and the most it trails behind it (px, after 9 s; an earlier version reported the larger of
the two as "past"), and the frames the limiter cut back. Modes as in replay.py
(``NAME[@DELAY][{KEY=VALUE:...}]``), so a tuning can be compared with the shipped one.

    python benchmarks/pan_follow.py --sweeps 50,100,150,300 [--freqs 0.02,0.05,0.1,0.2] [--fps 15,30,60]

instead measures the response to large slow sweeps (a sine of each amplitude, px, and frequency,
Hz, on x, no shake, the steady gate off, over 3 periods): the shown path's amplitude at the sweep's
frequency over the camera's (``gain``) and its largest excursion over the camera's (``peak``; above 1
the view ran past a turn), the worst of each per mode at the end.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import replay as rp  # noqa: E402

FPS = 30.0


def pan_path(speed: float, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(raw path n x 4 with the shake, the intended x without it) at FPS."""
    t = np.arange(int(12 * FPS)) / FPS
    intended = np.cumsum(speed * np.clip(np.minimum(t - 2, 9 - t), 0, 1)) / FPS
    rng = np.random.default_rng(seed)
    raw = np.zeros((len(t), 4))
    raw[:, 0] = intended + rng.normal(0, 1, len(t))
    raw[:, 1] = rng.normal(0, 1, len(t))
    return raw, intended


def follow(mode: str, size: tuple[int, int], speed: float, crop: float) -> tuple[float, float, float, int]:
    """(lag s, px past the stop, px behind it, frames cut) of ``mode`` on the pan."""
    raw, intended = pan_path(speed)
    n, zoom = len(raw), 1.0 / (1.0 - crop / 100.0)
    cfg, sm = rp.smoother_for(mode, FPS, size, zoom)
    params = np.diff(raw, axis=0, prepend=np.zeros((1, 4)))
    shown, _, factor = rp.replay(params, np.zeros(n, bool), np.full(n, 1 / FPS), FPS, size, cfg, zoom, smoother=sm)
    t = np.arange(n) / FPS
    steady = (t > 3) & (t < 8)
    err = [np.std((shown[k:, 0] - intended[: n - k])[steady[k:]]) for k in range(int(2 * FPS))]
    after = shown[t > 9, 0] - intended[-1]
    lag = int(np.argmin(err)) / FPS
    return lag, max(float(after.max()), 0.0), max(float(-after.min()), 0.0), int((factor < 1).sum())


def sweep(mode: str, size: tuple[int, int], crop: float, fps: float, f_hz: float, amp: float) -> tuple[float, float]:
    """(gain, peak) of ``mode`` on a +-``amp`` px sweep of ``f_hz`` (gain: the fit at f_hz over the
    last two of three periods; peak: the largest excursion there, both over ``amp``)."""
    n = int(3 / f_hz * fps)
    t = np.arange(n) / fps
    raw = np.zeros((n, 4))
    raw[:, 0] = amp * np.sin(2 * np.pi * f_hz * t + 0.3)
    zoom = 1.0 / (1.0 - crop / 100.0)
    gate_off = mode.replace("{", "{steady_jitter_px=0:", 1) if "{" in mode else mode + "{steady_jitter_px=0}"
    cfg, sm = rp.smoother_for(gate_off, fps, size, zoom)
    params = np.diff(raw, axis=0, prepend=np.zeros((1, 4)))
    shown, _, _ = rp.replay(params, np.zeros(n, bool), np.full(n, 1 / fps), fps, size, cfg, zoom, smoother=sm)
    k = n // 3
    basis = np.stack([np.sin(2 * np.pi * f_hz * t[k:]), np.cos(2 * np.pi * f_hz * t[k:]), np.ones(n - k)], 1)
    co = np.linalg.lstsq(basis, shown[k:, 0], rcond=None)[0]
    return float(np.hypot(co[0], co[1]) / amp), float(np.abs(shown[k:, 0]).max() / amp)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modes", default="planner-hp,kalman")
    ap.add_argument("--sizes", default="640x360,1920x1080")
    ap.add_argument("--speed", type=float, default=150.0, help="the pan's speed, px/s")
    ap.add_argument("--crops", default="10,30", help="crop percentages, comma-separated")
    ap.add_argument("--sweeps", default="", help="measure the response to sweeps of these amplitudes (px) instead")
    ap.add_argument("--freqs", default="0.02,0.05,0.1,0.2", help="the sweeps' frequencies, Hz")
    ap.add_argument("--fps", default="30", help="the sweeps' frame rates")
    args = ap.parse_args(argv)
    modes = rp.split_modes(args.modes)
    for m in modes:
        rp.parse_mode(m)
    if args.sweeps:
        print("sweeps (steady gate off, no shake): gain at the sweep's frequency / largest excursion, "
              "over the camera's")
        print(f"{'mode':34s} {'size':>10s} {'crop':>5s} {'fps':>4s} {'Hz':>5s} {'+-px':>5s} {'gain':>7s} {'peak':>7s}")
        worst = {}
        for m in modes:
            for size_text in args.sizes.split(","):
                size = tuple(int(v) for v in size_text.split("x"))
                for crop in (float(c) for c in args.crops.split(",")):
                    for fps in (float(v) for v in args.fps.split(",")):
                        for f_hz in (float(v) for v in args.freqs.split(",")):
                            for amp in (float(v) for v in args.sweeps.split(",")):
                                g, p = sweep(m, size, crop, fps, f_hz, amp)
                                w = worst.setdefault(m, [0.0, 0.0])
                                w[:] = max(w[0], g), max(w[1], p)
                                print(f"{m:34s} {size_text:>10s} {crop:5.0f} {fps:4.0f} {f_hz:5.2f} {amp:5.0f} "
                                      f"{g:7.4f} {p:7.4f}", flush=True)
        for m, (g, p) in worst.items():
            print(f"worst {m}: gain {g:.4f}, peak {p:.4f}")
        return 0
    print(f"pan at {args.speed:g} px/s, 1 px shake, {FPS:g} fps: lag s / px past the stop / px behind it / frames cut")
    print(f"{'mode':34s} {'size':>10s} {'crop':>5s} {'lag':>6s} {'past':>6s} {'behind':>6s} {'cut':>4s}")
    for m in modes:
        for size_text in args.sizes.split(","):
            size = tuple(int(v) for v in size_text.split("x"))
            for crop in (float(c) for c in args.crops.split(",")):
                lag, past, behind, cut = follow(m, size, args.speed, crop)
                print(f"{m:34s} {size_text:>10s} {crop:5.0f} {lag:6.2f} {past:6.1f} {behind:6.1f} {cut:4d}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
