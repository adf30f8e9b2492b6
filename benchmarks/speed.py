"""How fast is stabcli next to its ceiling and its peers? One run, one table per clip.

For each clip (synthetic 720p and 1080p shaky clips, plus the largest real
clip in ``../shared/videos`` when that folder exists) this measures:

* the *ceiling*: PyAV decode and re-encode with stabcli's encoder settings,
  the decoded pictures handed to the encoder as they are. stabcli does the
  same decode and encode around its own work, so it cannot be faster;
* stabcli end to end (``stabcli.job.stabilize_file``, default configuration:
  the planar YUV path for a 4:2:0 input);
* the same two through BGR ndarrays (the ceiling converting to BGR and back,
  stabcli with ``planar=False``), to show what the planar path saves;
* the stabilization work alone: ``Stabilizer.push`` per frame on frames
  decoded beforehand, as planes and as BGR (p50/p99 ms);
* peers: FFmpeg's two-pass vid.stab and one-pass deshake (when ``ffmpeg`` is
  on PATH), and the Python ``vidstab`` package (only when it is importable).

Every measurement runs in its own subprocess, so that its peak RSS can be
reported on its own. The parent imports only the standard library: Linux
passes a parent's peak RSS on to its children, so a parent holding PyAV and
rendered frames would raise every figure to its own size.

Usage::

    python benchmarks/speed.py [--quick] [--seconds N]

The machine may be shared. The load average is printed before and after, so
a reader can tell whether the figures were taken on an idle machine.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from _util import (
    Measured,
    failure,
    format_table,
    git_revision,
    own_peak_rss_mb,
    print_end,
    run_child_script,
    run_measured,
    source_fingerprint,
)

ROOT = Path(__file__).resolve().parent.parent
SHARED_VIDEOS = ROOT.parent / "shared" / "videos"
SYNTH_SIZES = [(1280, 720), (1920, 1080)]
SYNTH_FPS = 30
# stabcli's FileSink defaults. Every writer here uses them, so what is compared
# is the stabilizers, not the encoders.
CODEC, CRF, PRESET, PIX_FMT = "libx264", 20, "veryfast", "yuv420p"
X264_ARGS = ["-c:v", CODEC, "-crf", str(CRF), "-preset", PRESET, "-pix_fmt", PIX_FMT]


@dataclass
class Clip:
    """One input video, as described before any measurement."""

    name: str
    path: str
    width: int
    height: int
    fps: float
    pix_fmt: str
    origin: str  # "synthetic ..." or the folder it was found in


@dataclass
class Row:
    """One line of a clip's table: a measurement, or a note saying why there is none."""

    label: str
    measured: Measured | None = None
    note: str = ""
    part: bool = False  # one step of the row above it (not compared on its own)
    parts: list[Row] = field(default_factory=list)

    def report(self, key: str, default=None):
        return self.measured.report.get(key, default) if self.measured else default

    @property
    def seconds(self) -> float | None:
        """The work time a Python child reports, else the wall time of the process."""
        return self.report("seconds", self.measured.seconds) if self.measured else None

    @property
    def cpu_s(self) -> float | None:
        return self.report("cpu_s", self.measured.cpu_s) if self.measured else None

    @property
    def rss_mb(self) -> float | None:
        return self.report("rss_mb", self.measured.rss_mb) if self.measured else None


# --------------------------------------------------------------------------------------------
# Child side. Each function runs in a fresh interpreter and returns a JSON-able dict.
# Timers start after the imports, so interpreter start-up is not billed to the work.
# --------------------------------------------------------------------------------------------

def open_writer(path: str, width: int, height: int, rate, time_base):
    """Open an MP4 with one stream set up like stabcli's FileSink.

    Returns
    -------
    (av.container.OutputContainer, av.VideoStream)
    """
    import av

    container = av.open(path, mode="w")
    stream = container.add_stream(CODEC, rate=rate)
    stream.width, stream.height, stream.pix_fmt = width, height, PIX_FMT
    stream.time_base = time_base
    stream.options = {"crf": str(CRF), "preset": PRESET}
    stream.thread_type = "AUTO"
    return container, stream


