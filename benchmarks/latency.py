"""Live latency of stabcli: per-frame work and read-to-written time, paced at the clip's rate. One table.

For each feed (640x360, 640x360 at 60 fps, 1280x720 and 1920x1080 by default;
``WxH`` runs at ``--fps``, ``WxH@FPS`` at its own rate) a synthetic shaky clip
of ``--seconds`` seconds is rendered with :mod:`stabcli.synth` and written as
H.264 in Matroska (``synth.write_clip``). Then, each in a
fresh process, the CLI rehearses a live feed from it::

    stabilize CLIP -o OUT --realtime --stats-json J -q

* ``file``: OUT is an .mp4 file;
* ``pipe``: OUT is ``-`` with ``--format mpegts``, its stdout drained by a
  reader thread as fast as it can (the bytes are thrown away);
* ``fast``: the file figures beside the live ones: OUT an .mp4 file, without
  ``--realtime`` (read as fast as the work goes, file x264 preset veryfast),
  so fps is the rate stabcli holds and read->written is mostly the queue;
* ``baseline``: each of the two again with ``--smoother none --crop 0``. The
  baseline still decodes, analyses the motion and encodes, but applies no
  correction, and with no crop zoom the warp is skipped altogether: the
  difference to the default run is the smoother, the crop-budget limiter and
  the full-resolution warp (plus the encoder seeing different pictures).

``--realtime`` paces the reader at the clip's own timestamps (each packet
is decoded at its decode time, as a live feed's is when it arrives, not ahead
of it on top of the work on the frame before) and turns on the live policy (x264 zerolatency, packets flushed as muxed, the oldest
queued frame dropped when stabcli falls behind). The figures are the ones
``--stats-json`` writes (``stabcli/latency.py``): *work* is
``Stabilizer.push`` alone; *read->encoder* and *read->written* run from the
moment the reader thread had the frame to the moment it was handed to the
encoder, and to the moment the encoder and muxer returned (bytes out).
Percentiles come from a log histogram with 2 % bins: a value is the upper
edge of its bin. ``-q`` only silences the progress bar, which runs after a
frame's latency has been taken.

The clips are Matroska; any container works since the sink labels frames
with the codec's time base (an MP4 input into an MPEG-TS pipe used to fail
when the muxer changed the stream's time base at its header).

The targets checked are those of the project's issue: stabilization work
p99 <= 10 ms at 720p30 and <= 20 ms at 1080p30; read->written p99 under one
frame period at 720p30 (33.3 ms) and at 640x360@60 (16.7 ms), and <= 50 ms at
1080p30 with no frame dropped. Latencies only cover the frames that were
delivered, so a target met while frames were dropped is flagged.

The cost of the live view (``--view``) is measured at 1280x720 when that
size is run: the same clip stabilized as fast as it goes (no ``--realtime``,
so the figure is the stabilizer's rate, not the clip's) without the view,
with ``--view 127.0.0.1:PORT`` and no page open, and with a page: a client
in this process that does what the page does (asks for the next picture as
soon as it has the last one, and reads the event stream). The three run in
turn, ``--view-pairs`` times, and the medians are compared (target: fps
with a page within 5 % of fps without the view), with the CPU time per frame
(steadier than fps on a shared machine) and the stabilization work's p50 (the
stabilizer's own thread: the tap only keeps references there). One paced
run with a page gives the live latency with the view, for the table's
``file`` row.

Usage::

    python benchmarks/latency.py [--seconds N] [--sizes 640x360,640x360@60,1280x720,1920x1080] [--fps 30]
                                 [--profile] [--smoothers-only]
    python benchmarks/latency.py --view-only [--view-pairs 3]    # only the --view cost at 720p
    python benchmarks/latency.py --stages --sizes 1280x720 [--threads default:default,1:1] [--repeat 3]

First, each live smoother's own time per frame (``push`` + ``applied``, the
fastest of three passes per frame) on the largest size's camera path, at each
rate that size is asked for (``1920x1080,1920x1080@60``: both), with the
planner's target (p99 <= 1 ms) checked; ``--smoothers-only`` stops there.

``--stages`` (with ``--threads CV:X264,...`` and ``--repeat N``) only runs
each feed live in-process with every stage of ``Stabilizer.push`` timed per
frame (analysis copy, blank/cut checks, LK, corner detection, the fit, phase
correlation, the warp, the rest), p50/p99 and the mean in the slowest 1 %
of frames, beside the push's own thread CPU time: a spike with little CPU is
a wait for a core, not work. ``--before-checkout DIR`` runs each feed's file
outputs with the stabcli of DIR first, in the same run; ``--repeat N`` (without
``--stages``) runs every row N times in turn (before, now, before, now...) and
adds a table of the medians: on a shared machine one run's p99 moves with the
load by more than most changes are worth.

``--profile`` adds a cProfile of ``Stabilizer.push`` over 200 frames of the
largest clip (top entries by own time). The machine may be shared and has
few cores: the load average is printed before and after, and the one-minute
load before each run is a column of the table. Each row is one run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from _util import (
    Measured,
    failure,
    format_table,
    git_revision,
    print_end,
    run_child_script,
    run_measured,
    run_measured_drained,
    source_fingerprint,
)

ROOT = Path(__file__).resolve().parent.parent
FPS = 30  # of a feed given as WxH, unless --fps says otherwise
DEFAULT_SIZES = "640x360,640x360@60,1280x720,1920x1080"
# (width, height, fps) -> p99 limit of the stabilization work, ms (the targets).
WORK_P99_TARGET_MS = {(1280, 720, 30): 10.0, (1920, 1080, 30): 20.0}
# (width, height, fps) -> p99 limit of read->written, ms: one frame period, 50 ms at 1080p30.
WRITTEN_P99_TARGET_MS = {(1280, 720, 30): 1000 / 30, (640, 360, 60): 1000 / 60, (1920, 1080, 30): 50.0}
BASELINE_ARGS = ["--smoother", "none", "--crop", "0"]
#: file and pipe: paced live runs; fast: the same clip to a file as fast as it goes (the file figures)
OUTPUTS = ("file", "pipe", "fast")


# --------------------------------------------------------------------------------------------
# Child side: each function runs in a fresh interpreter and returns a JSON-able dict.
# --------------------------------------------------------------------------------------------

def child_render(width: str, height: str, seconds: str, out: str, fps: str = str(FPS)) -> dict:
    """Render a shaky clip with :mod:`stabcli.synth` and write it with ``synth.write_clip``.

    Rendered without noise (drawing it at 1080p is slow); a cycled bank of
    noise frames (``speed.noise_bank``) is added with a saturating add. Shake
    and pan are proportional to the width, as in ``benchmarks/speed.py``; the
    same camera path (in seconds) at any frame rate.
    """
    import cv2
    from speed import noise_bank

    from stabcli import synth

    w, h, rate = int(width), int(height), float(fps)
    n = max(2, round(float(seconds) * rate))
    path = synth.shaky_path(n, rate, shake_px=0.01 * w, shake_deg=0.4, pan_px_per_s=0.05 * w, seed=1)
    span = int(abs(path.x_px).max() + abs(path.y_px).max()) + 2
    canvas = synth.make_canvas(int(w * 1.6) + 2 * span, int(h * 1.6) + 2 * span, seed=1)
    noise = noise_bank(w, h)
    frames = (cv2.add(img, noise[i % len(noise)], dtype=cv2.CV_8U)
              for i, img in enumerate(synth.render(canvas, path, (w, h), noise_sigma=0.0)))
    written = synth.write_clip(out, frames, fps=rate)
    return {"frames": written}


def child_env() -> dict:
    from speed import child_env as speed_env

    return speed_env()


def child_profile(clip: str, frames: str, top: str) -> dict:
    """cProfile ``Stabilizer.push`` (default configuration) over the first ``frames`` frames."""
    import cProfile
    import io
    import pstats

    from stabcli.io import open_source
    from stabcli.io.sources import SourceOptions
    from stabcli.pipeline import Stabilizer

    n = int(frames)
    src = open_source(clip, SourceOptions(copy_audio=False))
    fps = src.info.fps
    imgs = []
    for fr in src:
        imgs.append((fr.image, fr.time_s if fr.time_s == fr.time_s else None))
        if len(imgs) >= n:
            break
    src.close()  # its decoder threads would compete with push
    stab = Stabilizer(fps=fps)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for img, t in imgs:
        stab.push(img, t)
    prof.disable()
    seconds = time.perf_counter() - t0
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(int(top))
    text = buf.getvalue()
    start = text.find("   ncalls")  # drop pstats' preamble; keep the column header and the rows
    return {"frames": len(imgs), "seconds": seconds, "text": text[start:] if start >= 0 else text}


def child_smoothers(width: str, height: str, seconds: str, fps: str = str(FPS)) -> dict:
    """Each live smoother's own time per frame (``push`` + ``applied``) on the clip's camera path.

    The path is the one ``child_render`` draws (same shake and pan), in full-resolution
    pixels; the smoother sees it with the default crop at that size. Three passes, the
    fastest time of each frame kept, so a preemption by another process on a shared
    machine is not taken for the smoother's cost.
    """
    import numpy as np

    from stabcli import synth
    from stabcli.config import RenderConfig, SmoothingConfig
    from stabcli.smoothing import make_smoother

    w, h, rate = int(width), int(height), float(fps)
    n = max(2, round(float(seconds) * rate))
    truth = synth.shaky_path(n, rate, shake_px=0.01 * w, shake_deg=0.4, pan_px_per_s=0.05 * w, seed=1)
    path = np.stack([-truth.x_px, -truth.y_px, -truth.angle_rad, np.zeros(n)], 1)
    out = {}
    for label, cfg in (("kalman", SmoothingConfig(method="kalman")), ("kalman-cv", SmoothingConfig(method="kalman-cv")),
                       ("imm", SmoothingConfig(method="imm")), ("planner", SmoothingConfig(method="planner")),
                       ("planner --delay 2", SmoothingConfig(method="planner", delay_frames=2)),
                       ("planner-hp", SmoothingConfig(method="planner-hp")),
                       ("planner-hp --delay 2", SmoothingConfig(method="planner-hp", delay_frames=2))):
        passes = []
        for _ in range(3):
            sm = make_smoother(cfg, rate, (w, h), RenderConfig().zoom)
            ts = []
            for p in path:
                t0 = time.perf_counter()
                for s in sm.push(p, 1.0 / rate):
                    sm.applied(s.index, s.path, 0.0)
                ts.append(time.perf_counter() - t0)
            passes.append(ts)
        best = np.min(passes, axis=0) * 1e3
        out[label] = {"p50_ms": float(np.percentile(best, 50)), "p99_ms": float(np.percentile(best, 99)),
                      "max_ms": float(best.max())}
    return {"frames": n, "fps": rate, "smoothers": out}


#: Stages timed inside Stabilizer.push by ``--stages``, in the order they run.
STAGES = ("analysis copy", "checks", "LK", "detect", "fit", "phase", "warp")


def child_stages(clip: str, out: str, cv_threads: str, x264_threads: str) -> dict:
    """A paced live run (``stabilize_file(..., realtime=True)``, decoder and encoder threads running)
    with each stage of ``Stabilizer.push`` timed per frame.

    The stages are timed by wrapping the functions that do them (the analysis
    copy, the blank/cut checks, LK forward + backward, corner detection, the
    RANSAC fit, phase correlation, the warp); "other" is the rest of ``push``
    (smoother, limiter, records). The thread's own CPU time beside each push's
    wall time tells work from waiting for a core (with OpenCV's worker threads,
    ``cv_threads`` != 1, CPU spent on them is not the thread's).
    """
    import types
    from collections import defaultdict

    import cv2
    import numpy as np

    import stabcli.motion.estimator as est_mod
    import stabcli.pipeline as pl
    from stabcli.io.sinks import SinkOptions
    from stabcli.job import stabilize_file
    from stabcli.render import warp as warp_mod

    if cv_threads != "default":
        cv2.setNumThreads(int(cv_threads))
    cur: dict[str, float] = defaultdict(float)
    frames: list[dict] = []

    def timed(fn, label):
        def inner(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                cur[label] += time.perf_counter() - t0
        return inner

    # The estimator's cv2, with the calls it makes wrapped; the real module stays untouched.
    proxy = types.SimpleNamespace(**{k: getattr(cv2, k) for k in dir(cv2) if not k.startswith("__")})
    proxy.calcOpticalFlowPyrLK = timed(cv2.calcOpticalFlowPyrLK, "LK")
    for name in ("estimateAffinePartial2D", "estimateAffine2D", "findHomography"):
        setattr(proxy, name, timed(getattr(cv2, name), "fit"))
    for name in ("meanStdDev", "compareHist", "calcHist", "normalize"):
        setattr(proxy, name, timed(getattr(cv2, name), "checks"))
    est_mod.cv2 = proxy
    est_mod.detect_bucketed = timed(est_mod.detect_bucketed, "detect")
    est_mod.MotionEstimator._phase = timed(est_mod.MotionEstimator._phase, "phase")
    pl.analysis_gray = timed(pl.analysis_gray, "analysis copy")
    warp_mod.Renderer.warp = timed(warp_mod.Renderer.warp, "warp")
    push = pl.Stabilizer.push_tagged  # what the frame loop calls

    def push_timed(self, *a, **k):
        cur.clear()
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return push(self, *a, **k)
        finally:
            rec = dict(cur)
            rec["push"] = time.perf_counter() - t0
            rec["push cpu"] = time.thread_time() - c0
            frames.append(rec)

    pl.Stabilizer.push_tagged = push_timed
    import resource

    extra = {} if x264_threads == "default" else {"threads": x264_threads}
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    res = stabilize_file(clip, out, sink_opts=SinkOptions(extra=extra), overwrite=True, realtime=True)
    table = {k: np.array([f.get(k, 0.0) for f in frames]) * 1e3 for k in (*STAGES, "push", "push cpu")}
    table["other"] = table["push"] - sum(table[k] for k in STAGES)
    slow = table["push"] >= np.percentile(table["push"], 99)
    stats = {k: {"p50": float(np.percentile(table[k], 50)), "p99": float(np.percentile(table[k], 99)),
                 "mean": float(table[k].mean()), "slow mean": float(table[k][slow].mean())}
             for k in (*STAGES, "other", "push", "push cpu")}
    lat = res.latency.as_dict()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    cpu_ms = 1e3 * (ru.ru_utime - ru0.ru_utime + ru.ru_stime - ru0.ru_stime) / max(1, len(frames))
    return {"frames": len(frames), "slow": int(slow.sum()), "stages": stats, "dropped": lat["dropped"],
            "process_cpu_ms": cpu_ms, "involuntary_switches": ru.ru_nivcsw - ru0.ru_nivcsw,
            "written_p99": lat["read_to_written_ms"]["p99_ms"], "work_p99": lat["work_ms"]["p99_ms"]}


def stage_lines(report: dict, label: str) -> list[str]:
    st = report["stages"]
    rows = [[k, f"{v['p50']:.2f}", f"{v['p99']:.2f}", f"{v['mean']:.2f}", f"{v['slow mean']:.2f}"]
            for k, v in st.items()]
    head = [f"{label}: stage", "p50 ms", "p99 ms", "mean ms", f"mean in the slowest 1 % ({report['slow']})"]
    return [format_table(head, rows),
            f"  {report['frames']} frames, {report['dropped']} dropped, process CPU {report['process_cpu_ms']:.1f} ms "
            f"a frame (all threads); work p99 {report['work_p99']:.1f} ms, "
            f"read->written p99 {report['written_p99']:.1f} ms"]


def smoother_lines(report: dict, size: tuple[int, int]) -> list[str]:
    sm = report["smoothers"]
    base = sm["kalman"]["p99_ms"]
    feed = feed_name(size[0], size[1], report["fps"])
    lines = [f"smoother time per frame at {feed} ({report['frames']} frames, fastest of 3 passes):"]
    for label, r in sm.items():
        lines.append(f"  {label:<18} p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  max {r['max_ms']:.3f} ms"
                     f"  (p99 {r['p99_ms'] / base:.1f}x kalman's)")
    for name in ("planner", "planner-hp"):
        p99 = sm[name]["p99_ms"]
        lines.append(f"  target {name} p99 <= 1 ms: {'met' if p99 <= 1.0 else 'MISSED'} ({p99:.3f} ms)")
    return lines


CHILD_IMPORTS = ["av", "cv2", "numpy", "stabcli.io", "stabcli.pipeline", "stabcli.synth"]


def child_main(kind: str, args: list[str]) -> None:
    sys.path.insert(0, str(ROOT))  # this checkout, even if another stabcli is installed
    job = {"render": child_render, "env": child_env, "profile": child_profile, "smoothers": child_smoothers,
           "stages": child_stages}[kind]
    for name in CHILD_IMPORTS:
        importlib.import_module(name)
    report = job(*args)
    print(json.dumps(report), flush=True)


# --------------------------------------------------------------------------------------------
# Parent side: standard library only, so it takes little memory and CPU from the runs.
# --------------------------------------------------------------------------------------------

def run_child(kind: str, *args: str) -> Measured:
    """Run one child job of this script in a fresh interpreter."""
    return run_child_script(__file__, kind, *args)


@dataclass
class Run:
    """One live run of the CLI: its settings, its process figures, and the --stats-json it wrote."""

    size: tuple[int, int]
    fps: float
    output: str  # one of OUTPUTS
    baseline: bool
    load1: float
    measured: Measured | None = None
    stats: dict | None = None
    stdout_bytes: int = 0
    note: str = ""
    #: x264 preset forced with --preset (the "before" rows); None: the live default the run chose
    preset: str | None = None
    #: output bitrate of a file run, Mbit/s (the compression the live preset costs)
    mbps: float | None = None
    #: run with the stabcli of --before-checkout
    before: bool = False

    @property
    def label(self) -> str:
        w, h = self.size
        forced = f" --preset {self.preset}" if self.preset else ""
        return (f"{feed_name(w, h, self.fps)} {self.output}{' baseline' if self.baseline else ''}{forced}"
                f"{' (before)' if self.before else ''}")


def stabilize_cmd(clip: str, out: str, stats_json: str, baseline: bool, realtime: bool = True) -> list[str]:
    """``python -m stabcli`` from the checkout's root: the checkout is what runs."""
    cmd = [sys.executable, "-m", "stabcli", clip, "-o", out, "--stats-json", stats_json, "-q", "-y"]
    cmd += ["--realtime"] if realtime else []
    if out == "-":
        cmd += ["--format", "mpegts"]
    return cmd + (BASELINE_ARGS if baseline else [])


def live_run(clip: str, tmp: str, size: tuple[int, int], fps: float, output: str, baseline: bool,
             preset: str | None = None, checkout: str | None = None) -> Run:
    """One paced run; ``checkout``: run the stabcli of that directory instead of this checkout's."""
    w, h = size
    tag = f"{w}x{h}@{fps:g}.{output}.{'base' if baseline else 'stab'}.{preset or 'auto'}.{'before' if checkout else 'now'}"
    stats_json = os.path.join(tmp, f"{tag}.json")
    out = "-" if output == "pipe" else os.path.join(tmp, f"{tag}.mp4")
    run = Run(size, fps, output, baseline, os.getloadavg()[0], preset=preset, before=bool(checkout))
    cmd = stabilize_cmd(clip, out, stats_json, baseline, realtime=output != "fast")
    cmd += ["--preset", preset] if preset else []
    cwd = checkout or str(ROOT)
    if output == "pipe":
        m, run.stdout_bytes = run_measured_drained(cmd, cwd=cwd)
    else:
        m = run_measured(cmd, cwd=cwd)
    run.measured = m
    if not m.ok:
        run.note = failure(m)
    elif not os.path.exists(stats_json):
        run.note = "no --stats-json written"
    else:
        with open(stats_json) as f:
            run.stats = json.load(f)
        if output == "pipe" and run.stdout_bytes == 0:
            run.note = "nothing came out of stdout"
    if output != "pipe" and os.path.exists(out):
        if run.stats and run.stats.get("seconds"):
            run.mbps = os.path.getsize(out) * 8 / 1e6 / (run.stats["frames"] / fps or 1)
        os.remove(out)  # ~10 s of 1080p each: do not let them pile up in /tmp
    return run


# --------------------------------------------------------------------------------------------
# The live view's cost (--view): as fast as it goes, without the view, with it, with a page.
# --------------------------------------------------------------------------------------------

VIEW_SIZE = (1280, 720)
VIEW_MODES = ("no view", "view, no page", "view + page")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PageClient:
    """What the view's page does, in this process: the next picture as soon as the last is in, and the events."""

    def __init__(self, port: int):
        import threading

        self.port = port
        self.pictures = 0
        self.picture_bytes = 0
        self.events = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._pictures, daemon=True),
                         threading.Thread(target=self._events, daemon=True)]

    def start(self) -> PageClient:
        for t in self._threads:
            t.start()
        return self

    def _connect(self):
        import http.client

        while not self._stop.is_set():
            try:
                conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
                conn.connect()
                return conn
            except OSError:
                time.sleep(0.05)  # the run has not bound its port yet
        return None

    def _pictures(self) -> None:
        after = 0
        conn = self._connect()
        while conn is not None and not self._stop.is_set():
            try:
                conn.request("GET", f"/frame.jpg?after={after}")
                r = conn.getresponse()
                body = r.read()
            except OSError:
                return  # the run ended
            if r.status == 410:
                return
            if r.status == 200:
                after = int(r.getheader("X-Seq"))
                self.pictures += 1
                self.picture_bytes += len(body)

    def _events(self) -> None:
        conn = self._connect()
        if conn is None:
            return
        try:
            conn.request("GET", "/events")
            r = conn.getresponse()
            for line in r:
                self.events += line.startswith(b"event:")
                if line.startswith(b"event: end") or self._stop.is_set():
                    return
        except OSError:
            return

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=15)


