"""``stabcli``: the tool box around a stabilization (score a result, plot or view a saved trace).

Why a second command instead of sub-commands of ``stabilize``: stabilizing is
the one job most users have, so it stays ``stabilize INPUT -o OUTPUT`` and
never grows sub-commands. Its first argument is therefore always a video,
and a clip that happens to be called ``score`` or ``plot`` can never be
taken for a command. Everything else (tools that work on the files a run
left behind, or compare runs) lives under ``stabcli``::

    stabcli score shaky.mp4 steady.mp4            # the standard metrics, as a table
    stabcli score shaky.mp4 steady.mp4 --json     # ... as JSON, for scripts
    stabcli plot run.csv -o plots/ --size 1280x720 --crop 10
    stabcli view run.csv --size 1280x720          # the live view's charts of a finished run

Exit codes: 0 done; 1 a file is missing, unreadable, not a video or not a
trace (one line on stderr, never a traceback; ``STABCLI_DEBUG=1`` shows
one); 2 usage error (Click's message); 130 interrupted.
"""

from __future__ import annotations

import json
import math
import os
import sys

import click

from . import __version__
from .errors import StabError


def _fail(message: str, code: int = 1) -> None:
    click.echo(f"stabcli: error: {message}", err=True)
    sys.exit(code)


def _guarded(fn, *args, **kw):
    """Run a library call; turn every failure into one line on stderr and an exit code."""
    try:
        return fn(*args, **kw)
    except StabError as e:
        _fail(str(e))
    except KeyboardInterrupt:
        _fail("interrupted", 130)
    except MemoryError:
        _fail("out of memory")
    except OSError as e:
        _fail(f"{getattr(e, 'filename', None) or 'file'}: {e.strerror or e}")
    except Exception as e:  # never a traceback for the user
        if os.environ.get("STABCLI_DEBUG"):
            raise
        _fail(f"{type(e).__name__}: {e}")


def _parse_size(ctx, param, value):
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT, e.g. 1280x720") from None
    if w <= 0 or h <= 0:
        raise click.BadParameter(f"{value!r}: width and height must be positive")
    return w, h


@click.group(name="stabcli", context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="stabcli")
def main():
    """Tools around stabilization: score a result, plot or view a saved trace.

    To stabilize a video, use `stabilize INPUT -o OUTPUT`.
    """


#: (key in score_pair's result, label, decimals, has an input value)
SCORE_ROWS = (
    ("stability", "stability (0-1, higher = steadier)", 3, True),
    ("jitter_px", "jitter (px RMS, lower = steadier)", 2, True),
    ("jitter_deg", "jitter (deg RMS, lower = steadier)", 3, True),
    ("itf_psnr_db", "ITF (dB, higher = steadier)", 1, True),
    ("cropping_ratio", "cropping ratio (1 = no zoom)", 3, False),
    ("distortion", "distortion (1 = none)", 3, False),
    ("black_border_share", "black border (% of edge ring)", 2, False),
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
    return "\n".join(lines)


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
    from .score import score_pair  # keeps --help fast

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
@click.option("--crop", type=click.FloatRange(min=0, max=50), default=10.0, show_default=True, metavar="PERCENT",
              help="Crop of the run, for the budget lines.")
@click.option("--size", callback=_parse_size, default=None, metavar="WxH",
              help="Frame size of the run, for the budget lines (left out without it).")
def plot(trace, out_dir, ext, title, crop, size):
    """Draw figures from a saved trace (CSV or JSON).

    TRACE is the per-frame file a run wrote; nothing is re-run. Writes
    motion, path, gain, features and summary figures to DIR and prints
    their paths.
    """
    from .diagnostics.dump import read_trace
    from .diagnostics.plots import plot_all

    columns = _guarded(read_trace, trace)
    if title is None:
        title = os.path.splitext(os.path.basename(trace))[0]
    for path in _guarded(plot_all, columns, out_dir, title, ext=ext, crop_percent=crop, size=size):
        click.echo(path)


@main.command()
@click.argument("trace")
@click.option("--listen", default="127.0.0.1:8765", show_default=True, metavar="HOST:PORT",
              help="Address to serve the page at; any host but the loopback is guarded by a random token.")
@click.option("--crop", type=click.FloatRange(min=0, max=50), default=10.0, show_default=True, metavar="PERCENT",
              help="Crop of the run, for the budget lines.")
@click.option("--size", callback=_parse_size, default=None, metavar="WxH",
              help="Frame size of the run, for the budget lines (left out without it).")
@click.option("--no-browser", is_flag=True, help="Only print the URL; do not open a browser.")
def view(trace, listen, crop, size, no_browser):
    """Chart a saved trace (CSV or JSON) in the live view's page, for a finished run.

    The same charts as `stabilize --view` (motion raw against smoothed,
    correction against the crop budget, gain, fallbacks), over the whole run.
    Serves until Ctrl-C.
    """
    import signal
    import time

    from .diagnostics.dump import read_trace
    from .view import parse_address, serve_trace
    from .view.address import token_for

    try:
        address = parse_address(listen)
    except StabError as e:
        raise click.BadParameter(str(e), param_hint="--listen") from None
    columns = _guarded(read_trace, trace)
    name = os.path.basename(trace)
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