def noise_bank(width: int, height: int, count: int = 16, sigma: float = 2.0, seed: int = 2) -> list:
    """``count`` frames of Gaussian sensor noise (int8, H x W x 3), to be cycled over a clip.

    Drawing fresh float noise for every frame is ~85% of the rendering time
    at 1080p (~0.2 s a frame here); cycling a bank costs ~5 ms a frame. A
    period of 16 frames is far beyond what x264 veryfast references, so the
    encoder cannot exploit the repetition.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    return [np.clip(np.rint(rng.normal(0.0, sigma, (height, width, 3))), -127, 127).astype(np.int8)
            for _ in range(count)]


def child_render(width: str, height: str, seconds: str, out: str) -> dict:
    """Render a shaky clip with :mod:`stabcli.synth` and encode it with PyAV.

    Shake and pan are proportional to the frame width, so the 720p and 1080p
    clips show the same motion relative to the picture.
    """
    from fractions import Fraction

    import av
    import cv2

    from stabcli import synth

    w, h = int(width), int(height)
    n = max(2, round(float(seconds) * SYNTH_FPS))
    path = synth.shaky_path(n, SYNTH_FPS, shake_px=0.01 * w, shake_deg=0.4, pan_px_per_s=0.05 * w, seed=1)
    span = int(abs(path.x_px).max() + abs(path.y_px).max()) + 2
    canvas = synth.make_canvas(int(w * 1.6) + 2 * span, int(h * 1.6) + 2 * span, seed=1)
    # A fixed time base for the frames: the MP4 muxer replaces stream.time_base when it writes the header.
    tb = Fraction(1, SYNTH_FPS)
    container, stream = open_writer(out, w, h, Fraction(SYNTH_FPS), tb)
    noise = noise_bank(w, h)
    for i, img in enumerate(synth.render(canvas, path, (w, h), noise_sigma=0.0)):
        img = cv2.add(img, noise[i % len(noise)], dtype=cv2.CV_8U)  # saturating, like synth's own clip
        frame = av.VideoFrame.from_ndarray(img, format="bgr24")
        frame.pts, frame.time_base = i, tb
        container.mux(stream.encode(frame))
    container.mux(stream.encode(None))
    container.close()
    return {"name": f"synth_{w}x{h}", "path": out, "width": w, "height": h, "fps": float(SYNTH_FPS),
            "pix_fmt": PIX_FMT, "origin": "synthetic, stabcli.synth"}


def child_largest(folder: str) -> dict:
    """Describe the video with the most pixels per frame in ``folder`` ({} if there is none)."""
    import av

    best = {}
    for p in sorted(Path(folder).iterdir()):
        try:
            with av.open(str(p)) as c:
                v = c.streams.video[0]
                cc = v.codec_context
                desc = {"name": p.stem, "path": str(p), "width": cc.width, "height": cc.height,
                        "fps": float(v.average_rate or v.guessed_rate or 30), "pix_fmt": str(cc.pix_fmt),
                        "origin": folder}
        except Exception:  # not a video (SOURCES.md, a damaged file): not a candidate
            continue
        if desc["width"] * desc["height"] > best.get("width", 0) * best.get("height", 0):
            best = desc
    return best


def child_env() -> dict:
    """Versions of the libraries the measurements use."""
    import platform

    import av
    import cv2
    import numpy

    return {"line": f"python {platform.python_version()}, PyAV {av.__version__}, OpenCV {cv2.__version__}"
                    f" ({cv2.getNumThreads()} threads), numpy {numpy.__version__}"}


def child_ceiling(inp: str, out: str, path: str = "direct") -> dict:
    """Decode and encode again: ``direct`` hands the decoded pictures to the encoder as they are
    (the true ceiling); ``bgr`` goes through BGR ndarrays, as stabcli's BGR path does."""
    from fractions import Fraction

    import av
    import numpy as np

    src = av.open(inp)
    vin = src.streams.video[0]
    vin.thread_type = "AUTO"
    rate = Fraction(float(vin.average_rate or 30)).limit_denominator(1001)
    # Even sides and the source's time base, as FileSink does.
    w, h, tb = vin.codec_context.width // 2 * 2, vin.codec_context.height // 2 * 2, vin.time_base
    dst, vout = open_writer(out, w, h, rate, tb)
    n = 0
    for f in src.decode(vin):
        if path == "bgr":
            img = np.ascontiguousarray(f.to_ndarray(format="bgr24")[:h, :w])
            frame = av.VideoFrame.from_ndarray(img, format="bgr24")
        else:
            frame = f if (f.width, f.height) == (w, h) else f.reformat(width=w, height=h)
        frame.pts, frame.time_base = f.pts, tb
        dst.mux(vout.encode(frame))
        n += 1
    dst.mux(vout.encode(None))
    dst.close()
    src.close()
    return {"frames": n}


