"""How closely the live smoothers follow a deliberate pan: lag, overshoot at the stop, frames cut back.

    python benchmarks/pan_follow.py [--modes planner-hp,kalman] [--sizes 640x360,1920x1080]
                                    [--speed 150] [--crops 10,30]

A synthetic camera path (no video: the smoother and the crop limiter exactly as the pipeline
runs them, ``benchmarks/replay.py``'s ``replay``): still for 2 s, a pan easing in over 1 s to
``--speed`` px/s, easing out from 8 s to a stop at 9 s, then still to 12 s, with 1 px RMS white
shake on x and y, at 30 fps. Per mode, size and crop: the lag (the shift, in s, that best lines
the shown path up with the pan during its steady part), the most the shown path runs past the
stop (px, after 9 s), and the frames the limiter cut back. Modes as in replay.py
(``NAME[@DELAY][{KEY=VALUE:...}]``), so a tuning can be compared with the shipped one.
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


def follow(mode: str, size: tuple[int, int], speed: float, crop: float) -> tuple[float, float, int]:
    """(lag s, px past the stop, frames cut) of ``mode`` on the pan."""
    raw, intended = pan_path(speed)
    n, zoom = len(raw), 1.0 / (1.0 - crop / 100.0)
    cfg, sm = rp.smoother_for(mode, FPS, size, zoom)
    params = np.diff(raw, axis=0, prepend=np.zeros((1, 4)))
    shown, _, factor = rp.replay(params, np.zeros(n, bool), np.full(n, 1 / FPS), FPS, size, cfg, zoom, smoother=sm)
    t = np.arange(n) / FPS
    steady = (t > 3) & (t < 8)
    err = [np.std((shown[k:, 0] - intended[: n - k])[steady[k:]]) for k in range(int(2 * FPS))]
    return int(np.argmin(err)) / FPS, float(np.abs(shown[t > 9, 0] - intended[-1]).max()), int((factor < 1).sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modes", default="planner-hp,kalman")
    ap.add_argument("--sizes", default="640x360,1920x1080")
    ap.add_argument("--speed", type=float, default=150.0, help="the pan's speed, px/s")
    ap.add_argument("--crops", default="10,30", help="crop percentages, comma-separated")
    args = ap.parse_args(argv)
    modes = rp.split_modes(args.modes)
    for m in modes:
        rp.parse_mode(m)
    print(f"pan at {args.speed:g} px/s, 1 px shake, {FPS:g} fps: lag s / px past the stop / frames cut")
    print(f"{'mode':34s} {'size':>10s} {'crop':>5s} {'lag':>6s} {'past':>6s} {'cut':>4s}")
    for m in modes:
        for size_text in args.sizes.split(","):
            size = tuple(int(v) for v in size_text.split("x"))
            for crop in (float(c) for c in args.crops.split(",")):
                lag, past, cut = follow(m, size, args.speed, crop)
                print(f"{m:34s} {size_text:>10s} {crop:5.0f} {lag:6.2f} {past:6.1f} {cut:4d}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
