"""Stabilization quality on real clips: stabcli smoothers against ffmpeg vid.stab and deshake.

    python benchmarks/quality.py [--clips DIR] [--modes kalman,planner,planner@2,lag,l1,kalman/6.5,kalman:noauto] [--quick]

Clips: every video in ``../shared/videos`` (beside the repo; skipped with a
message when absent) and every ``.mp4`` in ``sample_videos/``; ``--clips DIR``
replaces both with the videos in DIR.

For each clip it runs ``stabcli.job.stabilize_file`` once per smoother
(config built as ``stabilize`` builds it from its defaults: time constant,
crop and analysis width from the config dataclasses, gaussian lag 15,
similarity motion, replicate border),
and, when ffmpeg is on PATH, ffmpeg's vid.stab (two passes, default
settings) and deshake (defaults), encoded with libx264 crf 20 veryfast like
stabcli's own sink. Every output and the input are scored with the project's
independent metric ``stabcli.metrics.jitter_px`` (phase correlation, not the
stabilizer's LK) and a black-border share (pixels of the outer 2 % ring with
max channel < 12); the table shows the output's share minus the input's, so
black bars already in the source are not blamed on the stabilizer.

Columns: jitter px (RMS high-pass camera motion of the output), ratio
(input jitter / output jitter; > 1 is better), zoom (the output's
magnification: 1 / (1 - crop) for stabcli, vid.stab's logged optzoom,
1 for deshake), ratio@1x (ratio * zoom: jitter compared at the input's
scale, since a zoomed output magnifies the shake it keeps; the ``none``
control should then be about 1.00), black +% (output minus input border
share; the input row shows its own share in brackets), fps (frames out /
wall seconds of the run, both ffmpeg passes for vid.stab; with ``--jobs 2``
two runs share the machine), fallbacks and limited (stabcli's RunStats:
frames whose motion estimate failed and frames whose correction the crop
budget cut back).

vid.stab runs behind ``format=yuv420p`` (libvidstab 1.1 aborts on 4:4:4
input). If ``stabilize_file`` raises on a clip's own container, the crash
is reported with its traceback and the run is repeated on a lossless .mp4
copy of the input (marked ``*``); the exit status is then 1.

``--trace DIR`` writes the per-frame records of every stabcli run as CSV;
a per-run summary of the trace (limit factor, failures, inliers, and the
high-pass of stabcli's *own* shown path) is printed after the table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import _quality_util as qu  # noqa: E402

SHARED = os.path.normpath(os.path.join(REPO, "..", "shared", "videos"))
SAMPLES = os.path.join(REPO, "sample_videos")
STAB_MODES = ("kalman", "planner", "planner@2", "lag", "gaussian", "l1", "tripod", "none")
FF_MODES = ("vidstab", "deshake")


def is_ff(mode: str) -> bool:
    """An ffmpeg baseline: ``vidstab``, ``deshake``, or ``vidstab/PCT`` (vid.stab at the zoom of a PCT % crop)."""
    name, _, crop = mode.partition("/")
    if name == "vidstab" and crop:
        try:
            return 0 < float(crop) < 50
        except ValueError:
            return False
    return mode in FF_MODES
QUICK_FRAMES = 150


@dataclass
class Row:
    clip: str
    mode: str
    frames: int = 0
    jitter_px: float = float("nan")
    ratio: float = float("nan")
    zoom: float = float("nan")  # magnification of the output against the input (crop/zoom of the method)
    ratio_1x: float = float("nan")  # ratio * zoom: jitter compared at the input's scale
    black_pct: float = float("nan")  # output minus input, percentage points (input row: its own share)
    fps: float = float("nan")
    stability: float = float("nan")  # stabcli.score: low-frequency share of the output's motion (0..1)
    cropping: float = float("nan")  # stabcli.score: area scale input -> output (1 = nothing cropped)
    distortion: float = float("nan")  # stabcli.score: worst singular-value ratio (1 = none)
    itf_db: float = float("nan")
    seconds: float = float("nan")
    fallbacks: int | None = None
    limited: int | None = None
    fallback_reasons: dict = field(default_factory=dict)
    error: str | None = None  # traceback when the output could not be made or scored
    note: str | None = None  # e.g. stabcli crashed on the native container and ran on an .mp4 copy
    native_error: str | None = None  # that crash's traceback
    trace: dict | None = None


GAUSSIAN_LAG = 15


def cli_defaults() -> dict:
    """The ``stabilize`` command's defaults, read from the config dataclasses it takes them from."""
    from stabcli.config import FeatureConfig, SmoothingConfig

    # crop None: each smoother's own default (a fixed 10 %; automatic for l1), as on the command line.
    return dict(smoothing=SmoothingConfig.time_constant_s, lag=GAUSSIAN_LAG, motion="similarity",
                crop=None, border="replicate", analysis_width=FeatureConfig.analysis_width)


