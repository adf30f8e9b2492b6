"""Command line: options -> config -> library call; errors -> one line + exit code.

Exit codes: 0 done; 1 runtime error (one line on stderr); 2 usage error;
130 interrupted (the output still holds every frame written so far).
"""

from __future__ import annotations

import math
import os
import sys

import click

from . import __version__
from .config import Border, FeatureConfig, MotionConfig, MotionModel, RenderConfig, SmoothingConfig, StabilizerConfig
from .entry import CLOSED_STD_FDS, say
from .errors import StabError
from .io.sinks import FORMATS, SinkOptions, check_codec
from .io.sources import RAW_PIX_FMTS, SourceOptions
from .io.writer import STALL_TIMEOUT_S
from .smoothing import DELAY_SMOOTHERS, REGISTRY, is_offline

EPILOG = """\b
Examples:
  stabilize shaky.mp4 -o steady.mp4
  stabilize shaky.mp4 -o steady.mkv --crop 15 --crf 18
  stabilize drone.mp4 -o steady.mp4 --smoother gaussian --lag 15
  stabilize 0 -o cam.mp4 --size 1280x720 --fps 30 --stats
  ffmpeg -i in.mp4 -f nut - | stabilize - -o steady.mp4
  stabilize cam.mp4 -o - | ffplay -
  stabilize rtsp://robot/cam -o udp://127.0.0.1:5000 --format mpegts
  stabilize 0 -o cam.mp4 --view             (open http://127.0.0.1:8765/)
  stabilize cam.mp4 -o /dev/null --format nut --realtime --view 0.0.0.0:8765
  stabilize a.mp4 b.mov clips/ -o steady/ --jobs 2 --skip-existing
"""


class FiniteFloatRange(click.FloatRange):
    """A FloatRange that also refuses nan: NaN compares false with both bounds, so FloatRange lets it in."""

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


#: What an FFmpeg user types, and the stabcli spelling of it (an option, or a sentence).
FFMPEG_HABITS = {
    "-c:v": "--codec", "-vcodec": "--codec", "-codec:v": "--codec", "-c": "--codec", "-codec": "--codec",
    "-r": "--fps", "-s": "--size", "-pix_fmt": "--pix-fmt", "-an": "--no-audio", "-f": "--format",
    "-vframes": "--max-frames", "-frames:v": "--max-frames",
    **dict.fromkeys(("-q:v", "-qscale:v", "-qscale"), "stabilize's quality setting is --crf (0-63, lower is better)"),
    "-b:v": "stabilize encodes at a constant quality, not a bitrate: use --crf (lower is better)",
    "-c:a": "audio is copied as it is; --no-audio drops it", "-acodec": "audio is copied as it is; --no-audio drops it",
}


FLAGS = ("--no-audio",)


def ffmpeg_habit(token: str, next_token: str | None, known: set[str]) -> str | None:
    """The stabcli spelling of an FFmpeg-style option ``token`` (``-crf``), or None if it is not one."""
    value = f" {next_token}" if next_token and not next_token.startswith("-") else ""
    if token == "-i":
        return f"-i: stabilize takes its input without -i: stabilize{value or ' IN'} -o OUT"
    if "--" + token[1:] in known:
        return f"{token}: stabilize's long options take two dashes: --{token[1:]}{value}"
    hint = FFMPEG_HABITS.get(token)
    if hint is None:
        return None
    if hint.startswith("--"):
        return f"{token} is FFmpeg's spelling; stabilize's is {hint}{'' if hint in FLAGS else value}"
    return f"{token}: {hint}"


class OneLineUsageError(click.UsageError):
    """A usage error shown as the one line a script reads, with where to look."""

    def show(self, file=None) -> None:
        line = " ".join(self.format_message().split())
        say(f"stabilize: error: {line} (stabilize --help lists the options)")


class StabCommand(click.Command):
    """The stabilize command: every usage error in one line; FFmpeg spellings answered with ours."""

    def make_context(self, info_name, args, parent=None, **extra):
        args = list(args)
        try:
            return super().make_context(info_name, list(args), parent=parent, **extra)
        except click.NoSuchOption as e:
            raise OneLineUsageError(self._habit(args, e.option_name) or e.format_message()) from None
        except click.UsageError as e:
            raise OneLineUsageError(e.format_message()) from None

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except OneLineUsageError:
            raise
        except click.UsageError as e:
            raise OneLineUsageError(e.format_message()) from None

    def _habit(self, args: list[str], option: str) -> str | None:
        """What the user meant by the token that Click read as the unknown ``option``."""
        known = {name for p in self.params for name in getattr(p, "opts", ())}
        for i, token in enumerate(args):
            if token == "--":
                break
            # Click reads -crf as -c -r -f and -q:v as -q -: -v: the token holds the unknown letter.
            single = token.startswith("-") and not token.startswith("--") and token not in known
            if single and (token == option or (len(token) > 2 and option[1:] in token[1:])):
                return ffmpeg_habit(token.split("=")[0], args[i + 1] if i + 1 < len(args) else None, known)
        return None