def view_run(clip: str, tmp: str, mode: str, realtime: bool = False) -> tuple[Measured, dict | None, PageClient | None]:
    """One run of ``clip`` in ``mode`` (see VIEW_MODES); its process figures, --stats-json and page client."""
    stats_json = os.path.join(tmp, "view.json")
    out = os.path.join(tmp, "view.mp4")
    cmd = [sys.executable, "-m", "stabcli", clip, "-o", out, "--stats-json", stats_json, "-q", "-y"]
    cmd += ["--realtime"] if realtime else []
    page = None
    if mode != "no view":
        port = free_port()
        cmd += ["--view", f"127.0.0.1:{port}"]
        if mode == "view + page":
            page = PageClient(port).start()
    if os.path.exists(stats_json):
        os.remove(stats_json)
    m = run_measured(cmd, cwd=str(ROOT))
    if page is not None:
        page.stop()
    stats = None
    if m.ok and os.path.exists(stats_json):
        with open(stats_json) as f:
            stats = json.load(f)
    if os.path.exists(out):
        os.remove(out)
    return m, stats, page


def view_cost(clip: str, tmp: str, pairs: int) -> list[str]:
    """The lines of the --view section: figures per mode (medians of ``pairs`` runs in turn) and the ratios.

    On a shared machine the fps of one run moves by tens of percent with the
    load; the CPU time per frame (user + system, all threads of the process)
    moves much less and says what the view costs when no core is to spare.
    """
    import statistics

    runs: dict[str, list[tuple[float, float, float]]] = {m: [] for m in VIEW_MODES}  # (fps, cpu ms/frame, work p50)
    pics: list[float] = []
    lines = []
    view_run(clip, tmp, "view + page")  # warm-up, not counted: file cache, first imports
    for _ in range(pairs):
        for mode in VIEW_MODES:
            m, stats, page = view_run(clip, tmp, mode)
            if stats is None or not stats["frames"]:
                lines.append(f"  {mode}: {failure(m) if not m.ok else 'no --stats-json written'}")
                continue
            runs[mode].append((stats["fps"], 1000 * m.cpu_s / stats["frames"], stats["work_ms"]["p50_ms"]))
            if page is not None:
                pics.append(page.pictures / max(1e-9, stats["seconds"]))
    med = {mode: [statistics.median(v) for v in zip(*r)] for mode, r in runs.items() if r}
    rows = [[mode, f"{med[mode][0]:.1f}", " ".join(f"{f:.1f}" for f, _, _ in runs[mode]), f"{med[mode][1]:.1f}",
             f"{med[mode][2]:.2f}"] for mode in VIEW_MODES if mode in med]
    lines.append(format_table(["1280x720, as fast as it goes", "fps (median)", "fps of each run",
                               "cpu ms/frame", "work p50 ms"], rows))
    if pics:
        lines.append(f"  the page was sent {statistics.median(pics):.1f} pictures a second (at most the clip's "
                     f"{FPS} fps, newest only)")
    if "no view" in med:
        base = med["no view"]
        for mode in VIEW_MODES[1:]:
            if mode in med:
                ratio = med[mode][0] / base[0]
                verdict = f"  {'PASS' if ratio >= 0.95 else 'MISS'} (target >= 0.95)" if mode == "view + page" else ""
                lines.append(f"  {mode} / no view: fps {ratio:.3f}{verdict}; cpu per frame "
                             f"{med[mode][1] / base[1]:.3f}; work p50 {med[mode][2] / base[2]:.3f}")
    m, stats, page = view_run(clip, tmp, "view + page", realtime=True)
    if stats is not None:
        run = Run(VIEW_SIZE, FPS, "file view", False, os.getloadavg()[0], m, stats)
        lines.append("  paced (--realtime) with a page, the table's columns:")
        lines.append(format_table(HEADER, [table_row(run)]))
    return lines


