"""``stabcli``: the tool box around a stabilization (score a result, plot or view a saved trace).

Why a second command instead of sub-commands of ``stabilize``: stabilizing is
the one job most users have, so it stays ``stabilize INPUT -o OUTPUT`` and
never grows sub-commands. Its first argument is therefore always a video,
and a clip that happens to be called ``score`` or ``plot`` can never be
taken for a command. Everything else (tools that work on the files a run
left behind, or compare runs) lives under ``stabcli``::

    stabcli score shaky.mp4 steady.mp4            # the standard metrics, as a table
    stabcli score shaky.mp4 steady.mp4 --json     # ... as JSON, for scripts
    stabcli plot run.csv -o plots/                 # size and crop read from the trace's header
    stabcli view run.csv                          # the live view's charts of a finished run

Exit codes: 0 done; 1 a file is missing, unreadable, not a video or not a
trace (one line on stderr, never a traceback; ``STABCLI_DEBUG=1`` shows
one); 2 usage error (one line too, as stabilize's); 130 interrupted.
"""

from __future__ import annotations

import json
import math
import os
import sys

import click

from .. import __version__
from ..errors import StabError, failure_line, is_internal
from .common import ToolGroup, fail, parse_ignore, parse_size, stall_timeout_option

#: ``--stall-timeout``'s help where the outputs are files (a FIFO among them), not streams.
STALL_HELP = ("Give up on an output FIFO that no program opens to read, or whose reader takes no data, "
              "after this long (0: wait for ever).")


def _fail(message: str, code: int = 1) -> None:
    fail(message, code, prog="stabcli")


def _measure(detect_file, input, config, max_frames, progress):
    """``(motion, None)``; on a stop signal after some frames, ``(what was measured, the stop)``."""
    try:
        return detect_file(input, config, max_frames=max_frames, progress=progress), None
    except KeyboardInterrupt as stop:
        motion = getattr(stop, "motion", None)
        if motion is None or not len(motion):
            raise
        return motion, stop


def _guarded(fn, *args, **kw):
    """Run a library call; turn every failure into one line on stderr and an exit code."""
    try:
        return fn(*args, **kw)
    except (Exception, KeyboardInterrupt) as e:  # never a traceback for the user
        if is_internal(e) and os.environ.get("STABCLI_DEBUG"):
            raise
        _fail(*failure_line(e))


@click.group(name="stabcli", cls=ToolGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="stabcli")
def main():
    """Tools around stabilization: score a result, plot or view a saved trace.

    To stabilize a video, use `stabilize INPUT -o OUTPUT`.
    """


#: (key in score_pair's result, label, decimals, has an input value)
SCORE_ROWS = (
    ("stability", "stability (0-1: share of slow motion)", 3, True),
    ("jitter_px", "jitter (px RMS, lower = steadier)", 2, True),
    ("jitter_deg", "jitter (deg RMS, lower = steadier)", 3, True),
    ("itf_psnr_db", "ITF (dB, higher = steadier)", 1, True),
    ("cropping_ratio", "cropping ratio (1 = no zoom)", 3, False),
    ("distortion", "distortion (1 = none)", 3, False),
    ("black_border_share", "black border added (% of edge ring)", 2, False),
)


def _fmt(v, decimals: int, percent: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    v = v * 100 if percent else v
    return f"{v + 0.0 if round(v, decimals) else 0.0:.{decimals}f}"  # never "-0.00"


def score_table(r: dict, input_name: str, output_name: str) -> str:
    """The score as a plain-text table (metric, input, output)."""
    lines = [f"{input_name} -> {output_name}: {r['frames']} frames at {r['fps']:.3g} fps",
             f"{'metric':<38}{'input':>9}{'output':>9}"]
    for key, label, dec, has_input in SCORE_ROWS:
        pct = key == "black_border_share"
        inp = _fmt(r.get(f"input_{key}"), dec) if has_input else "-"
        lines.append(f"{label:<38}{inp:>9}{_fmt(r[key], dec, pct):>9}")
    lines += score_notes(r)
    return "\n".join(lines)


def score_notes(r: dict) -> list[str]:
    """What the figures mean where they seem to disagree.

    Stability is a share of the motion's spectrum, blind to its amount: when
    the slow part goes with the shake, or what is left is small and fast,
    the share falls even though the shake fell by half. Jitter is the amount.
    """
    si, so = r.get("input_stability"), r.get("stability")
    ji, jo = r.get("input_jitter_px"), r.get("jitter_px")
    if None in (si, so, ji, jo) or not all(map(math.isfinite, (si, so, ji, jo))) or ji <= 0:
        return []
    if so < si and jo < ji:
        return [f"note: jitter fell by {100 * (1 - jo / ji):.0f} %: the output shakes less. Stability is the "
                f"share of the motion left that is slow, not how much motion is left, so it can fall while the "
                f"shake falls; jitter is the amount."]
    return []


@main.command()
@click.argument("input")
@click.argument("output")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON instead of a table.")
@click.option("--max-frames", type=click.IntRange(min=2), default=None, metavar="N",
              help="Compare only the first N frames.")
def score(input, output, as_json, max_frames):
    """Score OUTPUT (a stabilized video) against INPUT (its source).

    Stability, jitter and ITF are measured for both; cropping ratio,
    distortion and black border compare OUTPUT with INPUT frame by frame.
    All motion is measured on the pictures (phase correlation + ECC), so any
    stabilizer's output can be scored.
    """
    from ..score import score_pair  # keeps --help fast

    r = _guarded(score_pair, input, output, max_frames=max_frames)
    if r["frames_differ"]:
        click.echo(f"stabcli: warning: {input} and {output} have different frame counts; "
                   f"compared the first {r['frames']}", err=True)
    if as_json:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}
        click.echo(json.dumps({"input": input, "output": output, **clean}, indent=2))
    else:
        click.echo(score_table(r, input, output))