def parse_size(ctx, param, value):
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
        if w < 2 or h < 2 or w > 16384 or h > 16384:
            raise ValueError
        return w, h
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT (e.g. 1280x720)") from None


def _fail(message: str, code: int = 1, bar=None) -> None:
    """Print ``message`` as the one error line on stderr and exit with ``code``.

    A progress bar still on screen is cleared first rather than left above the
    error, and a message that spans lines (an FFmpeg log, a chained error) is
    joined into one: scripts read the error as the last line of stderr.
    """
    if bar is not None:
        bar.leave = False
        try:
            bar.close()
        except (OSError, ValueError):
            pass
    line = " ".join(str(message).split())
    say(f"stabilize: error: {line}")
    sys.exit(code)


def parse_ignore(ctx, param, values):
    """``--ignore x,y,w,h`` (repeatable): rectangles in pixels of the input."""
    rects = []
    for v in values or ():
        try:
            r = tuple(int(p) for p in v.split(","))
            if len(r) != 4 or min(r) < 0 or r[2] == 0 or r[3] == 0:
                raise ValueError
        except ValueError:
            raise click.BadParameter(f"{v!r} is not x,y,w,h in pixels (e.g. 0,0,320,40)") from None
        rects.append(r)
    return tuple(rects)


class _Stderr:
    """stderr for progress bars: once a write fails (closed, full, | head gone) the bar goes quiet.

    Progress is chatter: it must never fail a run, nor be taken for the
    video's reader leaving (which a failed write to stdout means).
    """

    def __init__(self):
        self.broken = False

    def write(self, text: str) -> None:
        if self.broken or sys.stderr is None:
            return
        try:
            sys.stderr.write(text)
        except (OSError, ValueError):
            self.broken = True

    def flush(self) -> None:
        if self.broken or sys.stderr is None:
            return
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            self.broken = True

    def isatty(self) -> bool:
        try:
            return bool(sys.stderr) and sys.stderr.isatty()
        except (OSError, ValueError):
            return False


def parse_crop(ctx, param, value):
    """``--crop``: a percentage, ``auto``, or None (the default of the smoother chosen)."""
    if value is None or str(value).lower() == "auto":
        return None if value is None else "auto"
    try:
        crop = float(value)
    except ValueError:
        raise click.BadParameter(f"{value!r} is not a percentage or auto") from None
    if not 0 <= crop <= 50:
        raise click.BadParameter(f"{value} is not between 0 and 50")
    return crop


#: Smoothers whose default crop is the automatic one (they run in two passes anyway).
AUTO_CROP_DEFAULT = ("l1",)


def build_config(smoother: str, smoothing: float, lag: int, motion: str, crop: float | str | None, border: str,
                 analysis_width: int, max_zoom: float | None = None, delay: int = 0,
                 ignore: tuple = ()) -> StabilizerConfig:
    """The config ``stabilize`` runs with; ``crop`` is a percentage, ``"auto"`` or None (the smoother's default)."""
    if crop is None:
        crop = "auto" if smoother in AUTO_CROP_DEFAULT else RenderConfig.crop_percent
    auto = crop == "auto"
    # auto: the crop percentage is the budget's default bound (--max-zoom raises it).
    percent = RenderConfig.crop_percent if auto else float(crop)
    render = RenderConfig(crop_percent=percent, border=Border(border))
    if max_zoom is not None and max_zoom < render.zoom and not auto:
        raise click.BadParameter(f"{max_zoom:g} is below the zoom of --crop {percent:g} ({render.zoom:.3f})",
                                 param_hint="--max-zoom")
    if auto and max_zoom is not None:
        # The bound of the automatic crop is --max-zoom itself, even when below the default crop's.
        if max_zoom > 2.0:
            raise click.BadParameter(f"{max_zoom:g}: with --crop auto the zoom is at most 2 (a 50 % crop)",
                                     param_hint="--max-zoom")
        percent = 100.0 * (1.0 - 1.0 / max_zoom)
        max_zoom = None
    if is_offline(smoother) and not auto:
        if percent <= 0:
            raise click.BadParameter(f"the {smoother} smoother needs a crop budget: --crop above 0, or auto",
                                     param_hint="--crop")
        if max_zoom is not None:
            raise click.BadParameter(f"with {smoother} the zoom is planned for the whole clip: use --crop auto "
                                     f"--max-zoom {max_zoom:g} (its bound) or a fixed --crop", param_hint="--max-zoom")
    return StabilizerConfig(
        features=FeatureConfig(analysis_width=analysis_width, ignore_px=ignore),
        motion=MotionConfig(model=MotionModel(motion)),
        smoothing=SmoothingConfig(method=smoother, time_constant_s=smoothing, lag_frames=lag, delay_frames=delay),
        render=RenderConfig(crop_percent=percent, border=Border(border), max_zoom=max_zoom, auto_crop=auto),
    )