def split_mode(mode: str) -> tuple[str, int, float | None, bool]:
    """``planner@2`` -> ("planner", 2, None, True): a smoother with ``--delay 2``; ``kalman/6.5`` -> ("kalman",
    0, 6.5, True): with ``--crop 6.5`` (to compare at another tool's crop); ``kalman:noauto`` -> (..., False):
    with ``--no-auto-ignore``; a plain name has delay 0, the default crop, layer detection on. In that
    order: ``kalman@2/6.5:noauto``."""
    mode, _, flag = mode.partition(":")
    if flag not in ("", "noauto"):
        raise ValueError(f"mode {mode}:{flag}: the only flag is ':noauto' (--no-auto-ignore)")
    head, _, crop = mode.partition("/")
    name, _, delay = head.partition("@")
    return name, int(delay or 0), float(crop) if crop else None, not flag


def build_stab_config(mode: str):
    """Config for ``mode`` exactly as ``stabilize --smoother MODE`` builds it (gaussian, lag: --lag 15;
    ``planner@N``: --smoother planner --delay N; ``NAME/PCT``: --crop PCT; ``NAME:noauto``: --no-auto-ignore)."""
    from stabcli.settings import build_config

    d = cli_defaults()
    name, delay, crop, auto_ignore = split_mode(mode)
    return build_config(name, d["smoothing"], d["lag"], d["motion"], d["crop"] if crop is None else crop, d["border"],
                        d["analysis_width"], delay=delay, auto_ignore=auto_ignore)


def code_state() -> str:
    """Which stabcli was measured: git HEAD, files changed from it, and a hash of the sources."""
    import hashlib
    import subprocess

    h = hashlib.sha1()
    root = os.path.join(REPO, "stabcli")
    for d, _, files in sorted(os.walk(root)):
        for f in sorted(files):
            if f.endswith(".py"):
                p = os.path.join(d, f)
                h.update(os.path.relpath(p, root).encode())
                with open(p, "rb") as fh:
                    h.update(fh.read())
    try:
        head = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip()
        st = subprocess.run(["git", "-C", REPO, "status", "--porcelain", "--", "stabcli"], capture_output=True,
                            text=True, timeout=10).stdout.split("\n")
        changed = [ln[3:] for ln in st if ln.strip()]
    except Exception:
        head, changed = "?", []
    return f"git {head or '?'}" + (f" + changes in {', '.join(changed)}" if changed else "") + f"; sources sha1 {h.hexdigest()[:12]}"


# Lossless .mp4 copies of inputs that stabcli cannot write to .mp4 from their own container, by clip.
_copies: dict[str, str] = {}
_copies_lock = threading.Lock()


def mp4_copy(clip: str, inp: str, workdir: str) -> str:
    with _copies_lock:
        if clip not in _copies:
            dst = os.path.join(workdir, f"{clip}.copy.mp4")
            qu.cut_clip(inp, dst, 10**9)
            _copies[clip] = dst
        return _copies[clip]


