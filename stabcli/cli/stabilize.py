"""``stabilize``: options -> config -> :func:`stabcli.job.stabilize_file`; errors -> one line + exit code.

Exit codes: 0 done; 1 runtime error (one line on stderr); 2 usage error;
130 interrupted (the output still holds every frame written so far).
"""

from __future__ import annotations

import os
import sys
from types import SimpleNamespace

import click

from .. import __version__
from ..config import Border, FeatureConfig, MotionModel, RenderConfig, SmoothingConfig
from ..entry import CLOSED_STD_FDS, say
from ..errors import StabError, failure_line, is_internal
from ..io.sinks import FORMATS, SinkOptions, check_codec
from ..io.sources import RAW_PIX_FMTS, SourceOptions
from ..io.target import is_terminal_output
from ..settings import OptionError, build_config
from ..smoothing import REGISTRY
from .batch import run_batch
from .common import (
    FiniteFloatRange,
    QuietStderr,
    StabCommand,
    discard_all,
    fail,
    given_settings,
    parse_crop,
    parse_ignore,
    parse_size,
    stall_timeout_option,
)
from .display import RunProgress, bar_label, summary_line
from .outputs import check_outputs, open_view, plan_outputs, write_stats_json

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


def smoother_help() -> str:
    """``--smoother``'s help: the registry's own descriptions, so a new smoother documents itself."""
    return "Camera-path smoother. " + "; ".join(f"{name}: {desc}" for name, (_, desc) in sorted(REGISTRY.items())) + "."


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
              help="Write the --stats figures as JSON (- for stdout).")
@stall_timeout_option("Give up on a pipe, device or network output whose reader takes no data for this long (0: wait for ever).")
@click.option("-y", "--overwrite", is_flag=True, help="Replace an existing output file.")
@click.option("--smoother", type=click.Choice(sorted(REGISTRY)), default=SmoothingConfig.method, show_default=True,
              help=smoother_help())
@click.option("--smoothing", "smoothing_s", type=FiniteFloatRange(min=0.01, max=30), default=SmoothingConfig.time_constant_s, show_default=True,
              metavar="SECONDS", help="Smoothing time constant of the live smoothers (planner-hp plans with a Gaussian of half of it, "
                   "at most 24 frames: 1.6 s at 30 fps; lag uses half its look-ahead).")
@click.option("--lag", type=click.IntRange(min=1, max=300), default=SmoothingConfig.lag_frames, show_default=True, metavar="FRAMES",
              help="Look-ahead of the lag and gaussian smoothers; lag smooths with a time constant of half of it.")
@click.option("--delay", type=click.IntRange(min=0, max=5), default=SmoothingConfig.delay_frames, show_default=True,
              metavar="FRAMES", help="Frames the kalman, planner or planner-hp smoother waits for before showing one (0-5; 0 is live).")
@click.option("--ignore", multiple=True, callback=parse_ignore, metavar="X,Y,W,H",
              help="Leave this rectangle (pixels of the input) out of the motion fit: an overlay, logo or "
                   "hood fixed to the camera. Repeatable.")
@click.option("--auto-ignore/--no-auto-ignore", default=True, show_default=True,
              help="Find such parts by themselves (points that stay put while the rest of the picture shakes) "
                   "and leave them out of the fit.")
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
def main(**options):
    """Stabilize a shaky video frame by frame (no look-ahead by default).

    INPUT is a video file, - for stdin, a camera (0, /dev/video0) or an URL
    FFmpeg opens. The result has the same size, frame count and timing,
    with audio copied.

    Several files, a folder or a pattern (*.mp4) with -o FOLDER/ is a batch:
    each INPUT gives FOLDER/NAME_stab.EXT, --jobs files at a time.
    """
    o = SimpleNamespace(**options)
    given = given_settings(click.get_current_context())
    config = _config(o)
    from .. import batch

    if batch.is_batch(list(o.inputs), o.output):
        sys.exit(_run_batch(o, config, given))
    batch_only = {"--jobs": o.n_jobs, "--ext": o.out_ext, "--skip-existing": o.skip_existing,
                  "--cluster": o.cluster is not None}  # --cluster '' too: given, it is not ignored
    if any(batch_only.values()):
        names = ", ".join(k for k, v in batch_only.items() if v)
        raise click.UsageError(f"{names}: only for a batch (several inputs, a folder, or -o FOLDER/)")
    _run_one(o, config, given)


