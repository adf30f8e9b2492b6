"""``stabilize``: options -> config -> :func:`stabcli.job.stabilize_file`; errors -> one line + exit code.

Exit codes: 0 done; 1 runtime error (one line on stderr); 2 usage error;
130 interrupted (the output still holds every frame written so far).
"""

from __future__ import annotations

import os
import sys

import click

from .. import __version__
from ..config import Border, FeatureConfig, MotionModel, RenderConfig, SmoothingConfig
from ..entry import CLOSED_STD_FDS, say
from ..errors import StabError
from ..io.sinks import FORMATS, SinkOptions, check_codec
from ..io.sources import RAW_PIX_FMTS, SourceOptions
from ..io.writer import STALL_TIMEOUT_S
from ..settings import OptionError, build_config
from ..smoothing import REGISTRY
from .batch import run_batch
from .common import (
    FiniteFloatRange,
    StabCommand,
    _discard,
    _fail,
    _Stderr,
    given_settings,
    parse_crop,
    parse_ignore,
    parse_size,
)
from .display import summary_line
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
              metavar="FRAMES", help="Frames the planner smoother waits for before showing one (0-5; 0 is live).")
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
    from ..job import stabilize_file  # keeps --help fast

    if codec is not None:
        try:
            check_codec(codec)
        except StabError as e:
            raise click.BadParameter(str(e), param_hint="--codec") from None
    if input_format == "rawvideo" and not (size and pix_fmt and fps):
        raise click.UsageError("--input-format rawvideo needs --size WxH, --pix-fmt and --fps")
    if delay and smoother != "planner":
        raise click.BadParameter(f"only the planner smoother takes a delay, not {smoother}", param_hint="--delay")
    try:
        config = build_config(smoother, smoothing_s, lag, motion, crop, border, analysis_width, max_zoom, delay,
                              ignore)
    except OptionError as e:
        raise click.BadParameter(str(e), param_hint=e.option) from None
    except ValueError as e:  # the config's own checks (every stage validates itself)
        raise click.UsageError(str(e)) from None
    from ..modes import live_refusal, needs_two_passes

    why = live_refusal(config, fps or 30.0) if (live or realtime) else None
    if why:
        raise click.UsageError(f"--live/--realtime: {why}")

    if show_tracks and (needs_two_passes(config) or motion_file):
        raise click.UsageError("--show-tracks draws what a one-pass run tracks; not available with l1, --crop auto "
                               "or --motion-file")
    if motion_file and (live or realtime):
        raise click.UsageError("--motion-file plans the whole clip ahead; not available with --live/--realtime")
    from click.core import ParameterSource

    from .. import batch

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

    from .display import advance, bar_label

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