@main.command()
@click.argument("trace")
@click.option("-o", "--output", "out_dir", required=True, metavar="DIR",
              help="Folder for the figures (made if missing).")
@click.option("--format", "ext", type=click.Choice(["png", "svg", "pdf"]), default="png", show_default=True,
              help="Image format.")
@click.option("--title", default=None, help="Clip name in the figure titles (default: the trace's file name).")
@click.option("--crop", type=click.FloatRange(min=0, max=50), default=None, metavar="PERCENT",
              help="Crop of the run, for the budget lines [default: the trace's own record of the zoom used, "
                   "else 10].")
@click.option("--size", callback=parse_size, default=None, metavar="WxH",
              help="Frame size of the run, for the budget lines [default: from the trace's header; left out "
                   "for an older trace without it].")
@click.option("-y", "--overwrite", is_flag=True, help="Replace figures already in DIR.")
@stall_timeout_option(STALL_HELP)
def plot(trace, out_dir, ext, title, crop, size, overwrite, stall_timeout):
    """Draw figures from a saved trace (CSV or JSON).

    TRACE is the per-frame file a run wrote; nothing is re-run. Writes
    motion, path, gain, features and summary figures to DIR and prints
    their paths.
    """
    from ..diagnostics.dump import read_trace, read_trace_meta
    from ..diagnostics.report import figure_paths, plot_all
    from ..io.target import check_output_name, open_fifos, plan_targets

    _guarded(check_output_name, out_dir)  # before any folder is made: file:///tmp/p made one called "file:"
    columns = _guarded(read_trace, trace)
    # A trace says what made it (stabcli.diagnostics.dump.trace_meta): nothing to re-type.
    meta = _guarded(read_trace_meta, trace)
    if size is None and meta.get("width") and meta.get("height"):
        size = (int(meta["width"]), int(meta["height"]))
    if crop is None:
        crop = float(meta.get("crop_percent", 10.0))
    if title is None:
        title = meta.get("input") and os.path.basename(meta["input"]) or os.path.splitext(os.path.basename(trace))[0]
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):  # makedirs says only "File exists"
        _fail(f"{out_dir}: not a folder; -o names the folder the figures go into", 2)
    _guarded(os.makedirs, out_dir, exist_ok=True)
    # The same rule as every file stabilize writes: never the trace itself, -y to replace.
    # The figures this trace gets (no gain one without a Kalman gain): each drawn into its own name.
    targets = _guarded(plan_targets, trace, [("-o", p) for p in figure_paths(out_dir, ext, trace=columns)],
                       overwrite)
    _guarded(open_fifos, targets, stall_timeout or None)  # a figure's FIFO nobody reads: refused before drawing
    for path in _guarded(plot_all, columns, out_dir, title, ext=ext, crop_percent=crop, size=size,
                         targets=targets):
        click.echo(path)


@main.command()
@click.argument("input")
@click.option("-o", "--output", required=True, metavar="FILE",
              help="Motion file to write (.json, or .json.gz compressed).")
@click.option("--motion", "model", type=click.Choice(["translation", "rigid", "similarity", "affine", "homography"]),
              default="similarity", show_default=True, help="Motion model fitted between frames (as stabilize's).")
@click.option("--analysis-width", type=click.IntRange(min=64, max=4096), default=640, show_default=True,
              metavar="PX", help="Width of the grayscale copy the motion is measured on (as stabilize's).")
@click.option("--ignore", multiple=True, callback=parse_ignore, metavar="X,Y,W,H",
              help="A rectangle fixed to the camera, left out of the fit (as stabilize's). Repeatable.")
@click.option("--auto-ignore/--no-auto-ignore", default=True, show_default=True,
              help="Find parts fixed to the camera by themselves (as stabilize's).")
