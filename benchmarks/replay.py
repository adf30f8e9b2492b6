"""Replay cached raw motion through the live smoothers: a path-level quality estimate in seconds.

    python benchmarks/replay.py [--motion DIR] [--modes kalman,planner,planner@2,lag] [--frames 100]
                                [--bands] [--zoom 1.111] [--best-of] [--jobs 2]

Exploration only: the figures that count come from ``benchmarks/quality.py``
(encoded output, independent phase-correlation metric). This script skips
tracking and encoding: it reads the motion each clip's first pass measured
(``stabcli detect CLIP -o DIR/NAME.json``; ``--detect`` makes the missing
ones from the shared clips and the samples), rebuilds the raw path, and runs
each smoother exactly as the pipeline does (push, the crop budget limiter,
``applied``). The score is the path-level counterpart of ratio@1x: the RMS
high-pass (``stabcli.metrics.highpass_residual``, x and y) of the raw path
over that of the shown path (raw + limited correction), both in input pixels,
so a larger crop does not flatter a mode.

A mode is ``NAME[@DELAY][{KEY=VALUE:...}]``: the braces set fields of
``SmoothingConfig`` (``time_constant_s``) or, for the planners, of their
``PlannerTuning`` (``planner-hp{highpass_weight=300:ar_damping_s=0.8}``).
``--best-of`` adds the best of the listed modes per clip, chosen in hindsight:
how much a smoother that picked its tuning per clip could gain at most.

``--bands`` adds, per clip and mode, the RMS of the shown path's residual in
frequency bands (0.2-1, 1-3, 3-8 and 8-15 Hz) over the raw path's, so one
sees *where* a mode keeps the shake. ``cut`` is the number of frames the
limiter cut back.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
SHARED = os.path.normpath(os.path.join(REPO, "..", "shared", "videos"))
SAMPLES = os.path.join(REPO, "sample_videos")
BANDS = ((0.2, 1.0), (1.0, 3.0), (3.0, 8.0), (8.0, 15.0))


def detect_missing(folder: str, frames: int) -> None:
    """Run ``stabcli detect`` on every shared clip and sample that has no motion file in ``folder`` yet."""
    os.makedirs(folder, exist_ok=True)
    clips = [p for p in sorted(glob.glob(os.path.join(SHARED, "*.*"))) if not p.endswith(".md")]
    clips += sorted(glob.glob(os.path.join(SAMPLES, "*.mp4")))
    for clip in clips:
        dst = os.path.join(folder, os.path.splitext(os.path.basename(clip))[0] + ".json")
        if not os.path.exists(dst):
            subprocess.run([sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()", "detect", clip, "-o", dst, "--max-frames",
                            str(frames), "-q"], check=False)


def load(path: str):
    """(raw path n x 4, scene-cut flags, dt per frame, fps, (w, h)) of a motion file."""
    from stabcli.motionfile import loads

    with open(path, "rb") as f:
        motion, _ = loads(f.read(), path)
    params = np.array([e.params for e in motion.estimates])
    cuts = np.array([e.scene_cut for e in motion.estimates])
    return params, cuts, np.array(motion.dts), motion.fps, motion.size


def replay(params, cuts, dts, fps, size, smoothing, zoom: float, smoother=None):
    """Shown path (n x 4), raw path (n x 4) and limiter factors, as the pipeline would make them."""
    from stabcli.render.budget import BudgetLimiter
    from stabcli.smoothing import make_smoother

    sm = smoother or make_smoother(smoothing, fps, size, zoom)
    lim = BudgetLimiter(zoom, size, fps)
    raw = np.zeros(4)
    raws, shown, factor = [], {}, {}
    pending = {}

    def finish(s):
        r = pending.pop(s.index)
        corr, f, usage = lim.apply(s.path - r)
        sm.applied(s.index, r + corr, usage)
        shown[s.index] = r + corr
        factor[s.index] = f

    for p, cut, dt in zip(params, cuts, dts):
        if cut:
            sm.reset(raw)
        raw = raw + p
        pending[len(raws)] = raw.copy()
        raws.append(raw.copy())
        for s in sm.push(raw, dt):
            finish(s)
    for s in sm.flush():
        finish(s)
    n = len(raws)
    return np.array([shown[i] for i in range(n)]), np.array(raws), np.array([factor[i] for i in range(n)])


def hf(path: np.ndarray, fps: float, trim: int = 5) -> float:
    from stabcli.metrics import highpass_residual

    res = highpass_residual(path[:, :2], fps)[trim:-trim]
    return float(np.sqrt((res**2).sum(1).mean()))


def band_rms(path: np.ndarray, fps: float, lo: float, hi: float, trim: int = 5) -> float:
    """RMS of the x/y path's content between ``lo`` and ``hi`` Hz (FFT of the detrended path)."""
    x = path[:, :2] - path[:, :2].mean(0)
    t = np.arange(len(x))
    for k in range(2):
        x[:, k] -= np.polyval(np.polyfit(t, x[:, k], 1), t)
    spec = np.fft.rfft(x, axis=0)
    f = np.fft.rfftfreq(len(x), 1 / fps)
    spec[(f < lo) | (f >= hi)] = 0
    y = np.fft.irfft(spec, len(x), axis=0)[trim:-trim]
    return float(np.sqrt((y**2).sum(1).mean()))


