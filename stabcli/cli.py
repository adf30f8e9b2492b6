"""Command line: options -> config -> library call; errors -> one line + exit code.

Exit codes: 0 done; 1 runtime error (one line on stderr); 2 usage error;
130 interrupted (the output still holds every frame written so far).
"""

from __future__ import annotations

import os
import sys

import click

from . import __version__
from .config import Border, FeatureConfig, MotionConfig, MotionModel, RenderConfig, SmoothingConfig, StabilizerConfig
from .errors import StabError
from .io.sinks import FORMATS, SinkOptions, check_codec
from .io.sources import RAW_PIX_FMTS, SourceOptions
from .smoothing import REGISTRY, is_offline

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
        bar.close()
    line = " ".join(str(message).split())
    click.echo(f"stabilize: error: {line}", err=True)
    sys.exit(code)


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
                 analysis_width: int, max_zoom: float | None = None) -> StabilizerConfig:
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
        features=FeatureConfig(analysis_width=analysis_width),
        motion=MotionConfig(model=MotionModel(motion)),
        smoothing=SmoothingConfig(method=smoother, time_constant_s=smoothing, lag_frames=lag),
        render=RenderConfig(crop_percent=percent, border=Border(border), max_zoom=max_zoom, auto_crop=auto),
    )


def summary_line(result, auto_crop: bool = False) -> str:
    st = result.stats
    parts = [f"{result.frames_out} frames in {result.seconds:.1f} s ({result.fps:.1f} fps)",
             f"correction mean {st.corr_mean_px:.1f} px, max {st.corr_max_px:.1f} px"]
    if auto_crop:
        parts.append(f"automatic crop {100 * (1 - 1 / result.zoom):.1f} % (zoom {result.zoom:.3f})")
    if st.fallback_frames:
        reasons = ", ".join(f"{k}: {v}" for k, v in st.fallbacks.most_common(3))
        parts.append(f"{st.fallback_frames} frames fell back ({reasons})")
    else:
        parts.append("no fallbacks")
    if st.limited:
        parts.append(f"{st.limited} frames held by the crop budget")
    if result.decode_errors:
        parts.append(f"{result.decode_errors} damaged packets skipped")
    if result.dropped:
        parts.append(f"{result.dropped} stale live frames skipped")
    return "; ".join(parts)


def build_taps(input, output, overwrite, config, transforms, plot_dir, plot_format, show_tracks, compare) -> list:
    """The diagnostics asked for, as taps; their files obey the same rules as -o."""
    from .run import check_paths

    extra = [p for p in (transforms, show_tracks, compare) if p]
    if len(set(map(os.path.abspath, extra + [output]))) != len(extra) + 1:
        raise click.UsageError("-o, --transforms, --show-tracks and --compare need different files")
    taps: list = []
    if not extra and not plot_dir:
        return taps
    from .diagnostics import CompareTap, PlotTap, TraceWriter, TrackOverlayTap
    from .diagnostics.dump import trace_format

    try:
        for path in extra:
            check_paths(input, path, overwrite)
        writer = None
        if transforms:
            try:
                trace_format(transforms)
            except StabError as e:
                raise click.BadParameter(str(e), param_hint="--transforms") from None
            writer = TraceWriter(transforms)
            taps.append(writer)
        if plot_dir:
            os.makedirs(plot_dir, exist_ok=True)
            title = "camera" if input.isdigit() else os.path.basename(input)
            taps.append(PlotTap(plot_dir, title=title, ext=plot_format,
                                crop_percent=config.render.crop_percent, dump=writer))
        if show_tracks:
            taps.append(TrackOverlayTap(show_tracks))
        if compare:
            taps.append(CompareTap(compare))
    except (StabError, OSError) as e:
        _fail(str(e))
    return taps


def open_view(address: str, input: str, config) -> object:
    """The live view's tap, listening already (a port in use is a usage error); its URL on stderr."""
    from .view import ViewTap

    try:
        view = ViewTap(address, crop_percent=config.render.crop_percent,
                       title="camera " + input if input.isdigit() else os.path.basename(input))
    except StabError as e:
        raise click.BadParameter(str(e), param_hint="--view") from None
    click.echo(f"view: {view.url}", err=True)  # even with -q: the page cannot be found without it
    return view