def child_stabcli(inp: str, out: str, path: str = "auto") -> dict:
    """stabcli end to end, with the default configuration (``bgr``: the planar YUV path turned off)."""
    from stabcli.job import stabilize_file

    res = stabilize_file(inp, out, overwrite=True, planar=False if path == "bgr" else None)
    return {"frames": res.frames_out, "fallbacks": res.stats.fallback_frames, "limited": res.stats.limited}


def child_push(inp: str, picture: str = "yuv420p") -> dict:
    """Time ``Stabilizer.push`` per frame on frames decoded beforehand.

    The decoder is closed before timing starts: its threads would otherwise
    compete with ``push`` for the cores. CPU time is taken as well, because
    OpenCV spreads work over threads: on an otherwise idle machine the wall
    time hides the CPU that the encoder has to share end to end.
    """
    import numpy as np

    from stabcli.io import open_source
    from stabcli.io.sources import SourceOptions
    from stabcli.pipeline import Stabilizer

    src = open_source(inp, SourceOptions(copy_audio=False))
    if picture == "yuv420p":
        from stabcli.io.sinks import SinkOptions
        from stabcli.job import planar_path_fits

        if planar_path_fits(src, src.info, SinkOptions()):
            src.picture = "yuv420p"  # as stabilize_file does for a 4:2:0 input and encoder
    fps = src.info.fps
    frames = [(f.image, f.time_s if f.time_s == f.time_s else None) for f in src]
    src.close()
    stab = Stabilizer(fps=fps)
    wall, cpu = [], []
    for img, t in frames:
        t0, c0 = time.perf_counter(), time.process_time()
        stab.push(img, t)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    stab.flush()  # nothing to time with the default causal smoother
    ms = 1000.0 * np.asarray(wall)
    return {"seconds": float(sum(wall)), "cpu_s": float(sum(cpu)), "frames": len(wall),
            "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def child_vidstab_py(inp: str, out: str) -> dict:
    """The ``vidstab`` package with its defaults (it writes through cv2.VideoWriter)."""
    import cv2
    from vidstab import VidStab

    try:
        VidStab().stabilize(input_path=inp, output_path=out)
    except cv2.error:
        # Its last act is cv2.destroyAllWindows(), which headless OpenCV builds refuse;
        # the video is written by then.
        if not os.path.exists(out) or os.path.getsize(out) == 0:
            raise
    return {}


CHILD_IMPORTS = ["av", "cv2", "numpy", "stabcli.io", "stabcli.pipeline", "stabcli.job"]


def child_main(kind: str, args: list[str]) -> None:
    """Run one child job and print its report (plus time, CPU and peak RSS) as the last line."""
    sys.path.insert(0, str(ROOT))  # measure this checkout, even if another stabcli is installed
    job = {"render": child_render, "largest": child_largest, "env": child_env, "ceiling": child_ceiling,
           "stabcli": child_stabcli, "push": child_push, "vidstab_py": child_vidstab_py}[kind]
    # Import before the clock starts; the jobs' own imports are then mere look-ups.
    # (python vidstab may run in an interpreter of its own, without stabcli's packages.)
    for name in ["cv2", "vidstab"] if kind == "vidstab_py" else CHILD_IMPORTS:
        importlib.import_module(name)
    t0, c0 = time.perf_counter(), time.process_time()
    report = job(*args)
    report.setdefault("seconds", time.perf_counter() - t0)
    report.setdefault("cpu_s", time.process_time() - c0)
    report["rss_mb"] = own_peak_rss_mb()
    print(json.dumps(report), flush=True)


# --------------------------------------------------------------------------------------------
# Parent side: standard library only (see the module docstring).
# --------------------------------------------------------------------------------------------

def run_child(kind: str, *args: str) -> Measured:
    """Run one child job of this script in a fresh interpreter."""
    return run_child_script(__file__, kind, *args)


def measured_row(label: str, m: Measured, **kw) -> Row:
    return Row(label, m, **kw) if m.ok else Row(label, note=failure(m), **kw)


def python_row(label: str, kind: str, *args: str) -> Row:
    return measured_row(label, run_child(kind, *args))


def ffmpeg_filters() -> set[str] | None:
    """Names of the filters of the ffmpeg on PATH; None when there is no ffmpeg."""
    if not shutil.which("ffmpeg"):
        return None
    text = subprocess.run(["ffmpeg", "-hide_banner", "-filters"], capture_output=True, text=True).stdout
    return {parts[1] for parts in (line.split() for line in text.splitlines()) if len(parts) > 2}


def ffmpeg_version() -> str:
    if not shutil.which("ffmpeg"):
        return "absent"
    first = subprocess.run(["ffmpeg", "-version"], capture_output=True, text=True).stdout.split("\n")[0]
    return first.split(" Copyright")[0].replace("ffmpeg version ", "")


def ffmpeg(clip: Clip, tmp: str, vf: str, *out_args: str) -> Measured:
    """Run ffmpeg quietly on ``clip`` with the filter chain ``vf``; relative names resolve in ``tmp``."""
    return run_measured(["ffmpeg", "-nostdin", "-hide_banner", "-v", "error", "-y", "-i", clip.path,
                         "-vf", vf, *out_args], cwd=tmp)


def vidstab_row(clip: Clip, tmp: str) -> Row:
    """FFmpeg's vid.stab with default settings: detect pass, then transform pass into x264."""
    label = "ffmpeg vid.stab, 2 passes"
    pre = ""
    if clip.pix_fmt.startswith("yuvj"):
        # libvidstab 1.1.0 aborts on full-range (yuvj*) input (assertion planes==1); the same
        # layout in limited range goes through, at the cost of one cheap conversion.
        pre = f"format={clip.pix_fmt.replace('yuvj', 'yuv')},"
        label += f" (+{pre[:-1]})"
    trf = f"{clip.name}.trf"  # relative (cwd=tmp): no path escaping inside the filter graph
    detect = ffmpeg(clip, tmp, f"{pre}vidstabdetect=result={trf}", "-f", "null", "-")
    if not detect.ok:
        return Row(label, note=failure(detect))
    transform = ffmpeg(clip, tmp, f"{pre}vidstabtransform=input={trf}", *X264_ARGS, "-c:a", "copy",
                       f"{clip.name}.vidstab.mp4")
    if not transform.ok:
        return Row(label, note=failure(transform))
    both = Measured(detect.seconds + transform.seconds, max(detect.rss_mb, transform.rss_mb),
                    detect.cpu_s + transform.cpu_s, 0)
    return Row(label, both, parts=[Row("  pass 1 vidstabdetect", detect, part=True),
                                   Row("  pass 2 vidstabtransform", transform, part=True)])


def peer_rows(clip: Clip, tmp: str, filters: set[str] | None, vidstab_python: str | None) -> list[Row]:
    """Every peer that can run here, or a row saying why it was skipped."""
    rows = []
    if filters is None:
        rows.append(Row("ffmpeg peers", note="ffmpeg not on PATH: peers skipped"))
    else:
        rows.append(vidstab_row(clip, tmp) if "vidstabdetect" in filters
                    else Row("ffmpeg vid.stab", note="skipped: this ffmpeg has no vidstab filters"))
        rows.append(measured_row("ffmpeg deshake", ffmpeg(clip, tmp, "deshake", *X264_ARGS, "-c:a", "copy",
                                                          f"{clip.name}.deshake.mp4"))
                    if "deshake" in filters else Row("ffmpeg deshake", note="skipped: this ffmpeg has no deshake"))
    out = os.path.join(tmp, f"{clip.name}.vs.avi")
    if vidstab_python:
        label = f"python vidstab ({vidstab_python})"
        rows.append(measured_row(label, run_measured([vidstab_python, os.path.abspath(__file__), "--child",
                                                      "vidstab_py", clip.path, out])))
    elif importlib.util.find_spec("vidstab") is not None:
        rows.append(python_row("python vidstab", "vidstab_py", clip.path, out))
    else:
        rows.append(Row("python vidstab", note="skipped: not importable here (it needs OpenCV < 5); give an"
                                               " interpreter that has it with --vidstab-python"))
    return rows


def measure_clip(clip: Clip, tmp: str, filters: set[str] | None,
                 vidstab_python: str | None = None) -> tuple[list[Row], list[Row]]:
    """The end-to-end rows for ``clip`` (ceiling first, stabcli second) and the push-only row."""
    out = os.path.join(tmp, clip.name)
    rows = [python_row("ceiling: PyAV decode+encode", "ceiling", clip.path, out + ".ceiling.mp4"),
            python_row("stabcli end to end", "stabcli", clip.path, out + ".stabcli.mp4"),
            python_row("  ceiling via BGR ndarrays", "ceiling", clip.path, out + ".ceiling_bgr.mp4", "bgr"),
            python_row("  stabcli, BGR path", "stabcli", clip.path, out + ".stabcli_bgr.mp4", "bgr")]
    push = [python_row("Stabilizer.push only", "push", clip.path),
            python_row("Stabilizer.push only, BGR frames", "push", clip.path, "bgr24")]
    return rows + peer_rows(clip, tmp, filters, vidstab_python), push


def fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def table_cells(row: Row, frames: int, clip_fps: float, stab_fps: float | None) -> list[str]:
    """Formatted cells of one row; a note row gives two cells (see ``format_table``)."""
    if row.seconds is None:
        return [row.label, row.note]
    fps = frames / row.seconds if frames and row.seconds > 0 else None
    ratio = stab_fps / fps if stab_fps and fps and not row.part else None
    return [row.label, fmt(row.seconds, ".2f"), fmt(row.cpu_s, ".1f"), fmt(fps, ".1f"),
            fmt(fps / clip_fps if fps else None, ".2f"), fmt(ratio, ".2f"), fmt(row.rss_mb, ".0f")]


def clip_block(clip: Clip, rows: list[Row], pushes: list[Row]) -> str:
    """The printed block for one clip: a table, then the ratio and per-frame lines."""
    ceiling, stab = rows[0], rows[1]
    # The ceiling decodes every frame, so its count is the clip's; the peers do not report one.
    frames = ceiling.report("frames") or stab.report("frames") or 0
    stab_fps = frames / stab.seconds if frames and stab.seconds else None
    cells = [table_cells(r, frames, clip.fps, stab_fps) for row in rows for r in [row, *row.parts]]
    header = ["measurement", "time s", "cpu s", "fps", "x realtime", "stabcli speed ratio", "peak RSS MB"]
    lines = [f"{clip.name}  {clip.width}x{clip.height}  {frames} frames @ {clip.fps:g} fps  {clip.pix_fmt}"
             f"  [{clip.origin}]", format_table(header, cells)]
    if ceiling.seconds and stab.seconds:
        # CPU time is reported beside wall time because it barely moves when other
        # processes take the cores, while wall time does (one run each, shared machine).
        lines.append(f"  stabcli/ceiling speed ratio: {ceiling.seconds / stab.seconds:.2f} by wall time,"
                     f" {ceiling.cpu_s / stab.cpu_s:.2f} by CPU time; stabcli minus ceiling:"
                     f" {stab.seconds - ceiling.seconds:+.2f} s wall, {stab.cpu_s - ceiling.cpu_s:+.2f} CPU s")
    bgr_ceiling, bgr_stab = rows[2], rows[3]
    if bgr_stab.seconds and stab.seconds and bgr_ceiling.seconds:
        lines.append(f"  planar YUV path vs BGR path: stabcli {bgr_stab.seconds / stab.seconds:.2f}x faster by wall"
                     f" time, {bgr_stab.cpu_s / stab.cpu_s:.2f}x by CPU time; the BGR path is"
                     f" {bgr_ceiling.seconds / bgr_stab.seconds:.2f}x its own (BGR) ceiling")
    planar = clip.pix_fmt in ("yuv420p", "yuvj420p")
    if not planar:
        lines.append(f"  ({clip.pix_fmt} is not 4:2:0: both stabcli rows take the BGR path)")
    for push, what in zip(pushes, ("frames as the default path takes them" + (" (planar YUV)" if planar else " (BGR)"),
                                   "BGR frames")):
        if push.measured:
            r = push.measured.report
            lines.append(f"  stabilization only (Stabilizer.push on pre-decoded {what}): p50 {r['p50_ms']:.1f} ms,"
                         f" p99 {r['p99_ms']:.1f} ms, max {r['max_ms']:.1f} ms per frame;"
                         f" {r['frames'] / r['seconds']:.1f} fps; {r['seconds']:.2f} s wall,"
                         f" {r['cpu_s']:.2f} CPU s in all")
        else:
            lines.append(f"  stabilization only ({what}): {push.note}")
    if stab.measured:
        lines.append(f"  stabcli trace: {stab.report('fallbacks')} fallback frames,"
                     f" {stab.report('limited')} crop-limited frames")
    return "\n".join(lines)


def clip_from(m: Measured, what: str) -> Clip | None:
    """The Clip a render/largest child described, or None (with a message) if it failed."""
    if not m.ok:
        print(f"{what}: {failure(m)}")
        return None
    desc = {k: v for k, v in m.report.items() if k in Clip.__dataclass_fields__}
    return Clip(**desc) if desc else None


def prepare_clips(tmp: str, seconds: float, uhd: bool = False) -> list[Clip]:
    """The synthetic clips, rendered now, plus the largest shared clip if there is one."""
    clips = []
    for w, h in SYNTH_SIZES + ([(3840, 2160)] if uhd else []):
        m = run_child("render", str(w), str(h), str(seconds), os.path.join(tmp, f"synth_{w}x{h}.mp4"))
        clip = clip_from(m, f"rendering {w}x{h}")
        if clip:
            print(f"rendered {clip.name} ({seconds:g} s) in {m.seconds:.1f} s")
            clips.append(clip)
    if not SHARED_VIDEOS.is_dir():
        print(f"{SHARED_VIDEOS} does not exist: no real clip")
        return clips
    shared = clip_from(run_child("largest", str(SHARED_VIDEOS)), "probing shared videos")
    if shared:
        print(f"real clip: {shared.name} ({shared.width}x{shared.height}), the largest in {SHARED_VIDEOS}")
        clips.append(shared)
    else:
        print(f"no video in {SHARED_VIDEOS}: no real clip")
    return clips


def print_preamble(filters: set[str] | None, fingerprint: str) -> None:
    env = run_child("env")
    print(env.report.get("line", failure(env)) + f", ffmpeg {ffmpeg_version()}, {os.cpu_count()} CPUs")
    print(f"stabcli: {ROOT} at {git_revision(str(ROOT))}, source fingerprint {fingerprint}")
    print(f"start: load average {'%.2f %.2f %.2f' % os.getloadavg()}")
    print(f"encoder everywhere: {CODEC} crf {CRF} preset {PRESET} {PIX_FMT}; PyAV decoder and encoder"
          f" thread_type AUTO, ffmpeg with its default threads")
    print("time s: the work alone for Python rows (after imports), process wall time for ffmpeg."
          " cpu s: user+system, all threads.")
    print("stabcli speed ratio = stabcli fps / row fps (above 1: stabcli is faster). One run each: on a shared"
          " machine, read differences under ~10% as noise.")
    if filters is None:
        print("ffmpeg not on PATH: peers skipped")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="3 s synthetic clips instead of 8 s")
    p.add_argument("--seconds", type=float, help="length of the synthetic clips in seconds (overrides --quick)")
    p.add_argument("--vidstab-python", metavar="PYTHON", default=os.environ.get("STABCLI_VIDSTAB_PYTHON"),
                   help="interpreter with the vidstab package (python vidstab 1.7 needs OpenCV < 5, which may not"
                        " sit beside stabcli's), e.g. a venv with opencv-contrib-python-headless<5 vidstab")
    p.add_argument("--4k", dest="uhd", action="store_true", help="also a synthetic 3840x2160 clip (slow: the peers too)")
    p.add_argument("--child", nargs="+", metavar="ARG", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.seconds is not None and args.seconds <= 0:
        p.error("--seconds must be > 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.child:
        child_main(args.child[0], args.child[1:])
        return 0
    t_start = time.perf_counter()
    seconds = args.seconds or (3.0 if args.quick else 8.0)
    filters = ffmpeg_filters()
    fingerprint = source_fingerprint(str(ROOT / "stabcli"))
    print_preamble(filters, fingerprint)
    with tempfile.TemporaryDirectory(prefix="stabcli-speed-") as tmp:
        for clip in prepare_clips(tmp, seconds, args.uhd):
            rows, push = measure_clip(clip, tmp, filters, args.vidstab_python)
            print()
            print(clip_block(clip, rows, push), flush=True)
    print()
    print_end(str(ROOT / "stabcli"), fingerprint, t_start,
              f"peak RSS of this parent (a floor under the ffmpeg figures) {fmt(own_peak_rss_mb(), '.0f')} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