def ms4(s: dict) -> str:
    return "/".join(f"{s[k]:.1f}" for k in ("p50_ms", "p95_ms", "p99_ms", "max_ms"))


HEADER = ["run", "fps", "frames", "dropped", "work ms p50/p95/p99/max", "read->enc p99", "read->written ms p50/p95/p99/max",
          "cpu s", "cpu ms/frame", "Mbit/s", "load1"]


def table_row(run: Run) -> list[str]:
    if run.stats is None:
        return [run.label, run.note]
    s = run.stats
    return [run.label, f"{s['fps']:.1f}", str(s["frames"]), str(s["dropped"]), ms4(s["work_ms"]),
            f"{s['read_to_encoder_ms']['p99_ms']:.1f}", ms4(s["read_to_written_ms"]), f"{run.measured.cpu_s:.1f}",
            f"{1000 * run.measured.cpu_s / max(1, s['frames']):.1f}",
            f"{run.mbps:.2f}" if run.mbps else "-", f"{run.load1:.2f}"]


MEDIAN_HEADER = ["run", "runs", "dropped (all)", "work p50", "work p99", "read->written p50", "read->written p99",
                 "cpu ms/frame", "load1"]


def median_rows(runs: list[Run]) -> list[list[str]]:
    """One row per label (feed, output, checkout): the medians of its ``--repeat`` runs."""
    import statistics

    by: dict[str, list[Run]] = {}
    for r in runs:
        if r.stats is not None:
            by.setdefault(r.label, []).append(r)
    rows = []
    for label, rs in by.items():
        def med(f, rs=rs):
            return f"{statistics.median(f(r) for r in rs):.1f}"
        loads = [r.load1 for r in rs]
        rows.append([label, str(len(rs)), str(sum(r.stats["dropped"] for r in rs)),
                     med(lambda r: r.stats["work_ms"]["p50_ms"]), med(lambda r: r.stats["work_ms"]["p99_ms"]),
                     med(lambda r: r.stats["read_to_written_ms"]["p50_ms"]),
                     med(lambda r: r.stats["read_to_written_ms"]["p99_ms"]),
                     med(lambda r: 1000 * r.measured.cpu_s / max(1, r.stats["frames"])),
                     f"{min(loads):.1f}-{max(loads):.1f}"])
    return rows