MODE = re.compile(r"^(?P<name>[\w-]+)(?:@(?P<delay>\d+))?(?:\{(?P<sets>[^}]*)\})?$")


def split_modes(text: str) -> list[str]:
    """The comma-separated modes of ``--modes``; commas inside braces belong to their mode."""
    return [m for m in re.split(r",(?![^{]*\})", text) if m]


def parse_mode(mode: str):
    """(SmoothingConfig, tuning overrides) of ``NAME[@DELAY][{KEY=VALUE:...}]``."""
    from dataclasses import fields

    from stabcli.config import SmoothingConfig

    m = MODE.match(mode)
    if not m:
        raise SystemExit(f"replay: bad mode {mode!r} (NAME[@DELAY][{{KEY=VALUE:...}}])")
    from stabcli.smoothing.planner import PlannerTuning

    cfg_keys = {f.name for f in fields(SmoothingConfig)}
    tune_keys = {f.name for f in fields(PlannerTuning)}
    cfg, tune = {}, {}
    for item in filter(None, (m["sets"] or "").split(":")):
        key, _, value = item.partition("=")
        if key not in cfg_keys | tune_keys:
            raise SystemExit(f"replay: {mode!r}: {key!r} is neither a SmoothingConfig nor a PlannerTuning field")
        (cfg if key in cfg_keys else tune)[key] = _number(value)
    return replace(SmoothingConfig(), method=m["name"], delay_frames=int(m["delay"] or 0), **cfg), tune


def _number(text: str):
    if text in ("True", "False"):
        return text == "True"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def smoother_for(mode: str, fps: float, size, zoom: float):
    """The smoother of ``mode`` for one clip, its planner tuning overridden as the braces say."""
    from stabcli.smoothing import make_smoother

    cfg, tune = parse_mode(mode)
    sm = make_smoother(cfg, fps, size, zoom)
    if tune:
        from stabcli.smoothing.base import Stream
        from stabcli.smoothing.planner import PlannerSmoother

        if not isinstance(sm, PlannerSmoother):
            raise SystemExit(f"replay: {mode!r}: only the planners take tuning fields")
        sm = PlannerSmoother(cfg, Stream(float(fps), (int(size[0]), int(size[1])), float(zoom)),
                             cfg.delay_frames, replace(sm.tune, **tune))
    return cfg, sm


def smoothing_for(mode: str):
    return parse_mode(mode)[0]


