"""How steady could a path be? Ceilings for the live modes, on cached raw motion.

    python benchmarks/ceiling.py [--motion DIR] [--frames 300] [--delays 0,2] [--taps 20]

Exploration, like ``benchmarks/replay.py`` (whose motion files it reads:
``python benchmarks/replay.py --detect`` makes them): x and y only, the crop
budget a box of 90 % of the 10 % crop's margin (rotation left out, so every
figure here is optimistic), scored as replay.py scores (RMS high-pass of the
raw path over that of the shown path, the path-level counterpart of
quality.py's ratio@1x). Per clip and median:

* ``offline``: the best path any method could show: the high-pass of the
  whole shown path minimised inside the box, every frame known (a bounded
  least-squares problem).
* ``oracle@D``: a receding-horizon planner whose cost is that same
  high-pass over a window of three Gaussian widths each side (plus a pull
  to the raw path, 1 to 100; every planned frame hard-bounded), shown frame
  by frame, with the *true* future raw path: what a perfect forecast of the
  next 1.2 s buys such a planner (not a bound: shown one frame at a time it
  can, on a short clip, do worse than a worse forecast).
* ``hold@D``: the same planner with D frames measured after the one shown
  and the rest predicted as the newest raw pose held: the design
  ``planner-hp`` started from (it now predicts from a fast Kalman filter,
  weighs the high-pass 1000 to 1, bounds the predicted frames softly and
  plans rotation too).
* ``lti@D``: the best causal linear filter (``--taps`` past frames, D
  measured after), chosen *per clip with hindsight* to minimise that clip's
  own high-pass inside the box (in-sample: it overfits, so it is an upper
  bound for any fixed filter, not a filter one could ship).

The gap between ``oracle`` and ``hold`` is what the future holds. Scene cuts
are ignored (the raw path is summed across them).
"""

from __future__ import annotations

import argparse
import glob
import os
import sys

import numpy as np
from scipy.optimize import lsq_linear, minimize

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import replay as rp  # noqa: E402

BOX_SHARE = 0.9 * 0.05  # 90 % of the margin of a 10 % crop (half of it each side), as a share of the size


def gaussian(fps: float, cutoff_s: float = 0.2) -> np.ndarray:
    """The metric's low-pass kernel (stabcli.metrics.highpass_residual)."""
    sigma = max(cutoff_s * fps, 0.5)
    radius = int(3 * sigma)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    return k / k.sum()


def highpass_operator(n: int, fps: float, trim: int = 5) -> np.ndarray:
    """The metric's high-pass as a matrix (edge-padded, ``trim`` rows off each end)."""
    from stabcli.metrics import highpass_residual

    eye = np.eye(n)
    return np.stack([highpass_residual(eye[:, i:i + 1], fps)[:, 0] for i in range(n)], 1)[trim:n - trim]


def window_rows(length: int, k: np.ndarray) -> np.ndarray:
    """High-pass rows of every frame whose kernel lies inside a window of ``length`` frames."""
    r = len(k) // 2
    rows = np.zeros((max(length - 2 * r, 0), length))
    for i in range(len(rows)):
        rows[i, i:i + len(k)] -= k
        rows[i, i + r] += 1.0
    return rows


def offline(r: np.ndarray, box: float, fps: float) -> np.ndarray:
    A = highpass_operator(len(r), fps)
    return lsq_linear(A, np.zeros(len(A)), bounds=(r - box, r + box), method="bvls").x