def given_settings(ctx: click.Context) -> frozenset[str]:
    """The encoder settings typed on the command line: an encoder that cannot honour one is refused, not silent."""
    from click.core import ParameterSource

    return frozenset(name for name in ("crf", "preset")
                     if ctx.get_parameter_source(name) not in (None, ParameterSource.DEFAULT))


def check_outputs(outputs, sink_opts: SinkOptions, given, quiet: bool) -> None:
    """Try the container and encoder of every video output in memory; exit 2 with one line if one cannot work.

    ``outputs`` holds ``(label, path, options or None)``: how the user named it
    (``-o x.mp4``), where it goes, and its own options (None: ``sink_opts``).
    """
    from .errors import SettingError
    from .io.encoding import check_output

    for label, path, opts in outputs:
        try:
            plan = check_output(path, opts or sink_opts, given, label)
        except SettingError as e:
            _fail(str(e), 2)
        for warning in plan.warnings:  # about the user's own setting: said even with -q
            say(f"stabilize: warning: {warning}")
        if not quiet:
            for note in plan.notes:
                say(f"stabilize: note: {note}")


def summary_line(result, auto_crop: bool = False) -> str:
    from .trace import HELD_CUT

    st = result.stats
    parts = [f"{result.frames_out} frames in {result.seconds:.1f} s ({result.fps:.1f} fps)",
             f"correction mean {st.corr_mean_px:.1f} px, max {st.corr_max_px:.1f} px"]
    if auto_crop:
        crop = f"automatic crop {100 * (1 - 1 / result.zoom):.1f} % (zoom {result.zoom:.3f})"
        if result.zoom_wanted > result.zoom + 1e-3:
            # At its bound, the clip's shake was eased off rather than held: say what would hold it.
            more = (f"--max-zoom {result.zoom_wanted:.2f} would hold it" if result.zoom_wanted < 2.0 - 1e-3
                    else "even --max-zoom 2 would not hold it all")
            crop += f", at its bound: the shake needed more, eased off instead ({more})"
        parts.append(crop)
    if st.fallback_frames:
        reasons = ", ".join(f"{k}: {v}" for k, v in st.fallbacks.most_common(3))
        parts.append(f"{st.fallback_frames} frames fell back ({reasons})")
    else:
        parts.append("no fallbacks")
    if st.limited:
        parts.append(f"{st.limited} frames held by the crop budget (over {100 * HELD_CUT:.0f} % of their "
                     f"correction cut)")
    if result.decode_errors:
        parts.append(f"{result.decode_errors} damaged packets skipped")
    if result.dropped:
        parts.append(f"{result.dropped} stale live frames skipped")
    return "; ".join(parts)