def run_stabcli(inp: str, out: str, mode: str, fps: float, trace_dir: str | None, clip: str) -> Row:
    from stabcli.job import stabilize_file

    records: list = []
    res = stabilize_file(inp, out, build_stab_config(mode), overwrite=True, on_frame=records.append)
    if res.interrupted:
        raise KeyboardInterrupt
    st = res.stats
    row = Row(clip, mode, frames=res.frames_out, fps=res.fps, seconds=res.seconds, fallbacks=st.fallback_frames,
              limited=st.limited, fallback_reasons=dict(st.fallbacks), zoom=res.zoom)
    if trace_dir:
        qu.write_trace_csv(os.path.join(trace_dir, f"{clip}.{mode.replace('/', '_crop')}.csv"), records)
    row.trace = asdict(qu.summarize_trace(records, fps))
    return row


def score_pair(inp: str, out: str) -> dict:
    from stabcli.score import score_pair as score

    return score(inp, out)


def run_task(task: dict) -> Row:
    """One row: make the output (none for the input row), score it, delete it (unless kept)."""
    clip, mode, inp, out, fps = task["clip"], task["mode"], task["inp"], task["out"], task["fps"]
    try:
        if mode == "input":
            sc = score_pair(inp, inp)  # the input against itself: crop 1, distortion 1, border 0 (a control)
            return Row(clip, mode, frames=sc["frames"], jitter_px=sc["jitter_px"], ratio=1.0, zoom=1.0, ratio_1x=1.0,
                       black_pct=100.0 * sc["black_border_share"], stability=sc["stability"],
                       cropping=sc["cropping_ratio"], distortion=sc["distortion"], itf_db=sc["itf_psnr_db"])
        if is_ff(mode):
            # vidstab/PCT: vid.stab with its zoom fixed to stabcli's magnification at --crop PCT.
            name, _, crop = mode.partition("/")
            secs, zoom = (qu.run_vidstab(inp, out, out + ".trf", float(crop) if crop else None) if name == "vidstab"
                          else qu.run_deshake(inp, out))
            row = Row(clip, mode, seconds=secs, zoom=zoom)
        else:
            try:
                row = run_stabcli(inp, out, mode, fps, task["trace_dir"], clip)
            except (KeyboardInterrupt, MemoryError):
                raise
            except Exception:
                if inp.lower().endswith(".mp4"):
                    raise
                # A real stabcli failure on this container: record it, then measure the
                # stabilizer anyway on a pixel-identical .mp4 copy of the input.
                native = traceback.format_exc()
                row = run_stabcli(mp4_copy(clip, inp, task["workdir"]), out, mode, fps, task["trace_dir"], clip)
                row.native_error = native
                row.note = (f"stabilize_file crashed on the {os.path.splitext(inp)[1]} input "
                            f"({native.strip().splitlines()[-1][:100]}); ran on a lossless .mp4 copy")
        sc = score_pair(inp, out)
        row.frames = row.frames or sc["frames"]
        if is_ff(mode):
            row.fps = sc["frames"] / row.seconds if row.seconds > 0 else float("nan")
        row.jitter_px = sc["jitter_px"]
        row.ratio = sc["input_jitter_px"] / sc["jitter_px"] if sc["jitter_px"] > 0 else float("inf")
        row.ratio_1x = row.ratio * row.zoom
        row.black_pct = 100.0 * sc["black_border_share"]
        row.stability, row.cropping, row.distortion = sc["stability"], sc["cropping_ratio"], sc["distortion"]
        row.itf_db = sc["itf_psnr_db"]
        return row
    except (KeyboardInterrupt, MemoryError):
        raise
    except Exception:
        return Row(clip, mode, error=traceback.format_exc())
    finally:
        if out and not task["keep"]:
            for p in (out, out + ".trf"):
                if os.path.exists(p):
                    os.remove(p)


def fmt(v, spec: str, none: str = "-") -> str:
    if v is None or (isinstance(v, float) and v != v):
        return none
    return format(v, spec)