def target_lines(runs: list[Run]) -> list[str]:
    """PASS/MISS per target and output, for the default (stabilizing) runs."""
    lines = []
    for run in runs:
        if run.baseline or run.preset or run.before or run.output == "fast":  # targets are for live runs
            continue
        w, h = run.size
        feed = (w, h, round(run.fps))
        checks = []
        if feed in WORK_P99_TARGET_MS:
            checks.append(("stabilization work p99", "work_ms", WORK_P99_TARGET_MS[feed], "<="))
        if feed in WRITTEN_P99_TARGET_MS:
            checks.append(("read->written p99", "read_to_written_ms", WRITTEN_P99_TARGET_MS[feed], "<="))
        for name, key, limit, op in checks:
            head = f"{name} at {feed_name(w, h, run.fps)} ({run.output}) {op} {limit:.1f} ms:"
            if run.stats is None:
                lines.append(f"  {head} NO DATA ({run.note})")
                continue
            value = run.stats[key]["p99_ms"]
            ok = value <= limit if op == "<=" else value < limit
            flag = f"; {run.stats['dropped']} frames dropped" if run.stats["dropped"] else ""
            lines.append(f"  {head} {value:.1f} ms  {'PASS' if ok else 'MISS'}{flag}")
    return lines


def print_latency_table(rows: list[list[str]], runs: list[Run]) -> None:
    print()
    print(format_table(HEADER, rows))
    print("  fps = frames out / run time (paced at the clip's rate); dropped = stale frames skipped by the live reader;"
          " ms per frame; read->enc = read -> handed to the encoder; cpu s = user+system of the process,"
          " all threads (per frame out: the cost that does not move with the load); load1 = 1-min load average before the run")
    print()
    print("targets (default stabilizing runs):")
    lines = target_lines(runs)
    print("\n".join(lines) if lines else "  none of the target feeds (640x360@60, 1280x720, 1920x1080) was run")