def mpc(r: np.ndarray, box: float, fps: float, delay: int, oracle: bool, pull: float = 1e-2) -> np.ndarray:
    k = gaussian(fps)
    radius = len(k) // 2
    n_hist, n_plan = 2 * radius, 1 + max(2 * radius, delay)
    rows = window_rows(n_hist + n_plan, k)
    A_hist, A_plan = rows[:, :n_hist], rows[:, n_hist:]
    M = np.vstack([A_plan, np.sqrt(pull) * np.eye(n_plan)])
    shown = np.empty(len(r))
    for t in range(len(r)):
        hist = shown[np.clip(np.arange(t - n_hist, t), 0, None)] if t else np.full(n_hist, r[0])
        ahead = r[t:t + n_plan] if oracle else r[t:t + 1 + delay]
        c = np.r_[ahead, np.full(n_plan - len(ahead), ahead[-1])]
        z = lsq_linear(M, np.r_[-A_hist @ hist, np.sqrt(pull) * c], bounds=(c - box, c + box), method="bvls").x
        shown[t] = z[0]
    return shown


def best_lti(r: np.ndarray, box: float, fps: float, delay: int, taps: int) -> np.ndarray:
    n = len(r)
    pad = np.r_[np.full(taps, r[0]), r, np.full(delay, r[-1])]
    R = np.stack([pad[taps - j: taps - j + n] for j in range(-delay, taps + 1)], 1)
    A = highpass_operator(n, fps) @ R
    Q = A.T @ A / max(np.trace(A.T @ A) / R.shape[1], 1e-12)
    h0 = np.zeros(R.shape[1])
    h0[delay] = 1.0
    cons = [{"type": "eq", "fun": lambda h: h.sum() - 1, "jac": lambda h: np.ones_like(h)},
            {"type": "ineq", "fun": lambda h: box - (R @ h - r), "jac": lambda h: -R},
            {"type": "ineq", "fun": lambda h: box + (R @ h - r), "jac": lambda h: R}]
    res = minimize(lambda h: h @ Q @ h, h0, jac=lambda h: 2 * Q @ h, constraints=cons, method="SLSQP",
                   options=dict(maxiter=500, ftol=1e-12))
    return R @ res.x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--motion", default="/tmp/stabcli-replay/motion", help="folder of motion files (replay.py --detect)")
    ap.add_argument("--frames", type=int, default=300, help="first N frames of each clip")
    ap.add_argument("--delays", default="0,2", help="frames measured after the one shown, comma-separated")
    ap.add_argument("--taps", type=int, default=20, help="past frames of the best linear filter")
    args = ap.parse_args(argv)
    files = sorted(glob.glob(os.path.join(args.motion, "*.json")))
    if not files:
        print(f"no motion files in {args.motion} (run python benchmarks/replay.py --detect)")
        return 1
    delays = [int(d) for d in args.delays.split(",")]
    cols = ["offline"] + [f"{kind}@{d}" for d in delays for kind in ("oracle", "hold", "lti")]
    table = {c: [] for c in cols}
    print(f"{'clip':26s}" + "".join(f"{c:>10s}" for c in cols))
    for path in files:
        params, _, _, fps, size = rp.load(path)
        raw = np.cumsum(params[: args.frames], axis=0)
        boxes = np.array(size, float) * BOX_SHARE
        runs = {"offline": lambda r, b, fps=fps: offline(r, b, fps)}
        for d in delays:
            runs[f"oracle@{d}"] = lambda r, b, d=d, fps=fps: mpc(r, b, fps, d, oracle=True)
            runs[f"hold@{d}"] = lambda r, b, d=d, fps=fps: mpc(r, b, fps, d, oracle=False)
            runs[f"lti@{d}"] = lambda r, b, d=d, fps=fps: best_lti(r, b, fps, d, args.taps)
        cells = []
        for c in cols:
            shown = raw.copy()
            for axis in range(2):
                shown[:, axis] = runs[c](raw[:, axis], boxes[axis])
            ratio = min(rp.hf(raw, fps) / max(rp.hf(shown, fps), 1e-9), 99.0)  # 99: a path with no jitter left
            table[c].append(ratio)
            cells.append(f"{ratio:10.2f}")
        print(f"{os.path.splitext(os.path.basename(path))[0][:26]:26s}" + "".join(cells), flush=True)
    print(f"{'median':26s}" + "".join(f"{np.median(table[c]):10.2f}" for c in cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