def print_table(rows: list[Row], file=sys.stdout) -> None:
    head = ["clip", "mode", "frames", "stability", "jitter px", "ratio", "zoom", "ratio@1x", "crop", "distort",
            "black +%", "fps", "fallback", "limited"]
    body = []
    for r in rows:
        mode = r.mode + ("*" if r.note else "")
        if r.error:
            body.append([r.clip, mode, "ERROR"] + [""] * (len(head) - 3))
            continue
        black = fmt(r.black_pct, "+.2f")
        body.append([r.clip, mode, str(r.frames), fmt(r.stability, ".3f"), fmt(r.jitter_px, ".2f"), fmt(r.ratio, ".2f"),
                     fmt(r.zoom, ".3f"), fmt(r.ratio_1x, ".2f"), fmt(r.cropping, ".3f"), fmt(r.distortion, ".3f"), black,
                     fmt(r.fps, ".1f"), fmt(r.fallbacks, "d"), fmt(r.limited, "d")])
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)]
    line = "  ".join(h.ljust(w) if i < 2 else h.rjust(w) for i, (h, w) in enumerate(zip(head, widths)))
    print(line, file=file)
    print("-" * len(line), file=file)
    prev = None
    for b in body:
        if prev is not None and b[0] != prev:
            print(file=file)
        prev = b[0]
        print("  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(b, widths))), file=file)
    notes = sorted({(r.clip, r.note) for r in rows if r.note})
    for clip, note in notes:
        print(f"* {clip}: {note}", file=file)


def _by(rows: list[Row], mode: str) -> dict[str, Row]:
    return {r.clip: r for r in rows if r.mode == mode and not r.error}


def _median(values) -> float:
    import statistics

    vals = [v for v in values if v == v]
    return statistics.median(vals) if vals else float("nan")


def print_medians(rows: list[Row], file=sys.stdout) -> None:
    """Median over the clips every mode was scored on, per mode."""
    modes = list(dict.fromkeys(r.mode for r in rows if not r.error))
    clips = set.intersection(*(set(_by(rows, m)) for m in modes)) if modes else set()
    if not clips:
        return
    print(f"\nmedian over the {len(clips)} clips every mode was scored on:", file=file)
    print(f"{'mode':<9} {'stability':>9} {'jitter px':>9} {'ratio@1x':>8} {'crop':>6} {'distort':>7} "
          f"{'black +%':>8} {'fps':>6}", file=file)
    for m in modes:
        rs = [_by(rows, m)[c] for c in clips]
        print(f"{m:<9} {_median(r.stability for r in rs):9.3f} {_median(r.jitter_px for r in rs):9.2f} "
              f"{_median(r.ratio_1x for r in rs):8.2f} {_median(r.cropping for r in rs):6.3f} "
              f"{min(r.distortion for r in rs):7.3f} {max(r.black_pct for r in rs):+8.2f} "
              f"{_median(r.fps for r in rs):6.1f}", file=file)
    print("(distort: the worst clip; black +%: the worst clip)", file=file)


def print_targets(rows: list[Row], file=sys.stdout) -> None:
    """The quality bar of the issue, checked on this run (skipped for what was not run)."""
    vs, ds = _by(rows, "vidstab"), _by(rows, "deshake")
    lines = []

    def check(name: str, ok: bool, detail: str) -> None:
        lines.append(f"  {'PASS' if ok else 'MISS'}  {name}: {detail}")

    k = _by(rows, "kalman")
    both = sorted(set(k) & set(vs))
    if both:
        # Jitter compared at the input's scale (ratio@1x), as the zoom of each tool differs.
        mk, mv = _median(k[c].ratio_1x for c in both), _median(vs[c].ratio_1x for c in both)
        check("kalman residual jitter <= vid.stab two-pass, median clip", mk >= mv,
              f"jitter ratio@1x median {mk:.2f} vs vid.stab {mv:.2f}")
    both = sorted(set(k) & set(ds))
    if both:
        # At the input's scale (kalman's 1.11 zoom magnifies what shake it keeps), and as shown.
        worse = [c for c in both if k[c].jitter_px / k[c].zoom >= ds[c].jitter_px / ds[c].zoom]
        worse_shown = [c for c in both if k[c].jitter_px >= ds[c].jitter_px]
        check("kalman better than deshake on every clip", not worse,
              f"{len(both) - len(worse)}/{len(both)} clips at 1x" + (f"; not on {', '.join(worse)}" if worse else "")
              + f"; {len(both) - len(worse_shown)}/{len(both)} by the jitter shown")
    if k:
        low = [c for c in k if not k[c].cropping >= 0.88]
        black = [c for c in k if k[c].black_pct > 0.05]
        check("kalman cropping ratio >= 0.88", not low, "every clip" if not low else f"not on {', '.join(low)}")
        check("kalman adds no black border", not black, "none" if not black else f"on {', '.join(black)}")
    for mode, margin in (("lag", 0.0), ("l1", 0.03)):
        m = _by(rows, mode)
        both = sorted(set(m) & set(vs))
        if not both:
            continue
        diff = _median(m[c].stability - vs[c].stability for c in both)
        check(f"{mode} stability >= vid.stab two-pass{f' + {margin:g}' if margin else ''}, median clip",
              diff >= margin, f"median of per-clip differences {diff:+.3f} (median {mode} "
              f"{_median(m[c].stability for c in both):.3f}, vid.stab {_median(vs[c].stability for c in both):.3f})")
        if mode == "l1":
            dc = _median(m[c].cropping - vs[c].cropping for c in both)
            check("l1 cropping ratio >= vid.stab's, median clip", dc >= 0,
                  f"median of per-clip differences {dc:+.3f}")
            worst = min(m[c].distortion for c in m)
            check("l1 distortion >= 0.98 everywhere", worst >= 0.98, f"worst clip {worst:.3f}")
    if lines:
        print("\ntargets (issue 5):", file=file)
        for ln in lines:
            print(ln, file=file)


def print_traces(rows: list[Row], file=sys.stdout) -> None:
    rs = [r for r in rows if r.trace and not r.error]
    if not rs:
        return
    print("\nstabcli per-frame trace (stabcli's own LK path, not the independent metric; "
          "hf = RMS x/y high-pass of the path, px):", file=file)
    head = ["clip", "mode", "lim", "lim f mean", "lim f min", "fail", "inl med", "inl p10", "corr mean",
            "corr max", "raw hf", "shown hf", "hf @lim", "hf free", "methods / longest limited runs (s)"]
    body = []
    for r in rs:
        t = r.trace
        meth = ",".join(f"{k}:{v}" for k, v in sorted(t["methods"].items()))
        segs = " ".join(f"{a:.1f}-{b:.1f}({n})" for a, b, n in t["worst_segments"])
        body.append([r.clip, r.mode, str(t["limited"]), f"{t['limit_factor_mean']:.2f}", f"{t['limit_factor_min']:.2f}",
                     str(t["failures"]), f"{t['inliers_median']:.0f}", f"{t['inliers_p10']:.0f}",
                     f"{t['corr_mean_px']:.1f}", f"{t['corr_max_px']:.1f}", f"{t['raw_hf_px']:.2f}",
                     f"{t['shown_hf_px']:.2f}", f"{t['shown_hf_limited_px']:.2f}", f"{t['shown_hf_free_px']:.2f}",
                     f"{meth}  {segs}"])
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    just = lambda i, c, w: c.ljust(w) if i in (0, 1, len(head) - 1) else c.rjust(w)  # noqa: E731
    print("  ".join(just(i, h, w) for i, (h, w) in enumerate(zip(head, widths))).rstrip(), file=file)
    for b in body:
        print("  ".join(just(i, c, w) for i, (c, w) in enumerate(zip(b, widths))).rstrip(), file=file)
    for r in rs:
        if r.fallback_reasons:
            print(f"  {r.clip} {r.mode} fallbacks: " + ", ".join(f"{k}: {v}" for k, v in r.fallback_reasons.items()),
                  file=file)


def collect_clips(args) -> list[str]:
    if args.clips:
        if not os.path.isdir(args.clips):
            print(f"quality: {args.clips}: not a folder", file=sys.stderr)
            return []
        return qu.find_clips(args.clips)
    clips = []
    if os.path.isdir(SHARED):
        clips += qu.find_clips(SHARED)
    else:
        print(f"quality: skipping the shared clips: {SHARED} not found")
    clips += qu.find_clips(SAMPLES, (".mp4",))
    return clips


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", metavar="DIR", help="score the videos in DIR instead of ../shared/videos and sample_videos/")
    ap.add_argument("--modes", default=",".join(STAB_MODES),
                    help=f"stabcli smoothers to run, comma-separated (default: {','.join(STAB_MODES)})")
    ap.add_argument("--baselines", default="vidstab,deshake",
                    help="ffmpeg baselines, comma-separated; '' for none (default: vidstab,deshake)")
    ap.add_argument("--quick", action="store_true", help=f"only the first {QUICK_FRAMES} frames of each clip")
    ap.add_argument("--max-frames", type=int, default=None, metavar="N", help="cut each clip to N frames (like --quick)")
    ap.add_argument("--only", default="", metavar="SUBSTR,...", help="run only clips whose file name contains one of these")
    ap.add_argument("--jobs", type=int, default=2,
                    help="outputs made and scored at once (default 2, to fit the default run in ~10 min on 2 cores; "
                         "use 1 for fps figures not shared with another job)")
    ap.add_argument("--out", metavar="DIR", help="keep the outputs in DIR (default: a temp folder, deleted)")
    ap.add_argument("--trace", metavar="DIR", help="write the per-frame trace of every stabcli run as CSV into DIR")
    ap.add_argument("--json", metavar="FILE", help="also write all rows (with trace summaries) as JSON")
    args = ap.parse_args(argv)

    # Import all of stabcli now: the run then measures one version of it even if files change meanwhile.
    import stabcli.cli  # noqa: F401
    import stabcli.job  # noqa: F401
    from stabcli.smoothing import REGISTRY

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    def mode_ok(m):
        try:
            name, delay, crop, _ = split_mode(m)
        except ValueError:
            return False
        return name in REGISTRY and 0 <= delay <= 5 and 0 <= (crop or 0) < 50

    bad = [m for m in modes if not mode_ok(m)]
    if bad:
        ap.error(f"unknown smoother(s) {', '.join(bad)} (choose from {', '.join(sorted(REGISTRY))})")
    baselines = [b.strip() for b in args.baselines.split(",") if b.strip()]
    bad = [b for b in baselines if not is_ff(b)]
    if bad:
        ap.error(f"unknown baseline(s) {', '.join(bad)} (choose from {', '.join(FF_MODES)})")
    if args.jobs < 1:
        ap.error("--jobs must be >= 1")
    max_frames = args.max_frames or (QUICK_FRAMES if args.quick else None)

    clips = collect_clips(args)
    if args.only:
        keys = [k for k in args.only.split(",") if k]
        clips = [c for c in clips if any(k in os.path.basename(c) for k in keys)]
    if not clips:
        print("quality: no clips to score; nothing to do")
        return 0

    if baselines:
        if not qu.have_ffmpeg():
            print("quality: ffmpeg not on PATH: vid.stab and deshake baselines skipped")
            baselines = []
        else:
            have = qu.ffmpeg_filters()
            for b, filt in (("vidstab", "vidstabtransform"), ("deshake", "deshake")):
                if b in baselines and filt not in have:
                    print(f"quality: this ffmpeg has no {filt} filter: {b} baseline skipped")
                    baselines.remove(b)

    for d in (args.out, args.trace):
        if d:
            os.makedirs(d, exist_ok=True)
    tmp = tempfile.TemporaryDirectory(prefix="stabq-")
    work = args.out or tmp.name
    t_start = time.perf_counter()
    try:
        load0 = os.getloadavg()[0]
    except (OSError, AttributeError):
        load0 = float("nan")
    header = [f"{len(clips)} clips; stabcli modes {','.join(modes)}; baselines {','.join(baselines) or 'none'}"
              f"{f'; first {max_frames} frames of each clip' if max_frames else ''}; jobs {args.jobs}",
              "stabcli config: " + ", ".join(f"{k}={v}" for k, v in cli_defaults().items()),
              f"stabcli code: {code_state()}"]
    for h in header:
        print(f"quality: {h}", file=sys.stderr)

    rows: list[Row] = []
    errors_in: list[Row] = []
    pool = ThreadPoolExecutor(max_workers=args.jobs) if args.jobs > 1 else None
    futures: list = []
    try:
        tasks = []
        for clip_path in clips:
            name = os.path.splitext(os.path.basename(clip_path))[0]
            inp = clip_path
            try:
                if max_frames:
                    inp = os.path.join(tmp.name, f"{name}.cut.mp4")
                    qu.cut_clip(clip_path, inp, max_frames)
                info = qu.probe(inp)
            except (KeyboardInterrupt, MemoryError):
                raise
            except Exception:
                errors_in.append(Row(name, "input", error=traceback.format_exc()))
                print(f"quality: {name}: cannot read the input", file=sys.stderr)
                continue
            # Interleave stabcli runs with ffmpeg runs, so that with 2 jobs one of each tends to run at once.
            order = ["input"]
            ff = list(baselines)
            for m in modes:
                order.append(m)
                if ff:
                    order.append(ff.pop(0))
            order += ff
            for m in order:
                tasks.append(dict(clip=name, mode=m, inp=inp, fps=info["fps"], info=info, trace_dir=args.trace,
                                  out=None if m == "input" else os.path.join(work, f"{name}.{m.replace('/', '_crop')}.mp4"),
                                  workdir=tmp.name, keep=bool(args.out)))

        def done(row: Row, task: dict) -> None:
            status = "ERROR" if row.error else f"jitter {row.jitter_px:6.2f} px" + (" *" if row.note else "")
            print(f"quality: {row.clip:<36} {row.mode:<9} {status}   [{time.perf_counter() - t_start:5.0f} s]",
                  file=sys.stderr, flush=True)

        results: list[Row] = []
        if pool:
            futures = [(pool.submit(run_task, t), t) for t in tasks]
            for f, t in futures:
                r = f.result()
                done(r, t)
                results.append(r)
        else:
            for t in tasks:
                r = run_task(t)
                done(r, t)
                results.append(r)
    except KeyboardInterrupt:
        print("quality: interrupted; the table holds what was finished", file=sys.stderr)
        results = [f.result() for f, _ in futures if f.done() and not f.cancelled()] if pool else results
    finally:
        if pool:
            pool.shutdown(wait=True, cancel_futures=True)
        tmp.cleanup()

    rows = errors_in + results
    total = time.perf_counter() - t_start
    print()
    for h in header:
        print(f"# {h}")
    print_table(rows)
    print_medians(rows)
    print_targets(rows)
    print_traces(rows)
    for r in rows:
        if r.error:
            print(f"\n{r.clip} {r.mode} failed:\n{r.error}")
        if r.native_error:
            print(f"\n{r.clip} {r.mode}: stabilize_file crashed on the original input (then ran on an .mp4 copy):\n"
                  f"{r.native_error}")
    try:
        load = " (load average now {:.1f} / {:.1f} / {:.1f} on {} cores; was {:.1f} at the start)".format(
            *os.getloadavg(), os.cpu_count(), load0)
    except (OSError, AttributeError):
        load = ""
    print(f"\ntotal {total:.0f} s ({total / 60:.1f} min) for {len(clips)} clips"
          f"{f', first {max_frames} frames each' if max_frames else ''}, {args.jobs} job(s){load}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"seconds": total, "max_frames": max_frames, "header": header, "rows": [asdict(r) for r in rows]},
                      fh, indent=1, default=float)
    return 1 if any(r.error or r.native_error for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