@click.option("--max-frames", type=click.IntRange(min=1), default=None, metavar="N", help="Only the first N frames.")
@click.option("-y", "--overwrite", is_flag=True, help="Replace an existing motion file.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
@stall_timeout_option(STALL_HELP)
def detect(input, output, model, analysis_width, ignore, auto_ignore, max_frames, overwrite, quiet, stall_timeout):
    """Measure the motion of INPUT once and save it (the first pass of the offline modes).

    Then `stabilize INPUT -o OUT --motion-file FILE --smoother l1` (or any
    smoother, any crop) renders from it without tracking again. The format
    is versioned JSON, described in stabcli/motionfile.py.
    """
    from ..config import FeatureConfig, MotionConfig, MotionModel, StabilizerConfig
    from ..io.target import open_fifos, plan_targets
    from ..motionfile import motion_file_name, write_motion
    from ..offline import detect_file

    if not motion_file_name(output):
        raise click.BadParameter(f"{output}: a motion file ends in .json or .json.gz", param_hint="-o")
    config = StabilizerConfig(features=FeatureConfig(analysis_width=analysis_width, ignore_px=ignore,
                                                     auto_ignore=auto_ignore),
                              motion=MotionConfig(model=MotionModel(model)))
    target = _guarded(plan_targets, input, [("-o", output)], overwrite)[0]
    _guarded(open_fifos, [target], stall_timeout or None)  # a FIFO nobody reads: refused before the whole pass
    bar = None
    if not quiet:
        from tqdm import tqdm

        from .common import QuietStderr

        bar = tqdm(unit="frame", desc=f"{os.path.basename(input)} motion", file=QuietStderr(), mininterval=0.5,
                   total=max_frames)
    try:
        motion, stop = _guarded(_measure, detect_file, input, config, max_frames,
                                (lambda n: bar.update(n - bar.n)) if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    if stop is not None:
        # Stopped: the frames measured are kept, marked as measured on that many (a run on more refuses it).
        from ..signals import deferred_signals

        with deferred_signals(lambda name: None):  # a second signal must not cost the file being written
            _guarded(write_motion, target, motion, config, input, len(motion))
        why = failure_line(stop)[0]
        _fail(f"{why}; the {len(motion)} frames measured are in {output} (stabilize takes it with "
              f"--max-frames {len(motion)})", 130)
    _guarded(write_motion, target, motion, config, input, max_frames)
    if not quiet:
        from ..entry import say

        fell = sum(e.failure is not None for e in motion.estimates)
        say(f"stabcli: {len(motion)} frames ({motion.size[0]}x{motion.size[1]}, {motion.fps:g} fps), "
            f"{fell} fell back; wrote {output}")


@main.command()
@click.argument("trace")
@click.option("--listen", default="127.0.0.1:8765", show_default=True, metavar="HOST:PORT",
              help="Address to serve the page at; any host but the loopback is guarded by a random token.")
@click.option("--crop", type=click.FloatRange(min=0, max=50), default=None, metavar="PERCENT",
              help="Crop of the run, for the budget lines [default: from the trace's header, else 10].")
@click.option("--size", callback=parse_size, default=None, metavar="WxH",
              help="Frame size of the run, for the budget lines [default: from the trace's header].")
@click.option("--no-browser", is_flag=True, help="Only print the URL; do not open a browser.")
def view(trace, listen, crop, size, no_browser):
    """Chart a saved trace (CSV or JSON) in the live view's page, for a finished run.

    The same charts as `stabilize --view` (motion raw against smoothed,
    correction against the crop budget, gain, fallbacks), over the whole run.
    Serves until Ctrl-C.
    """
    import signal
    import time

    from ..diagnostics.dump import read_trace, read_trace_meta
    from ..view import parse_address, serve_trace
    from ..view.address import token_for

    try:
        address = parse_address(listen)
    except StabError as e:
        raise click.BadParameter(str(e), param_hint="--listen") from None
    columns = _guarded(read_trace, trace)
    meta = _guarded(read_trace_meta, trace)  # what made the trace: nothing to re-type
    if size is None and meta.get("width") and meta.get("height"):
        size = (int(meta["width"]), int(meta["height"]))
    if crop is None:
        crop = float(meta.get("crop_percent", 10.0))
    name = os.path.basename(meta.get("input") or trace)
    try:
        server = serve_trace(columns, name, address, crop, size, token_for(address))
    except StabError as e:
        raise click.BadParameter(str(e), param_hint="--listen") from None
    click.echo(f"view: {server.url}  ({len(columns['frame'])} frames; Ctrl-C to stop)", err=True)
    if not no_browser and _graphical_session():
        import webbrowser

        webbrowser.open(server.url)

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()


def _graphical_session() -> bool:
    """A browser can be shown: never start a text-mode one in the terminal the server runs in."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


if __name__ == "__main__":  # pragma: no cover
    main(prog_name="stabcli")