def plan_outputs(input, output, overwrite, config, stats_json, transforms, plot_dir, plot_format, show_tracks,
                 compare):
    """Every file this run writes, checked together before any work; the video's target and the taps.

    One rule for all (:mod:`stabcli.io.target`): never the input, never each
    other, never an existing file without -y, partial then put in place.
    Returns ``(video target, stats target or None, taps)``.
    """
    from .diagnostics.plots import figure_paths
    from .io.target import plan_targets

    if transforms:
        from .diagnostics.dump import trace_format

        try:
            trace_format(transforms)
        except StabError as e:
            raise click.BadParameter(str(e), param_hint="--transforms") from None
    wanted = [("-o", output), ("--stats-json", stats_json), ("--transforms", transforms),
              ("--show-tracks", show_tracks), ("--compare", compare)]
    if plot_dir:
        wanted += [("--plot", p) for p in figure_paths(plot_dir, plot_format, smoother=config.smoothing.method)]
    wanted = [(role, path) for role, path in wanted if path]
    try:
        if plot_dir:
            os.makedirs(plot_dir, exist_ok=True)
        targets = plan_targets(input, wanted, overwrite)
    except StabError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"{plot_dir}: cannot create plot folder ({e.strerror or e})")
    by_role = {}
    for t in targets:
        by_role.setdefault(t.role, []).append(t)
    taps: list = []
    from .diagnostics import CompareTap, PlotTap, TraceWriter, TrackOverlayTap

    try:
        writer = None
        if transforms:
            writer = TraceWriter(by_role["--transforms"][0], config)
            taps.append(writer)
        if plot_dir:
            title = "camera" if input.isdigit() else os.path.basename(input)
            # A trace on stdout cannot be read back: the plots then keep their own copy.
            dump = writer if transforms != "-" else None
            taps.append(PlotTap(plot_dir, title=title, ext=plot_format, crop_percent=config.render.crop_percent,
                                dump=dump, targets=by_role["--plot"], smoother=config.smoothing.method))
        if show_tracks:
            taps.append(TrackOverlayTap(by_role["--show-tracks"][0]))
        if compare:
            taps.append(CompareTap(by_role["--compare"][0]))
    except (StabError, OSError) as e:
        for tap in taps:
            tap.abort()
        _fail(str(e))
    stats = by_role.get("--stats-json", [None])[0]
    return by_role["-o"][0], stats, taps


def write_stats_json(target, latency) -> None:
    """``--stats-json``: the figures of ``--stats``, as JSON, through the run's output rule."""
    import json

    target.write_bytes((json.dumps(latency.as_dict(), indent=2) + "\n").encode())


def open_view(address: str, input: str, config) -> object:
    """The live view's tap, listening already (a port in use is a usage error); its URL on stderr."""
    from .view import ViewTap

    try:
        view = ViewTap(address, crop_percent=config.render.crop_percent,
                       title="camera " + input if input.isdigit() else os.path.basename(input))
    except StabError as e:
        raise click.BadParameter(str(e), param_hint="--view") from None
    say(f"view: {view.url}")  # even with -q: the page cannot be found without it
    return view


