"""Soak test: feed a synthetic live source for minutes; memory and per-frame cost must stay flat.

    python benchmarks/soak.py                         # 10 minutes through Stabilizer.push
    python benchmarks/soak.py --minutes 2 --via cli   # the whole CLI: rawvideo on stdin -> H.264 -> /dev/null

A few seconds of shaky 640x360 frames (``stabcli.synth``) are played forward
and backward in a loop (no jump at the seam) with ever-rising timestamps, as a
camera would deliver them, as fast as stabcli takes them. Every ``--sample``
seconds the resident set size (``VmRSS`` from ``/proc/<pid>/status``) and the
CPU time per frame are taken; a line is printed every minute, and at the end
the first and last figures with a verdict:

* memory: the least-squares slope of RSS after the warm-up (the first minute,
  or the first quarter of a shorter run, where OpenCV, x264 and the allocator
  settle), projected over the run, against a noise band of
  ``max(4 MiB, 3 % of RSS)``;
* per-frame cost: CPU ms per frame of the first and last intervals after the
  warm-up; flat within 20 %. CPU time rather than wall time, because the
  machine may be shared: other processes slow the wall clock, not the CPU
  work a frame needs. Wall-clock fps is printed beside it.

``--via library`` (default) measures this process, so the Python heap is
watched too (objects tracked by the garbage collector). ``--via cli`` runs
``python -m stabcli -`` and measures that process: the reader thread, the
encoder and the muxer are then in the loop. Exit status 0 when both verdicts
pass, 1 otherwise.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class Sample:
    t_s: float  # since the start
    frames: int  # frames pushed so far
    rss_mb: float
    cpu_s: float  # process CPU time (user + system, all threads) so far
    py_objects: int = 0  # objects tracked by the GC (library mode only)


@dataclass
class Interval:
    """One reporting interval, from two samples."""

    minute: float
    frames: int
    fps: float
    cpu_ms_per_frame: float
    rss_mb: float
    wall_p50_ms: float = float("nan")
    wall_p99_ms: float = float("nan")
    py_objects: int = 0


@dataclass
class Verdict:
    rss_start_mb: float
    rss_end_mb: float
    rss_slope_mb_per_min: float
    rss_projected_growth_mb: float
    rss_noise_mb: float
    memory_ok: bool
    cpu_start_ms: float
    cpu_end_ms: float
    fps_start: float
    fps_end: float
    cost_ratio: float
    cost_ok: bool
    intervals: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.memory_ok and self.cost_ok


def rss_mb(pid: int | str = "self") -> float:
    """Resident set size of ``pid`` in MiB, from /proc/<pid>/status (VmRSS, in kB)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` (all threads), from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime: fields 14 and 15


def loop_frames(size: tuple[int, int], fps: float, seconds: float) -> list[np.ndarray]:
    """``seconds`` of shaky frames, then the same backwards: a loop without a jump at the seam."""
    from stabcli.synth import shaky_clip

    frames, _ = shaky_clip(max(2, round(seconds * fps)), size, fps, shake_px=4.0, shake_deg=0.3, seed=5)
    return frames + frames[-2:0:-1]


def soak_library(frames, fps: float, seconds: float, sample_s: float, on_sample) -> list[float]:
    """Push frames through :class:`stabcli.Stabilizer` for ``seconds``; per-frame wall ms of each push."""
    from stabcli import Stabilizer, StabilizerConfig

    stab = Stabilizer(StabilizerConfig(), fps=fps)
    t0 = time.perf_counter()
    next_sample = t0
    push_ms: list[float] = []
    i = 0
    while True:
        now = time.perf_counter()
        if now >= next_sample:
            on_sample(Sample(now - t0, i, rss_mb(), time.process_time(), len(gc.get_objects())), push_ms)
            push_ms = []
            next_sample += sample_s
            if now - t0 >= seconds:
                break
        w0 = time.perf_counter()
        stab.push(frames[i % len(frames)], i / fps)
        push_ms.append((time.perf_counter() - w0) * 1e3)
        i += 1
    stab.flush()
    return push_ms


def soak_cli(frames, fps: float, seconds: float, sample_s: float, on_sample, pix_fmt: str = "yuv420p") -> int:
    """Pipe raw frames into ``python -m stabcli -`` for ``seconds``; its exit status.

    ``yuv420p`` frames take stabcli's planar path (decoder planes to encoder), ``bgr24`` the BGR one.
    """
    import cv2

    h, w = frames[0].shape[:2]
    cmd = [sys.executable, "-m", "stabcli", "-", "--input-format", "rawvideo", "--size", f"{w}x{h}",
           "--pix-fmt", pix_fmt, "--fps", f"{fps:g}", "-o", "/dev/null", "--format", "mpegts", "-q"]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    if pix_fmt == "yuv420p":
        data = [cv2.cvtColor(f, cv2.COLOR_BGR2YUV_I420).tobytes() for f in frames]
    else:
        data = [np.ascontiguousarray(f).tobytes() for f in frames]
    t0 = time.perf_counter()
    next_sample = t0
    i = 0
    try:
        while True:
            now = time.perf_counter()
            if now >= next_sample:
                on_sample(Sample(now - t0, i, rss_mb(proc.pid), cpu_s(proc.pid)), None)
                next_sample += sample_s
                if now - t0 >= seconds:
                    break
            proc.stdin.write(data[i % len(data)])  # blocks while stabcli is busy: paced by it
            i += 1
    finally:
        proc.stdin.close()
        err = proc.stderr.read().decode(errors="replace")
        code = proc.wait()
    if code != 0:
        print(f"stabcli exited {code}: {err.strip()[-500:]}", file=sys.stderr)
    return code


def interval(a: Sample, b: Sample, push_ms: list[float] | None) -> Interval:
    n = b.frames - a.frames
    dt = b.t_s - a.t_s
    iv = Interval(minute=b.t_s / 60, frames=n, fps=n / dt if dt > 0 else 0.0,
                  cpu_ms_per_frame=(b.cpu_s - a.cpu_s) / n * 1e3 if n else float("nan"),
                  rss_mb=b.rss_mb, py_objects=b.py_objects)
    if push_ms:
        iv.wall_p50_ms, iv.wall_p99_ms = (float(v) for v in np.percentile(push_ms, [50, 99]))
    return iv


def judge(samples: list[Sample], report_s: float, warmup_s: float) -> Verdict:
    """Memory slope and per-frame cost after the warm-up."""
    settled = [s for s in samples if s.t_s >= warmup_s] or samples[-2:]
    t_min = np.array([s.t_s / 60 for s in settled])
    rss = np.array([s.rss_mb for s in settled])
    slope = float(np.polyfit(t_min, rss, 1)[0]) if len(settled) >= 3 else float(rss[-1] - rss[0])
    span_min = float(t_min[-1] - t_min[0]) if len(settled) > 1 else 0.0
    noise = max(4.0, 0.03 * float(rss[0]))
    growth = slope * span_min
    # Cost: the first and the last report-long stretch of the settled part.
    per = max(1, round(report_s / max(1e-9, samples[1].t_s - samples[0].t_s))) if len(samples) > 1 else 1
    first = interval(settled[0], settled[min(per, len(settled) - 1)], None)
    last = interval(settled[max(0, len(settled) - 1 - per)], settled[-1], None)
    ratio = last.cpu_ms_per_frame / first.cpu_ms_per_frame if first.cpu_ms_per_frame else float("nan")
    return Verdict(rss_start_mb=float(rss[0]), rss_end_mb=float(rss[-1]), rss_slope_mb_per_min=slope,
                   rss_projected_growth_mb=growth, rss_noise_mb=noise, memory_ok=growth <= noise,
                   cpu_start_ms=first.cpu_ms_per_frame, cpu_end_ms=last.cpu_ms_per_frame,
                   fps_start=first.fps, fps_end=last.fps, cost_ratio=ratio, cost_ok=abs(ratio - 1) <= 0.20)


def fmt_interval(iv: Interval) -> str:
    s = (f"min {iv.minute:5.1f}: {iv.frames:6d} frames  {iv.fps:6.1f} fps  cpu {iv.cpu_ms_per_frame:6.2f} ms/frame"
         f"  RSS {iv.rss_mb:7.1f} MiB")
    if iv.wall_p50_ms == iv.wall_p50_ms:
        s += f"  push p50 {iv.wall_p50_ms:5.1f} ms p99 {iv.wall_p99_ms:5.1f} ms"
    if iv.py_objects:
        s += f"  py objects {iv.py_objects}"
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="how long to run [10]")
    ap.add_argument("--via", choices=["library", "cli"], default="library", help="what is fed [library]")
    ap.add_argument("--size", default="640x360", help="frame size WxH [640x360]")
    ap.add_argument("--fps", type=float, default=30.0, help="nominal rate of the timestamps [30]")
    ap.add_argument("--loop-seconds", type=float, default=3.0, help="length of the synthetic loop [3]")
    ap.add_argument("--sample", type=float, default=10.0, help="seconds between samples [10]")
    ap.add_argument("--report", type=float, default=60.0, help="seconds between printed lines [60]")
    ap.add_argument("--pix-fmt", choices=["yuv420p", "bgr24"], default="yuv420p",
                    help="--via cli: raw pictures fed (yuv420p takes the planar path) [yuv420p]")
    ap.add_argument("--json", metavar="FILE", help="also write samples, intervals and verdict as JSON")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    seconds = args.minutes * 60
    warmup_s = min(60.0, seconds / 4)
    frames = loop_frames((w, h), args.fps, args.loop_seconds)
    print(f"soak: {args.minutes:g} min via {args.via}, {w}x{h}, loop of {len(frames)} frames; "
          f"sample every {args.sample:g} s, warm-up {warmup_s:.0f} s", flush=True)

    samples: list[Sample] = []
    intervals: list[Interval] = []
    every = max(1, round(args.report / args.sample))
    pending_ms: list[float] = []

    def on_sample(s: Sample, push_ms):
        if s.py_objects:  # not counting the soak's own records, one per sample and per interval
            s.py_objects -= len(samples) + len(intervals)
        samples.append(s)
        if push_ms:
            pending_ms.extend(push_ms)
        k = len(samples) - 1
        if k and k % every == 0:
            iv = interval(samples[k - every], s, pending_ms)
            pending_ms.clear()
            intervals.append(iv)
            print(fmt_interval(iv), flush=True)

    if args.via == "library":
        soak_library(frames, args.fps, seconds, args.sample, on_sample)
        code = 0
    else:
        code = soak_cli(frames, args.fps, seconds, args.sample, on_sample, args.pix_fmt)
    v = judge(samples, args.report, warmup_s)
    v.intervals = [asdict(iv) for iv in intervals]
    print(f"RSS after warm-up {v.rss_start_mb:.1f} MiB -> end {v.rss_end_mb:.1f} MiB; slope "
          f"{v.rss_slope_mb_per_min:+.2f} MiB/min, {v.rss_projected_growth_mb:+.1f} MiB over the run "
          f"(noise band {v.rss_noise_mb:.1f} MiB): {'flat' if v.memory_ok else 'GROWING'}")
    print(f"cost {v.cpu_start_ms:.2f} -> {v.cpu_end_ms:.2f} CPU ms/frame (x{v.cost_ratio:.2f}), "
          f"{v.fps_start:.1f} -> {v.fps_end:.1f} fps: {'flat' if v.cost_ok else 'DRIFTING'}")
    print(f"verdict: {'PASS' if v.ok and code == 0 else 'FAIL'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "samples": [asdict(s) for s in samples], **asdict(v)}, f, indent=2)
    return 0 if v.ok and code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