def feed_name(w: int, h: int, fps: float) -> str:
    return f"{w}x{h}" if fps == FPS else f"{w}x{h}@{fps:g}"


def parse_sizes(text: str, fps: float = FPS) -> list[tuple[int, int, float]]:
    """``WxH`` (at ``fps``) or ``WxH@FPS``, comma-separated: (width, height, fps) each."""
    sizes = []
    for part in text.split(","):
        size, _, rate = part.strip().lower().partition("@")
        w, h = (int(v) for v in size.split("x"))
        r = float(rate) if rate else fps
        if w < 16 or h < 16 or w % 2 or h % 2 or not 1 <= r <= 240:
            raise ValueError(part)
        sizes.append((w, h, r))
    return sizes


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="length of each clip (and run) in seconds [10]")
    p.add_argument("--sizes", default=DEFAULT_SIZES,
                   help=f"comma-separated WIDTHxHEIGHT[@FPS], even sides [{DEFAULT_SIZES}]")
    p.add_argument("--fps", type=float, default=FPS, help=f"frame rate of a feed given without @FPS [{FPS}]")
    p.add_argument("--profile", action="store_true",
                   help="also cProfile Stabilizer.push over 200 frames of the largest clip")
    p.add_argument("--smoothers-only", action="store_true",
                   help="only time the smoothers per frame at the largest size (no live runs)")
    p.add_argument("--view-only", action="store_true", help="only measure the cost of --view at 1280x720")
    p.add_argument("--view-pairs", type=int, default=3, metavar="N",
                   help="runs of each --view mode, in turn, for the medians [3]")
    p.add_argument("--before-preset", default=None, metavar="PRESET",
                   help="also run each size's file output with --preset PRESET (e.g. veryfast, the live preset "
                        "before it was chosen for the machine), beside the default")
    p.add_argument("--no-baseline", action="store_true", help="leave out the --smoother none --crop 0 runs")
    p.add_argument("--outputs", default=",".join(OUTPUTS), help=f"which outputs to run, of {','.join(OUTPUTS)} "
                   f"[{','.join(OUTPUTS)}]")
    p.add_argument("--no-view", action="store_true", help="leave out the --view cost at 1280x720")
    p.add_argument("--before-checkout", default=None, metavar="DIR",
                   help="also run each feed's file output with the stabcli of another checkout (e.g. an export "
                        "of the commit before a change: `git archive REV | tar -x -C DIR`), before this one's")
    p.add_argument("--stages", action="store_true",
                   help="only time the stages inside Stabilizer.push per frame, in paced live runs (file output) "
                        "of each feed, once per --threads setting")
    p.add_argument("--threads", default="default:default", metavar="CV:X264[,CV:X264...]",
                   help="with --stages: OpenCV threads (cv2.setNumThreads) and x264 threads of each run, "
                        "'default' for the library's own [default:default]")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="run each row N times, in turn (with --before-checkout: before, now, before, now...), "
                        "and print the medians; with --stages, each setting [1]")
    p.add_argument("--child", nargs="+", metavar="ARG", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.seconds <= 0:
        p.error("--seconds must be > 0")
    args.outputs = [o.strip() for o in args.outputs.split(",") if o.strip()]
    if not args.outputs or set(args.outputs) - set(OUTPUTS):
        p.error(f"--outputs: a comma-separated list of {', '.join(OUTPUTS)}")
    if args.before_checkout and not os.path.isdir(os.path.join(args.before_checkout, "stabcli")):
        p.error(f"--before-checkout: {args.before_checkout} holds no stabcli/ package")
    try:
        args.sizes = parse_sizes(args.sizes, args.fps)
    except ValueError:
        p.error(f"--sizes: {args.sizes!r} is not a list of WIDTHxHEIGHT[@FPS] with even sides, e.g. {DEFAULT_SIZES}")
    return args


def render_feed(tmp: str, w: int, h: int, fps: float, seconds: float):
    """Render the synthetic hand-held clip of one feed into ``tmp``: ``(name, path, child result)``."""
    name = feed_name(w, h, fps)
    clip = os.path.join(tmp, f"synth_{w}x{h}@{fps:g}.mkv")
    m = run_child("render", str(w), str(h), str(seconds), clip, str(fps))
    if not m.ok:
        print(f"rendering {name}: {failure(m)}")
    return name, clip, m


def stages_main(args: argparse.Namespace, t_start: float, fingerprint: str) -> int:
    """``--stages``: per-stage tables, then per feed and setting the medians over ``--repeat`` runs taken in turn."""
    import statistics

    summary: list[list[str]] = []
    with tempfile.TemporaryDirectory(prefix="stabcli-stages-") as tmp:
        for w, h, fps in args.sizes:
            name, clip, m = render_feed(tmp, w, h, fps, args.seconds)
            if not m.ok:
                continue
            settings = args.threads.split(",")
            got: dict[str, list[dict]] = {s: [] for s in settings}
            for _ in range(args.repeat):
                for setting in settings:  # in turn, so a load change hits every setting alike
                    cv, x264 = setting.split(":")
                    load = os.getloadavg()[0]
                    m = run_child("stages", clip, os.path.join(tmp, "out.mp4"), cv, x264)
                    label = f"{name}, OpenCV threads {cv}, x264 threads {x264}, load1 {load:.2f}"
                    if args.repeat == 1 or not m.ok:
                        print()
                        print("\n".join(stage_lines(m.report, label)) if m.ok else f"{label}: {failure(m)}",
                              flush=True)
                    if m.ok:
                        got[setting].append(dict(m.report, load=load))
            for setting, reps in got.items():
                if not reps:
                    continue

                def med(f, reps=reps):
                    return statistics.median(f(r) for r in reps)

                summary.append([name, setting, str(len(reps)), f"{med(lambda r: r['stages']['push']['p50']):.1f}",
                                f"{med(lambda r: r['stages']['push']['p99']):.1f}",
                                f"{med(lambda r: r['stages']['push cpu']['p50']):.1f}",
                                f"{med(lambda r: r['stages']['LK']['p99']):.1f}",
                                f"{med(lambda r: r['stages']['warp']['p99']):.1f}",
                                f"{med(lambda r: r['written_p99']):.1f}", f"{med(lambda r: r['dropped']):g}",
                                f"{med(lambda r: r['process_cpu_ms']):.1f}",
                                f"{med(lambda r: r['load']):.2f}"])
    if summary:
        print()
        print(format_table(["feed", "cv:x264 threads", "runs", "push p50", "push p99", "push cpu p50", "LK p99",
                            "warp p99", "read->written p99", "dropped", "process cpu/frame", "load1"], summary))
        print("  medians over the runs, taken in turn; ms")
    print()
    print_end(str(ROOT / "stabcli"), fingerprint, t_start, f"git {git_revision(str(ROOT))}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.child:
        child_main(args.child[0], args.child[1:])
        return 0
    t_start = time.perf_counter()
    fingerprint = source_fingerprint(str(ROOT / "stabcli"))
    env = run_child("env")
    print(env.report.get("line", failure(env)) + f", {os.cpu_count()} CPUs")
    print(f"stabcli: {ROOT} at {git_revision(str(ROOT))}, source fingerprint {fingerprint}")
    print(f"start: load average {'%.2f %.2f %.2f' % os.getloadavg()}")
    print(f"live rehearsal: stabilize CLIP -o OUT --realtime --stats-json J -q; {args.seconds:g} s"
          f" per run; file = .mp4, pipe = '-o - --format mpegts' drained at once; baseline adds"
          f" {' '.join(BASELINE_ARGS)}")
    # The smoothers at the largest frame size, at each rate it is asked for (the plan's length is in frames).
    big = max(args.sizes, key=lambda s: s[0] * s[1])[:2]
    for rate in dict.fromkeys(f for w, h, f in args.sizes if (w, h) == big):
        m = run_child("smoothers", str(big[0]), str(big[1]), str(args.seconds), str(rate))
        print("\n".join(smoother_lines(m.report, big)) if m.ok else f"smoother timing: {failure(m)}", flush=True)
    if args.smoothers_only:
        print_end(str(ROOT / "stabcli"), fingerprint, t_start, f"git {git_revision(str(ROOT))}")
        return 0
    runs: list[Run] = []
    rows: list[list[str]] = []
    view_lines: list[str] = []
    largest_clip = None
    if args.view_only:
        args.sizes = [(*VIEW_SIZE, FPS)]
    if args.stages:
        return stages_main(args, t_start, fingerprint)
    with tempfile.TemporaryDirectory(prefix="stabcli-latency-") as tmp:
        for w, h, fps in args.sizes:
            name, clip, m = render_feed(tmp, w, h, fps, args.seconds)
            if not m.ok:
                rows.append([name, f"no clip: {failure(m)}"])
                continue
            print(f"rendered {name}: {m.report.get('frames')} frames in {m.seconds:.1f} s", flush=True)
            if (w, h) == VIEW_SIZE and fps == FPS and not args.no_view:
                view_lines = view_cost(clip, tmp, max(1, args.view_pairs))
            if args.view_only:
                continue
            for _ in range(args.repeat):  # in turn: before, now, before, now... (the load moves)
                for baseline in (False,) if args.no_baseline else (False, True):
                    for output in args.outputs:
                        if args.before_checkout and not baseline and output != "pipe":
                            # The code before a change, first, on the same clip and in the same run.
                            run = live_run(clip, tmp, (w, h), fps, output, baseline, checkout=args.before_checkout)
                            runs.append(run)
                            rows.append(table_row(run))
                        run = live_run(clip, tmp, (w, h), fps, output, baseline)
                        runs.append(run)
                        rows.append(table_row(run))
                        if args.before_preset and not baseline and output == "file":
                            run = live_run(clip, tmp, (w, h), fps, output, baseline, args.before_preset)
                            runs.append(run)
                            rows.append(table_row(run))
            if largest_clip is None or w * h > largest_clip[1][0] * largest_clip[1][1]:
                largest_clip = (clip, (w, h))
        if view_lines:
            print()
            print("the live view (--view 127.0.0.1:PORT), each mode in turn:")
            print("\n".join(view_lines))
        if not args.view_only:
            print_latency_table(rows, runs)
            if args.repeat > 1:
                print()
                print(format_table(MEDIAN_HEADER, median_rows(runs)))
                print("  medians over the runs of each row (taken in turn); ms; load1 = the lowest and highest")
        if args.profile and largest_clip is not None:
            clip, (w, h) = largest_clip
            m = run_child("profile", clip, "200", "15")
            print()
            if m.ok:
                r = m.report
                print(f"cProfile of Stabilizer.push, {r['frames']} frames at {w}x{h}: {r['seconds']:.2f} s"
                      f" under the profiler ({1000 * r['seconds'] / max(1, r['frames']):.1f} ms a frame);"
                      f" top 15 by tottime")
                print(r["text"].rstrip())
            else:
                print(f"profile at {w}x{h}: {failure(m)}")
    print()
    print_end(str(ROOT / "stabcli"), fingerprint, t_start, f"git {git_revision(str(ROOT))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