def score_clip(path: str, modes: list[str], frames: int, zoom: float, bands: bool):
    """(clip name, [(ratio, cut frames) per mode], band lines) of one motion file."""
    params, cuts, dts, fps, size = load(path)
    if frames:
        params, cuts, dts = params[:frames], cuts[:frames], dts[:frames]
    cells, band_rows = [], []
    for m in modes:
        cfg, sm = smoother_for(m, fps, size, zoom)
        shown, raw, factor = replay(params, cuts, dts, fps, size, cfg, zoom, smoother=sm)
        cells.append((hf(raw, fps) / max(hf(shown, fps), 1e-9), int((factor < 1).sum())))
        if bands:
            band_rows.append([band_rms(shown, fps, lo, hi) / max(band_rms(raw, fps, lo, hi), 1e-9)
                              for lo, hi in BANDS])
    lines = []
    if bands:
        _, raw, _ = replay(params, cuts, dts, fps, size, smoothing_for("none"), zoom)
        lines.append("  raw px per band " + " ".join(f"{band_rms(raw, fps, lo, hi):6.2f}" for lo, hi in BANDS))
        lines += [f"  {m:14s} kept " + " ".join(f"{v:6.2f}" for v in b) for m, b in zip(modes, band_rows)]
    return os.path.splitext(os.path.basename(path))[0][:26], cells, lines


def gmean(values) -> float:
    return float(np.exp(np.mean(np.log(np.maximum(values, 1e-9)))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--motion", default="/tmp/stabcli-replay/motion", help="folder of motion files")
    ap.add_argument("--detect", action="store_true", help="make the missing motion files first")
    ap.add_argument("--modes", default="kalman,planner,planner@2,lag")
    ap.add_argument("--frames", type=int, default=100, help="first N frames of each clip (0: all)")
    ap.add_argument("--zoom", type=float, default=1 / 0.9, help="crop magnification (default: 10 %% crop)")
    ap.add_argument("--bands", action="store_true", help="per-band residual share")
    ap.add_argument("--best-of", action="store_true", help="add the best mode per clip, in hindsight")
    ap.add_argument("--jobs", type=int, default=1, help="clips replayed at once (processes)")
    args = ap.parse_args(argv)
    if args.detect:
        detect_missing(args.motion, max(args.frames, 300))
    files = sorted(glob.glob(os.path.join(args.motion, "*.json")))
    if not files:
        print(f"no motion files in {args.motion} (run with --detect)")
        return 1
    modes = split_modes(args.modes)
    for m in modes:
        parse_mode(m)  # a bad mode fails before the first clip
    table = {m: [] for m in modes}
    best_col = []
    width = 14
    labels = [m if len(m) < width else f"#{i + 1}" for i, m in enumerate(modes)]
    for i, (m, label) in enumerate(zip(modes, labels)):
        if label != m:
            print(f"#{i + 1}: {m}")
    print(f"{'clip':26s}" + "".join(f"{label:>{width}s}" for label in labels)
          + (f"{'best':>{width}s}" if args.best_of else "") + "   (ratio raw/shown HF; cut frames)")
    with ProcessPoolExecutor(max(args.jobs, 1)) as pool:
        runs = pool.map(score_clip, files, *zip(*[(modes, args.frames, args.zoom, args.bands)] * len(files)))
        for name, cells, lines in runs:
            for m, (r, _) in zip(modes, cells):
                table[m].append(r)
            row = "".join(f"{f'{r:8.2f} ({cut:3d})':>{width}s}" for r, cut in cells)
            if args.best_of:
                i = int(np.argmax([r for r, _ in cells]))
                best_col.append(cells[i][0])
                row += f"{f'{cells[i][0]:.2f} #{i + 1}':>{width}s}"
            print(f"{name:26s}" + row, flush=True)
            for line in lines:
                print(line)
    cols = [table[m] for m in modes] + ([best_col] if args.best_of else [])
    print(f"{'median':26s}" + "".join(f"{np.median(c):{width}.3f}" for c in cols))
    print(f"{'geometric mean':26s}" + "".join(f"{gmean(c):{width}.3f}" for c in cols))
    if args.best_of:
        print("best: the best of the modes per clip, in hindsight (#k: the k-th mode)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