@click.command(cls=StabCommand, epilog=EPILOG, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("inputs", nargs=-1, required=True, metavar="INPUT...")
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Output: a file (.mp4, .mkv, .mov, ...), - for stdout, or an URL (udp://, srt://, rtmp://); "
                   "a folder (existing, or ending in /) for a batch.")
@click.option("--format", "out_format", type=click.Choice(sorted(FORMATS)), default=None,
              help="Container for - and URLs [default: nut for -, mpegts for udp/srt/tcp].")
@click.option("--input-format", type=click.Choice(["rawvideo", "nut", "y4m", "matroska", "mpegts"]), default=None,
              help="Force the input container (needed for raw frames on stdin).")
@click.option("--stream", "stream_index", type=click.IntRange(min=0), default=None, metavar="N",
              help="Video stream to stabilize, by its index as ffprobe lists it (#0:N) [default: the one FFmpeg "
                   "picks: the largest picture, cover art last].")
@click.option("--size", callback=parse_size, metavar="WxH", help="Raw input size, or the size to ask a camera for.")
@click.option("--pix-fmt", type=click.Choice(RAW_PIX_FMTS), default=None, help="Raw input pixel format.")
@click.option("--fps", type=FiniteFloatRange(min=0.1, max=1000), default=None, help="Raw input rate, or a camera request.")
@click.option("--live", is_flag=True, help="Treat the input as live: zero look-ahead, low-latency encoding, stale frames dropped (on by default for cameras and network URLs; a stdin pipe is paced by its writer).")
@click.option("--realtime", is_flag=True, help="Read a file at its own frame rate, to rehearse a live feed (implies --live).")
@click.option("--stats", "show_stats", is_flag=True, help="Print achieved fps and per-frame latency percentiles at the end.")
@click.option("--stats-json", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Write the --stats figures as JSON.")
@click.option("--stall-timeout", type=click.FloatRange(min=0, max=86400), default=STALL_TIMEOUT_S, show_default=True,
              metavar="SECONDS", help="Give up on a pipe, device or network output whose reader takes no data for this long (0: wait for ever).")
@click.option("-y", "--overwrite", is_flag=True, help="Replace an existing output file.")
@click.option("--smoother", type=click.Choice(sorted(REGISTRY)), default="kalman", show_default=True,
              help="Camera-path smoother: kalman (causal, live), planner (crop-aware, causal; --delay frames ahead), lag (Kalman + RTS, --lag frames ahead), gaussian (--lag frames ahead), l1 (offline optimal path, two passes over a file), tripod (lock the view), none (baseline).")
@click.option("--smoothing", "smoothing_s", type=FiniteFloatRange(min=0.01, max=30), default=SmoothingConfig.time_constant_s, show_default=True,
              metavar="SECONDS", help="Smoothing time constant of the kalman smoother (lag uses half its look-ahead).")
@click.option("--lag", type=click.IntRange(min=1, max=300), default=SmoothingConfig.lag_frames, show_default=True, metavar="FRAMES",
              help="Look-ahead of the lag and gaussian smoothers; lag smooths with a time constant of half of it.")
@click.option("--delay", type=click.IntRange(min=0, max=5), default=SmoothingConfig.delay_frames, show_default=True,
              metavar="FRAMES", help="Frames the kalman or planner smoother waits for before showing one (0-5; 0 is live).")
@click.option("--ignore", multiple=True, callback=parse_ignore, metavar="X,Y,W,H",
              help="Leave this rectangle (pixels of the input) out of the motion fit: an overlay, logo or "
                   "hood fixed to the camera. Repeatable.")
@click.option("--motion", type=click.Choice([m.value for m in MotionModel]), default="similarity", show_default=True,
              help="Motion model fitted between frames.")
@click.option("--crop", callback=parse_crop, default=None, metavar="PERCENT|auto",
              help=f"Share of the picture cut off and zoomed back so no border shows; 0 keeps the full frame. auto (files only, two passes): the smallest crop that holds 99 % of the frames' corrections (the rest eased off, no border), at most --max-zoom or {RenderConfig.crop_percent:g} %.  [default: {RenderConfig.crop_percent:g}; auto for l1]")
@click.option("--motion-file", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Plan from the motion `stabcli detect` measured (.json): no tracking, the input read once; try smoothers and crops on a long clip in seconds.")
@click.option("--max-zoom", type=FiniteFloatRange(min=1.0, max=4.0), default=None, metavar="FACTOR",
              help="Let the crop grow (0.1x per second at most) up to this zoom while shake exceeds it, then relax back; e.g. 1.25. With --crop auto: the largest zoom it may choose.")
@click.option("--border", type=click.Choice([b.value for b in Border]), default="replicate", show_default=True,
              help="Fill for uncovered pixels (visible only with --crop 0).")
@click.option("--analysis-width", type=click.IntRange(min=64, max=4096), default=FeatureConfig.analysis_width, show_default=True,
              metavar="PX", help="Width of the grayscale copy used for motion analysis.")
@click.option("--codec", default=None, help="Video encoder, any FFmpeg encoder name [default: libx264; rawvideo for y4m, rawvideo and - ].")
@click.option("--crf", type=click.IntRange(min=0, max=63), default=SinkOptions.crf, show_default=True, help="Encoder quality (lower is better).")
@click.option("--preset", default=SinkOptions.preset, show_default=True, help="Encoder speed preset (x264/x265).")
@click.option("--no-audio", is_flag=True, help="Drop audio streams instead of copying them.")
@click.option("--max-frames", type=click.IntRange(min=1), default=None, metavar="N",
              help="Stop after N frames (a quick preview).")
# Not dir_okay=False: in batch mode --transforms names a folder; a single run checks that itself.
@click.option("--transforms", type=click.Path(), default=None, metavar="FILE",
              help="Write the per-frame motion trace (.csv or .json, - for CSV on stdout; columns in the README); "
                   "in batch mode a folder, one DIR/NAME.csv per file.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Draw motion, path, gain and feature plots into DIR at the end of the run; "
                   "in batch mode DIR/NAME/ per file.")
@click.option("--plot-format", type=click.Choice(["png", "svg", "pdf"]), default="png", show_default=True,
              help="File type of the --plot figures.")
@click.option("--show-tracks", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Also write the source video with the tracked features and their trails drawn.")
@click.option("--compare", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Also write original and stabilized side by side (stacked only for frames over twice as wide as tall).")
@click.option("--view", "view_at", is_flag=False, flag_value="127.0.0.1:8765", default=None, metavar="[HOST:PORT]",
              help="Serve a live view while the run lasts: original beside stabilized and the motion, correction, gain and latency charts of the last 10 s, in a browser (URL on stderr). Default address 127.0.0.1:8765; any other host is guarded by a random token that the printed URL carries.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no summary.")
@click.option("--jobs", "n_jobs", type=click.IntRange(min=1, max=256), default=None, metavar="N",
              help="Batch: files stabilized at once, each in its own process [default: the number of cores].")
@click.option("--suffix", default="_stab", show_default=True,
              help="Batch: added to each input name to name its output.")
@click.option("--ext", "out_ext", default=None, metavar="EXT",
              help="Batch: output extension (mp4, mkv, ...) [default: the input's].")
@click.option("--skip-existing", is_flag=True,
              help="Batch: skip files whose output is already complete; redo interrupted or damaged ones.")
@click.option("--cluster", default=None, metavar="ADDRESS",
              help="Batch: run each file as a task on a Dask scheduler (tcp://host:8786); paths must be on "
                   "storage the workers share. Needs pip install stabcli[cluster].")
@click.version_option(__version__, prog_name="stabilize")
def main(inputs, output, out_format, input_format, stream_index, size, pix_fmt, fps, live, realtime, show_stats,
         stats_json, stall_timeout, overwrite, smoother, smoothing_s, lag, delay, ignore, motion, crop, motion_file,
         max_zoom, border, analysis_width,
         codec, crf, preset, no_audio, max_frames, transforms, plot_dir, plot_format, show_tracks, compare, view_at,
         quiet, n_jobs, suffix, out_ext, skip_existing, cluster):
    """Stabilize a shaky video frame by frame (no look-ahead by default).

    INPUT is a video file, - for stdin, a camera (0, /dev/video0) or an URL
    FFmpeg opens. The result has the same size, frame count and timing,
    with audio copied.

    Several files, a folder or a pattern (*.mp4) with -o FOLDER/ is a batch:
    each INPUT gives FOLDER/NAME_stab.EXT, --jobs files at a time.
    """
    from .run import stabilize_file  # keeps --help fast

    if codec is not None:
        try:
            check_codec(codec)
        except StabError as e:
            raise click.BadParameter(str(e), param_hint="--codec") from None
    if input_format == "rawvideo" and not (size and pix_fmt and fps):
        raise click.UsageError("--input-format rawvideo needs --size WxH, --pix-fmt and --fps")
    if (live or realtime) and smoother in ("gaussian", "lag", "l1"):
        raise click.UsageError(f"--live/--realtime need a causal smoother (kalman, tripod or none), not {smoother}")
    if (live or realtime) and crop == "auto":
        raise click.UsageError("--live/--realtime cannot use --crop auto (it reads the input twice)")
    if delay and smoother not in DELAY_SMOOTHERS:
        raise click.BadParameter(f"only the {' and '.join(DELAY_SMOOTHERS)} smoothers take a delay, not {smoother}",
                                 param_hint="--delay")
    try:
        config = build_config(smoother, smoothing_s, lag, motion, crop, border, analysis_width, max_zoom, delay,
                              ignore)
    except ValueError as e:  # the config's own checks (every stage validates itself)
        raise click.UsageError(str(e)) from None
    from .twopass import needs_two_passes

    if show_tracks and (needs_two_passes(config) or motion_file):
        raise click.UsageError("--show-tracks draws what a one-pass run tracks; not available with l1, --crop auto "
                               "or --motion-file")
    if motion_file and (live or realtime):
        raise click.UsageError("--motion-file plans the whole clip ahead; not available with --live/--realtime")
    from click.core import ParameterSource

    from . import batch

    if plot_format and not plot_dir and \
            click.get_current_context().get_parameter_source("plot_format") != ParameterSource.DEFAULT:
        raise click.UsageError(f"--plot-format {plot_format}: figures are drawn only with --plot DIR; add it, "
                               f"or leave --plot-format out")
    if transforms == "-" and output == "-":
        raise click.UsageError("--transforms - and -o -: the video and the trace cannot share stdout; "
                               "give one of them a file")
    if batch.is_batch(list(inputs), output):
        if transforms == "-":
            raise click.UsageError("--transforms -: a batch writes one trace per file; give a folder")
        batch_opts = {"--format": out_format, "--input-format": input_format, "--size": size, "--pix-fmt": pix_fmt,
                      "--fps": fps, "--live": live, "--realtime": realtime, "--stats": show_stats,
                      "--stats-json": stats_json, "--show-tracks": show_tracks, "--compare": compare,
                      "--motion-file": motion_file, "--stream": stream_index is not None, "--view": view_at}
        refused = [name for name, value in batch_opts.items() if value]
        if refused:
            raise click.UsageError(f"{', '.join(refused)}: not available with several inputs (batch mode)")
        sink_opts = SinkOptions(codec=codec, crf=crf, preset=preset, copy_audio=not no_audio)
        settings = batch.BatchSettings(config=config, sink_opts=sink_opts, overwrite=overwrite,
                                       skip_existing=skip_existing, max_frames=max_frames, plot_format=plot_format)
        sys.exit(run_batch(list(inputs), output, settings, transforms, plot_dir, suffix, out_ext, n_jobs, cluster,
                           quiet, given_settings(click.get_current_context())))
    batch_only = {"--jobs": n_jobs, "--ext": out_ext, "--skip-existing": skip_existing, "--cluster": cluster}
    if any(batch_only.values()):
        names = ", ".join(k for k, v in batch_only.items() if v)
        raise click.UsageError(f"{names}: only for a batch (several inputs, a folder, or -o FOLDER/)")
    input = inputs[0]  # not a batch: exactly one
    if transforms and os.path.isdir(transforms):
        raise click.BadParameter(f"File {transforms!r} is a directory.", param_hint="'--transforms'")
    fmt = FORMATS[out_format] if out_format else None
    sink_opts = SinkOptions(codec=codec, crf=crf, preset=preset, copy_audio=not no_audio, format=fmt,
                            live_preset=preset if "preset" in given_settings(click.get_current_context()) else "auto")
    diag_opts = SinkOptions(copy_audio=False)  # what the overlay videos are written with
    demuxer = {"y4m": "yuv4mpegpipe"}.get(input_format, input_format)
    if input == "-" and 0 in CLOSED_STD_FDS:
        _fail("stdin is closed; pipe a video into it (ffmpeg -i in.mp4 -f nut - | stabilize - -o out.mp4)", 2)
    if output == "-" and 1 in CLOSED_STD_FDS:
        _fail("stdout is closed; redirect it to a file or a pipe", 2)
    check_outputs([(f"-o {output}", output, None)]
                  + [(f"{flag} {path}", path, diag_opts) for flag, path in (("--show-tracks", show_tracks),
                                                                            ("--compare", compare)) if path],
                  sink_opts, given_settings(click.get_current_context()), quiet)
    # The view first: a port in use is refused before any diagnostic file is made.
    view = open_view(view_at, input, config) if view_at is not None else None
    target, stats_target, taps = plan_outputs(input, output, overwrite, config, stats_json, transforms, plot_dir,
                                              plot_format, show_tracks, compare)
    taps += [view] if view is not None else []
    source_opts = SourceOptions(input_format=demuxer, size=size, pix_fmt=pix_fmt, fps=fps,
                                copy_audio=not no_audio, stream=stream_index)

    from .progress import advance, bar_label

    bar = None
    name = bar_label(input)
    total = None

    def on_start(info):
        nonlocal total
        total = min(info.frame_count, max_frames) if info.frame_count and max_frames else info.frame_count or max_frames

    def start_bar(desc: str):
        # Made at the first frame, not when the input opens: a run refused before any frame
        # (a pipe for two passes, an output that cannot open) leaves no 0 % bar above its error.
        nonlocal bar
        if bar is None and not quiet:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="frame", desc=desc, file=_Stderr(), dynamic_ncols=True, mininterval=0.5)
        return bar

    def progress(n):
        nonlocal bar
        if n == 1 and two_pass and bar is not None:  # pass 1 done: its bar stays, complete, above pass 2's
            advance(bar, bar.total or bar.n)
            bar.close()
            bar = None
        if start_bar(f"{name} pass 2/2 (warp)" if two_pass else name) is not None:
            advance(bar, n)

    def analysis_progress(n):
        if start_bar(f"{name} pass 1/2 (motion)") is not None:
            advance(bar, n)

    two_pass = needs_two_passes(config) and motion_file is None

    try:
        result = stabilize_file(input, target, config, sink_opts, overwrite=overwrite,
                                progress=progress, on_start=on_start, max_frames=max_frames,
                                source_opts=source_opts, live=True if live else None, realtime=realtime,
                                taps=taps, analysis_progress=analysis_progress,
                                stall_timeout_s=stall_timeout or None, motion_file=motion_file)
        if bar is not None:
            bar.close()
        # Said even with -q: frames lost from a damaged input are not progress chatter.
        for warning in result.warnings:
            if warning != result.ended_early or result.live:  # not live: the error line below says it
                say(f"stabilize: warning: {warning}")
        if not quiet:
            for note in result.notes:
                say(f"stabilize: {note}")
    except StabError as e:
        _discard(stats_target, *taps)
        _fail(str(e), getattr(e, "exit_code", 1), bar=bar)
    except KeyboardInterrupt as e:
        _discard(stats_target, *taps)
        what = "interrupted" if getattr(e, "signame", "SIGINT") == "SIGINT" else f"stopped by {e.signame}"
        _fail(f"{what}; nothing written", 130, bar=bar)
    except MemoryError:
        _discard(stats_target, *taps)
        _fail("out of memory", bar=bar)
    except OSError as e:
        _discard(stats_target, *taps)
        # The user named the output, not the hidden file it is written to first.
        name = getattr(e, "filename", None)
        where = output if name is None or name == target.write_path else name
        _fail(f"{where}: {e.strerror or e}", bar=bar)
    except Exception as e:  # never a traceback for the user; STABCLI_DEBUG=1 shows it
        _discard(stats_target, *taps)
        if os.environ.get("STABCLI_DEBUG"):
            raise
        _fail(f"internal error (please report it): {type(e).__name__}: {e}; STABCLI_DEBUG=1 shows the traceback",
              bar=bar)
    if bar is not None:
        bar.close()
    if result.dropped_streams:
        say(f"stabilize: warning: not copied (container cannot hold them): {', '.join(result.dropped_streams)}")
    errors = list(result.tap_errors)
    if stats_target is not None:
        try:
            write_stats_json(stats_target, result.latency)
        except StabError as e:
            errors.append(str(e))
    if result.downstream_closed:
        for line in errors:
            say(f"stabilize: error: {line}")
        sys.exit(1 if errors else 0)  # the reader went away (| head, a closed player): nothing to report
    if not quiet:
        where = "stdout" if output == "-" else output
        say(f"stabilize: {summary_line(result, config.render.auto_crop)}; wrote {where}")
    if show_stats:
        for line in result.latency.lines():
            say(f"stabilize: {line}")
    if result.interrupted:
        how = "interrupted" if result.signal in (None, "SIGINT") else f"stopped by {result.signal}"
        if result.stalled:
            how += " (the output was taking no data)"
        for line in errors:
            say(f"stabilize: error: {line}")
        say(f"stabilize: {how}: {output} holds the {result.frames_out} frames done")
        sys.exit(130)
    if result.ended_early and not result.live:
        # The output is kept (complete and playable as far as the input went), but a script must not
        # take a third of a video for the whole of it.
        where = "stdout" if output == "-" else output
        errors.append(f"{result.ended_early}; {where} holds the {result.frames_out} frames done")
    if errors:
        # The video is complete and in place; a diagnostics output (or the input's end) is not.
        for line in errors:
            say(f"stabilize: error: {line}")
        sys.exit(1)


def _discard(*targets) -> None:
    """The run failed before its outputs were finished: remove their partial files."""
    for t in targets:
        if t is None:
            continue
        try:
            (getattr(t, "abort", None) or t.discard)()
        except Exception:
            pass


def run_batch(inputs, output, settings, transforms, plot_dir, suffix, out_ext, n_jobs, cluster, quiet,
              given=frozenset()) -> int:
    """Batch mode: plan, run (here or on a cluster), print the table; the exit code.

    0 all done or skipped; 1 any file failed; 2 a setting that cannot work; 130 interrupted.
    """
    import time

    from . import batch
    from .errors import SettingError

    try:
        jobs = batch.plan_jobs(inputs, output, suffix, out_ext, transforms, plot_dir)
    except SettingError as e:
        _fail(str(e), 2)
    except StabError as e:
        _fail(str(e))
    # One try per container the batch writes (the inputs' own extensions, or --ext).
    by_ext = {os.path.splitext(j.output)[1].lower(): j.output for j in jobs}
    check_outputs([(f"--ext {out_ext}" if out_ext else f"{path}", path, None) for path in by_ext.values()],
                  settings.sink_opts, given, quiet)
    try:
        for folder in filter(None, (output, transforms, plot_dir)):
            os.makedirs(folder, exist_ok=True)
    except StabError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"{e.filename or output}: {e.strerror or e}")
    display = None if quiet else batch.BatchDisplay(jobs, file=_Stderr())
    t0 = time.perf_counter()
    try:
        if cluster:
            results, interrupted = batch.run_on_cluster(jobs, settings, cluster, observer=display)
        else:
            results, interrupted = batch.run_local(jobs, settings, n_jobs, observer=display)
    except StabError as e:
        _fail(str(e), bar=display.overall if display else None)
    finally:
        if display is not None:
            display.close()
    seconds = time.perf_counter() - t0
    for r in results:
        for warning in r.warnings:
            say(f"stabilize: warning: {warning}")
    if quiet:
        # Failures are not progress chatter: named even with -q.
        for r in results:
            if r.status == "failed":
                say(f"stabilize: error: {r.message}")
    else:
        for line in batch.summary_table(results):
            say(line)
        say(f"stabilize: {batch.totals_line(results, seconds)}; wrote {output}")
    if interrupted:
        return 130
    return 1 if any(r.status == "failed" for r in results) else 0


if __name__ == "__main__":  # pragma: no cover
    main()