@click.command(epilog=EPILOG, context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("inputs", nargs=-1, required=True, metavar="INPUT...")
@click.option("-o", "--output", required=True, metavar="OUT",
              help="Output: a file (.mp4, .mkv, .mov, ...), - for stdout, or an URL (udp://, srt://, rtmp://); "
                   "a folder (existing, or ending in /) for a batch.")
@click.option("--format", "out_format", type=click.Choice(sorted(FORMATS)), default=None,
              help="Container for - and URLs [default: nut for -, mpegts for udp/srt/tcp].")
@click.option("--input-format", type=click.Choice(["rawvideo", "nut", "y4m", "matroska", "mpegts"]), default=None,
              help="Force the input container (needed for raw frames on stdin).")
@click.option("--size", callback=parse_size, metavar="WxH", help="Raw input size, or the size to ask a camera for.")
@click.option("--pix-fmt", type=click.Choice(RAW_PIX_FMTS), default=None, help="Raw input pixel format.")
@click.option("--fps", type=click.FloatRange(min=0.1, max=1000), default=None, help="Raw input rate, or a camera request.")
@click.option("--live", is_flag=True, help="Treat the input as live: zero look-ahead, low-latency encoding, stale frames dropped (on by default for cameras and network URLs; a stdin pipe is paced by its writer).")
@click.option("--realtime", is_flag=True, help="Read a file at its own frame rate, to rehearse a live feed (implies --live).")
@click.option("--stats", "show_stats", is_flag=True, help="Print achieved fps and per-frame latency percentiles at the end.")
@click.option("--stats-json", type=click.Path(dir_okay=False, writable=True), default=None, metavar="FILE",
              help="Write the --stats figures as JSON.")
@click.option("-y", "--overwrite", is_flag=True, help="Replace an existing output file.")
@click.option("--smoother", type=click.Choice(sorted(REGISTRY)), default="kalman", show_default=True,
              help="Camera-path smoother: kalman (causal, live), lag (Kalman + RTS, --lag frames ahead), gaussian (--lag frames ahead), l1 (offline optimal path, two passes over a file), tripod (lock the view), none (baseline).")
@click.option("--smoothing", "smoothing_s", type=click.FloatRange(min=0.01, max=30), default=SmoothingConfig.time_constant_s, show_default=True,
              metavar="SECONDS", help="Smoothing time constant of the kalman smoother (lag uses half its look-ahead).")
@click.option("--lag", type=click.IntRange(min=1, max=300), default=SmoothingConfig.lag_frames, show_default=True, metavar="FRAMES",
              help="Look-ahead of the lag and gaussian smoothers; lag smooths with a time constant of half of it.")
@click.option("--motion", type=click.Choice([m.value for m in MotionModel]), default="similarity", show_default=True,
              help="Motion model fitted between frames.")
@click.option("--crop", callback=parse_crop, default=None, metavar="PERCENT|auto",
              help=f"Share of the picture cut off and zoomed back so no border shows; 0 keeps the full frame. auto (files only, two passes): the smallest crop that holds 99 % of the frames' corrections (the rest eased off, no border), at most --max-zoom or {RenderConfig.crop_percent:g} %.  [default: {RenderConfig.crop_percent:g}; auto for l1]")
@click.option("--max-zoom", type=click.FloatRange(min=1.0, max=4.0), default=None, metavar="FACTOR",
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
              help="Write the per-frame motion trace (.csv or .json; columns in the README); "
                   "in batch mode a folder, one DIR/NAME.csv per file.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), default=None, metavar="DIR",
              help="Draw motion, path, gain and feature plots into DIR at the end of the run; "
                   "in batch mode DIR/NAME/ per file.")
@click.option("--plot-format", type=click.Choice(["png", "svg", "pdf"]), default="png", show_default=True,
              help="File type of the --plot figures.")
@click.option("--show-tracks", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Also write the source video with the tracked features and their trails drawn.")
@click.option("--compare", type=click.Path(dir_okay=False), default=None, metavar="FILE",
              help="Also write original and stabilized side by side (stacked for portrait).")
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
def main(inputs, output, out_format, input_format, size, pix_fmt, fps, live, realtime, show_stats, stats_json,
         overwrite, smoother, smoothing_s, lag, motion, crop, max_zoom, border, analysis_width,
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
    config = build_config(smoother, smoothing_s, lag, motion, crop, border, analysis_width, max_zoom)
    from .twopass import needs_two_passes

    if show_tracks and needs_two_passes(config):
        raise click.UsageError("--show-tracks draws what a one-pass run tracks; not available with l1 or --crop auto")
    from . import batch

    if batch.is_batch(list(inputs), output):
        batch_opts = {"--format": out_format, "--input-format": input_format, "--size": size, "--pix-fmt": pix_fmt,
                      "--fps": fps, "--live": live, "--realtime": realtime, "--stats": show_stats,
                      "--stats-json": stats_json, "--show-tracks": show_tracks, "--compare": compare,
                      "--view": view_at}
        refused = [name for name, value in batch_opts.items() if value]
        if refused:
            raise click.UsageError(f"{', '.join(refused)}: not available with several inputs (batch mode)")
        sink_opts = SinkOptions(codec=codec, crf=crf, preset=preset, copy_audio=not no_audio)
        settings = batch.BatchSettings(config=config, sink_opts=sink_opts, overwrite=overwrite,
                                       skip_existing=skip_existing, max_frames=max_frames, plot_format=plot_format)
        sys.exit(run_batch(list(inputs), output, settings, transforms, plot_dir, suffix, out_ext, n_jobs, cluster,
                           quiet))
    batch_only = {"--jobs": n_jobs, "--ext": out_ext, "--skip-existing": skip_existing, "--cluster": cluster}
    if any(batch_only.values()):
        names = ", ".join(k for k, v in batch_only.items() if v)
        raise click.UsageError(f"{names}: only for a batch (several inputs, a folder, or -o FOLDER/)")
    input = inputs[0]  # not a batch: exactly one
    if transforms and os.path.isdir(transforms):
        raise click.BadParameter(f"File {transforms!r} is a directory.", param_hint="'--transforms'")
    fmt = FORMATS[out_format] if out_format else None
    sink_opts = SinkOptions(codec=codec, crf=crf, preset=preset, copy_audio=not no_audio, format=fmt)
    demuxer = {"y4m": "yuv4mpegpipe"}.get(input_format, input_format)
    # The view first: a port in use is refused before any diagnostic file is made.
    view = open_view(view_at, input, config) if view_at is not None else None
    taps = build_taps(input, output, overwrite, config, transforms, plot_dir, plot_format, show_tracks, compare)
    taps += [view] if view is not None else []
    source_opts = SourceOptions(input_format=demuxer, size=size, pix_fmt=pix_fmt, fps=fps,
                                copy_audio=not no_audio)

    bar = None
    name = os.path.basename(str(input))[:30]

    def on_start(info):
        nonlocal bar
        if quiet:
            return
        from tqdm import tqdm

        total = min(info.frame_count, max_frames) if info.frame_count and max_frames else info.frame_count or max_frames
        bar = tqdm(total=total, unit="frame", desc=name,
                   file=sys.stderr, dynamic_ncols=True, mininterval=0.5)

    def progress(n):
        if bar is not None:
            if n == 1 and two_pass:  # the second pass of an offline mode starts over
                bar.reset()
                bar.set_description(f"{name} pass 2/2 (warp)")
            bar.update(n - bar.n)

    def analysis_progress(n):
        if bar is not None:
            if n == 1:
                bar.set_description(f"{name} pass 1/2 (motion)")
            bar.update(n - bar.n)

    two_pass = needs_two_passes(config)

    try:
        result = stabilize_file(input, output, config, sink_opts, overwrite=overwrite,
                                progress=progress, on_start=on_start, max_frames=max_frames,
                                source_opts=source_opts, live=True if live else None, realtime=realtime,
                                taps=taps, analysis_progress=analysis_progress)
        if bar is not None:
            bar.close()
        # Said even with -q: frames lost from a damaged input are not progress chatter.
        for warning in result.warnings:
            click.echo(f"stabilize: warning: {warning}", err=True)
    except StabError as e:
        _fail(str(e), bar=bar)
    except KeyboardInterrupt:
        _fail("interrupted", 130, bar=bar)
    except MemoryError:
        _fail("out of memory", bar=bar)
    except OSError as e:
        from .io.sinks import partial_path

        # The user named the output, not the hidden file it is written to first.
        name = getattr(e, "filename", None)
        where = output if name is None or name == partial_path(output) else name
        _fail(f"{where}: {e.strerror or e}", bar=bar)
    except Exception as e:  # never a traceback for the user; STABCLI_DEBUG=1 shows it
        if os.environ.get("STABCLI_DEBUG"):
            raise
        _fail(f"internal error (please report it): {type(e).__name__}: {e}; STABCLI_DEBUG=1 shows the traceback",
              bar=bar)
    if bar is not None:
        bar.close()
    if result.dropped_streams:
        click.echo(f"stabilize: warning: not copied (container cannot hold them): {', '.join(result.dropped_streams)}", err=True)
    if result.downstream_closed:
        sys.exit(0)  # the reader went away (| head, a closed player): nothing to report
    if not quiet:
        where = "stdout" if output == "-" else output
        click.echo(f"stabilize: {summary_line(result, config.render.auto_crop)}; wrote {where}", err=True)
    if show_stats:
        for line in result.latency.lines():
            click.echo(f"stabilize: {line}", err=True)
    if stats_json:
        import json

        with open(stats_json, "w") as f:
            json.dump(result.latency.as_dict(), f, indent=2)
    if result.interrupted:
        click.echo(f"stabilize: interrupted: {output} holds the {result.frames_out} frames done", err=True)
        sys.exit(130)


def run_batch(inputs, output, settings, transforms, plot_dir, suffix, out_ext, n_jobs, cluster, quiet) -> int:
    """Batch mode: plan, run (here or on a cluster), print the table; the exit code.

    0 all done or skipped; 1 any file failed; 130 interrupted.
    """
    import time

    from . import batch

    try:
        jobs = batch.plan_jobs(inputs, output, suffix, out_ext, transforms, plot_dir)
        for folder in filter(None, (output, transforms, plot_dir)):
            os.makedirs(folder, exist_ok=True)
    except StabError as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"{e.filename or output}: {e.strerror or e}")
    display = None if quiet else batch.BatchDisplay(jobs)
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
            click.echo(f"stabilize: warning: {warning}", err=True)
    if quiet:
        # Failures are not progress chatter: named even with -q.
        for r in results:
            if r.status == "failed":
                click.echo(f"stabilize: error: {r.message}", err=True)
    else:
        for line in batch.summary_table(results):
            click.echo(line, err=True)
        click.echo(f"stabilize: {batch.totals_line(results, seconds)}; wrote {output}", err=True)
    if interrupted:
        return 130
    return 1 if any(r.status == "failed" for r in results) else 0


if __name__ == "__main__":  # pragma: no cover
    main()