def _config(o):
    """The run's config, every setting that cannot work refused first (exit 2, one line)."""
    from click.core import ParameterSource

    from ..modes import live_refusal, needs_two_passes

    if o.codec is not None:
        try:
            check_codec(o.codec)
        except StabError as e:
            raise click.BadParameter(str(e), param_hint="--codec") from None
    if o.input_format == "rawvideo" and not (o.size and o.pix_fmt and o.fps):
        raise click.UsageError("--input-format rawvideo needs --size WxH, --pix-fmt and --fps")
    try:
        config = build_config(o.smoother, o.smoothing_s, o.lag, o.motion, o.crop, o.border, o.analysis_width,
                              o.max_zoom, o.delay, o.ignore, o.auto_ignore)
    except OptionError as e:
        raise click.BadParameter(str(e), param_hint=e.option) from None
    except ValueError as e:  # the config's own checks (every stage validates itself)
        raise click.UsageError(str(e)) from None
    why = live_refusal(config, o.fps or 30.0) if (o.live or o.realtime) else None
    if why:
        raise click.UsageError(f"--live/--realtime: {why}")
    if o.show_tracks and (needs_two_passes(config) or o.motion_file):
        raise click.UsageError("--show-tracks draws what a one-pass run tracks; not available with l1, --crop auto "
                               "or --motion-file")
    if o.motion_file and (o.live or o.realtime):
        raise click.UsageError("--motion-file plans the whole clip ahead; not available with --live/--realtime")
    if o.plot_format and not o.plot_dir and \
            click.get_current_context().get_parameter_source("plot_format") != ParameterSource.DEFAULT:
        raise click.UsageError(f"--plot-format {o.plot_format}: figures are drawn only with --plot DIR; add it, "
                               f"or leave --plot-format out")
    if o.out_format and len(o.inputs) == 1:
        _check_format_against_the_name(o.out_format, o.output)
    if o.transforms == "-" and o.output == "-":
        raise click.UsageError("--transforms - and -o -: the video and the trace cannot share stdout; "
                               "give one of them a file")
    return config


def _refuse_local_protocols(output: str, o) -> None:
    """``file:``, ``crypto+file://``, ``tee://``, ... as an output: FFmpeg would write a local file past every
    file rule (the input, -y, a partial file). Refused first, exit 2, before an URL's container is asked for."""
    from ..io.target import check_output_name

    for role, path in (("-o", output), ("--stats-json", o.stats_json), ("--transforms", o.transforms),
                       ("--show-tracks", o.show_tracks), ("--compare", o.compare), ("--plot", o.plot_dir)):
        if path:
            try:
                check_output_name(path, role)
            except StabError as e:
                fail(str(e), 2)


#: Muxers FFmpeg names from an extension that write the container a --format asks for (or its subset).
SAME_CONTAINER = {"mp4": {"mp4", "mov", "ipod", "3gp", "3g2", "psp", "ismv"}, "matroska": {"matroska", "webm"}}


def _check_format_against_the_name(out_format: str, output: str) -> None:
    """--format is for stdout, URLs, FIFOs and devices; on a file it must be what the name says (raw
    pictures in ``out.mp4`` would be a file nothing can open)."""
    from ..io.encoding import guess_muxer
    from ..io.target import is_url, written_in_place

    if output == "-" or is_url(output) or written_in_place(output):
        return
    named = guess_muxer(output)
    if named is not None and named not in SAME_CONTAINER.get(FORMATS[out_format], {FORMATS[out_format]}):
        raise click.UsageError(f"--format {out_format}: the name {output} says {named}; drop --format, or give "
                               f"the file the format's extension")


def _run_batch(o, config, given) -> int:
    from .. import batch

    if o.transforms == "-":
        raise click.UsageError("--transforms -: a batch writes one trace per file; give a folder")
    cluster = o.cluster
    if cluster is not None:  # '' included: refused, not taken for "run here"
        try:
            cluster = batch.check_address(cluster)
        except ValueError as e:
            fail(f"--cluster {o.cluster!r}: {e}", 2)
    batch_opts = {"--format": o.out_format, "--input-format": o.input_format, "--size": o.size,
                  "--pix-fmt": o.pix_fmt, "--fps": o.fps, "--live": o.live, "--realtime": o.realtime,
                  "--stats": o.show_stats, "--stats-json": o.stats_json, "--show-tracks": o.show_tracks,
                  "--compare": o.compare, "--motion-file": o.motion_file, "--stream": o.stream_index is not None,
                  "--view": o.view_at}
    refused = [name for name, value in batch_opts.items() if value]
    if refused:
        raise click.UsageError(f"{', '.join(refused)}: not available with several inputs (batch mode)")
    sink_opts = SinkOptions(codec=o.codec, crf=o.crf, preset=o.preset, copy_audio=not o.no_audio)
    settings = batch.BatchSettings(config=config, sink_opts=sink_opts, overwrite=o.overwrite,
                                   skip_existing=o.skip_existing, max_frames=o.max_frames, plot_format=o.plot_format,
                                   stall_timeout_s=o.stall_timeout or None)
    return run_batch(list(o.inputs), o.output, settings, o.transforms, o.plot_dir, o.suffix, o.out_ext, o.n_jobs,
                     cluster, o.quiet, given)


def _run_one(o, config, given) -> None:
    """One input: check and plan every output, run, report; exits non-zero when something was not done."""
    from ..job import stabilize_file  # keeps --help fast
    from ..modes import needs_two_passes

    input, output = o.inputs[0], o.output  # not a batch: exactly one
    if o.transforms and os.path.isdir(o.transforms):
        raise click.BadParameter(f"File {o.transforms!r} is a directory.", param_hint="'--transforms'")
    fmt = FORMATS[o.out_format] if o.out_format else None
    sink_opts = SinkOptions(codec=o.codec, crf=o.crf, preset=o.preset, copy_audio=not o.no_audio, format=fmt,
                            live_preset=o.preset if "preset" in given else "auto")
    diag_opts = SinkOptions(copy_audio=False)  # what the overlay videos are written with
    demuxer = {"y4m": "yuv4mpegpipe"}.get(o.input_format, o.input_format)
    _refuse_local_protocols(output, o)
    if input == "-" and 0 in CLOSED_STD_FDS:
        fail("stdin is closed; pipe a video into it (ffmpeg -i in.mp4 -f nut - | stabilize - -o out.mp4)", 2)
    on_stdout = [flag for flag, path in (("-o", output), ("--stats-json", o.stats_json), ("--transforms", o.transforms))
                 if path == "-"]
    if on_stdout and 1 in CLOSED_STD_FDS:
        fail(f"{on_stdout[0]} -: stdout is closed; redirect it to a file or a pipe", 2)
    if is_terminal_output(output):
        fail(f"{'stdout' if output == '-' else output} is a terminal, not a place for video; redirect it "
             f"(-o - > out.nut, or | ffplay -) or give a file", 2)
    check_outputs([(f"-o {output}", output, None)]
                  + [(f"{flag} {path}", path, diag_opts) for flag, path in (("--show-tracks", o.show_tracks),
                                                                            ("--compare", o.compare)) if path],
                  sink_opts, given, o.quiet)
    # The view first: a port in use is refused before any diagnostic file is made.
    view = open_view(o.view_at, input, config) if o.view_at is not None else None
    target, stats_target, taps = plan_outputs(input, output, o.overwrite, config, o.stats_json, o.transforms,
                                              o.plot_dir, o.plot_format, o.show_tracks, o.compare, o.motion_file,
                                              stall_timeout_s=o.stall_timeout or None)
    taps += [view] if view is not None else []
    source_opts = SourceOptions(input_format=demuxer, size=o.size, pix_fmt=o.pix_fmt, fps=o.fps,
                                copy_audio=not o.no_audio, stream=o.stream_index)
    bars = RunProgress(bar_label(input), o.quiet, needs_two_passes(config) and o.motion_file is None, QuietStderr())
    try:
        result = stabilize_file(input, target, config, sink_opts, overwrite=o.overwrite, progress=bars.written,
                                on_start=lambda info: bars.on_start(info, o.max_frames), max_frames=o.max_frames,
                                source_opts=source_opts, live=True if o.live else None, realtime=o.realtime,
                                taps=taps, analysis_progress=bars.analysed,
                                stall_timeout_s=o.stall_timeout or None, motion_file=o.motion_file)
    except BaseException as e:
        discard_all(stats_target, *taps)
        bars.end_line()
        _fail_run(e, output, target, bars.bar)
    bars.close()
    _report(o, result, config, stats_target)


def _fail_run(e: BaseException, output: str, target, bar) -> None:
    """The one line (and exit code) for a run that failed before its video was complete."""
    if not isinstance(e, Exception | KeyboardInterrupt) or (is_internal(e) and os.environ.get("STABCLI_DEBUG")):
        raise e  # SystemExit; or the traceback asked for
    line, code = failure_line(e, output, target.write_path)
    if isinstance(e, KeyboardInterrupt):
        line += "; nothing written"
    elif is_internal(e):
        line += "; STABCLI_DEBUG=1 shows the traceback"
    fail(line, code, bar=bar)


def _report(o, result, config, stats_target) -> None:
    """Warnings, the summary, --stats and --stats-json; the exit code when not everything was done."""
    output = o.output
    # Said even with -q: frames lost from a damaged input are not progress chatter.
    for warning in result.warnings:
        if warning != result.ended_early or result.live:  # not live: the error line below says it
            say(f"stabilize: warning: {warning}")
    if not o.quiet:
        for note in result.notes:
            say(f"stabilize: {note}")
    if result.dropped_streams:
        say(f"stabilize: warning: not copied (container cannot hold them): {', '.join(result.dropped_streams)}")
    errors = list(result.tap_errors)
    if stats_target is not None:
        try:
            write_stats_json(stats_target, result, config)
        except StabError as e:
            errors.append(str(e))
    if result.downstream_closed:
        for line in errors:
            say(f"stabilize: error: {line}")
        sys.exit(1 if errors else 0)  # the reader went away (| head, a closed player): nothing to report
    where = "stdout" if output == "-" else output
    if not o.quiet:
        say(f"stabilize: {summary_line(result, config.render.auto_crop)}; wrote {where}")
    if o.show_stats:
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
        errors.append(f"{result.ended_early}; {where} holds the {result.frames_out} frames done")
    if errors:
        # The video is complete and in place; a diagnostics output (or the input's end) is not.
        for line in errors:
            say(f"stabilize: error: {line}")
        sys.exit(1)
