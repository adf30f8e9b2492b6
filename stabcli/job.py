"""One input to one output: open, choose the passes, run the frame loop, put the result in place.

The library call behind the CLI and the batch runner (:func:`stabilize_file`).
The frame loop itself is :mod:`stabcli.stream`; the passes of the offline
modes are :mod:`stabcli.offline`.

Output safety: every file is a :class:`~stabcli.io.target.Target` (one rule
for the video and every diagnostics file: never the input, never an existing
file without ``-y``, a hidden partial file unique to the run, put in place
when complete). On success, and on an interrupt (Ctrl-C or any catchable stop
signal, end of input), the container is finalised and put in place, so the
target is always either absent, the previous file, or a complete playable
video. On a real failure (encoder error, disk full) the partial file is
removed and the target is left as it was. Diagnostics are finished only after
the video is in place: a failing one is reported, never costs the video.
Stdout, devices and network outputs are written directly; a reader that goes
away (closed pipe) ends the run quietly, one that stops reading ends it after
``stall_timeout_s``.

A damaged or truncated input is stabilized as far as it decodes; what was
lost (frames the container declares but that never decoded, pictures whose
size changed mid-stream) is said in ``RunResult.warnings``.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

from . import motionfile
from .config import StabilizerConfig
from .diagnostics.taps import TapSet
from .errors import SettingError, StabError
from .io.damage import input_warnings
from .io.reader import ThreadedReader
from .io.encoding import check_frame_rate, resolve_codec
from .io.sinks import SinkOptions, live_preset, open_sink
from .io.sources import SourceOptions, open_source
from .io.pipe import hurry_pipes
from .io.target import Target, plan_targets
from .io.writer import STALL_TIMEOUT_S, OutputStalled, ThreadedWriter
from .memory import check_look_ahead
from .modes import live_refusal, needs_two_passes
from .offline import PlannedStabilizer, first_pass
from .pipeline import Stabilizer
from .result import RunResult
from .signals import Stopped, deferred_signals, signal_number, stop_on_signals
from .stream import DownstreamClosed, run_stream, writing
from .trace import FrameRecord


def _set_signal(sig_name: str, handler):
    """Install ``handler`` for ``signal.<sig_name>``; the previous handler, or None where that cannot be done.

    Signals can only be set from the main thread, and SIGXFSZ does not exist on Windows.
    """
    sig = getattr(signal, sig_name, None)
    if sig is None:
        return None
    try:
        return signal.signal(sig, handler)
    except ValueError:  # not the main thread: the caller handles signals
        return None


def stabilize_file(input_spec: str, output: str | Target, config: StabilizerConfig | None = None,
                   sink_opts: SinkOptions | None = None, overwrite: bool = False,
                   on_frame: Callable[[FrameRecord], None] | None = None,
                   progress: Callable[[int], None] | None = None,
                   on_start: Callable[[object], None] | None = None,
                   max_frames: int | None = None, taps: list | None = None,
                   source_opts: SourceOptions | None = None, live: bool | None = None,
                   realtime: bool = False, analysis_progress: Callable[[int], None] | None = None,
                   planar: bool | None = None, stall_timeout_s: float | None = STALL_TIMEOUT_S,
                   should_stop: Callable[[], bool] | None = None, motion_file: str | None = None) -> RunResult:
    """Stabilize ``input_spec`` into ``output``.

    Parameters
    ----------
    input_spec : a file, ``-`` (stdin), a camera (``0``, ``/dev/video0``) or an URL.
    output : a file, ``-`` (stdout) or an URL; or a :class:`~stabcli.io.target.Target`
        already checked with the run's other outputs (:func:`~stabcli.io.target.plan_targets`).
    live : zero look-ahead, low-latency encoding, stale frames dropped; ``None``
        decides from the input (cameras and streaming URLs are live; stdin and http are not).
    realtime : pace a file at its own frame rate (rehearse a live feed); implies live.
    progress : called with the number of frames written after each one.
    on_start : called with the source's :class:`~stabcli.io.StreamInfo` once open.
    max_frames : stop after that many input frames (a preview).
    taps : objects with ``start(info)``, ``frame(record, source, output)`` and
        ``close()`` (dumps, plots, overlay videos, the live view); each sees every
        output frame. A tap that fails is dropped and named in ``RunResult.tap_errors``;
        the video goes on. A tap with ``watch(latency=, reader=)`` is also handed the
        run's :class:`~stabcli.latency.LatencyStats` and reader (its drop count).
    analysis_progress : called with the number of frames analysed by the first
        pass of an offline mode (``l1``, ``--crop auto``: see :mod:`stabcli.offline`).
    planar : warp the YUV 4:2:0 planes as decoded, with no conversion to BGR and
        back (:mod:`stabcli.picture`); ``None`` does so whenever the input and
        the encoder are both 4:2:0 (taps that draw get BGR copies).
    stall_timeout_s : seconds the output may take no data (a reader that stopped
        reading) before the run gives up on it; None waits for ever.
    should_stop : polled once per frame; once it says yes the run stops as on
        Ctrl-C (output finalised and kept).
    motion_file : a file of :func:`detect_file`'s motion (:mod:`stabcli.motionfile`,
        ``stabcli detect``): the path is planned from it and the input is read once,
        with no tracking; any smoother then runs as in the two-pass modes.

    Every catchable stop signal (SIGINT, SIGTERM, SIGHUP, SIGQUIT, ...: see
    :mod:`stabcli.signals`) ends the run as Ctrl-C does: the output is
    finalised and kept, ``RunResult.interrupted`` is set.
    """
    run = _Run(input_spec, output if isinstance(output, Target) else
               plan_targets(input_spec, [("-o", output)], overwrite)[0],
               config or StabilizerConfig(), sink_opts or SinkOptions(), source_opts, taps if isinstance(taps, TapSet)
               else TapSet(taps), live, realtime, planar, max_frames, stall_timeout_s, motion_file, on_frame,
               progress, analysis_progress, should_stop)
    with stop_on_signals():
        try:
            _open_input(run)
        except BaseException:
            _drop_outputs(run)
            raise
        try:
            if on_start:
                on_start(run.info)
            run.t0 = time.perf_counter()
            run.stab = _stabilizer(run)
        except BaseException:
            run.src.close()
            _drop_outputs(run)
            raise
        notes = _live_sink_options(run)
        plan = getattr(run.stab, "plan", None)
        run.result = RunResult(output=run.target.path, zoom=plan.zoom if plan is not None else run.config.render.zoom,
                               planar=bool(run.planar), notes=notes, live=run.live,
                               zoom_wanted=getattr(plan, "zoom_wanted", 0.0), info=run.info)
        _write(run)
        return run.result


def _drop_outputs(run: _Run) -> None:
    """The run failed before its first frame: no tap's partial file stays, no FIFO opened ahead stays open
    (in a batch or a program the process goes on; a reader would wait for the end until it does)."""
    run.taps.abort()
    run.target.release()


@dataclass
class _Run:
    """One call of :func:`stabilize_file`: what was asked, then what was opened for it."""

    input_spec: str
    target: Target
    config: StabilizerConfig
    sink_opts: SinkOptions
    source_opts: SourceOptions | None
    taps: TapSet
    live: bool | None
    realtime: bool
    planar: bool | None
    max_frames: int | None
    stall_timeout_s: float | None
    motion_file: str | None
    on_frame: Callable | None
    progress: Callable | None
    analysis_progress: Callable | None
    should_stop: Callable | None
    src: object = None
    info: object = None
    stab: object = None
    result: RunResult | None = None
    t0: float = 0.0


def _open_input(run: _Run) -> None:
    """Open the input; decide live/realtime and the render path."""
    run.src = src = open_source(run.input_spec, run.source_opts or SourceOptions(copy_audio=run.sink_opts.copy_audio))
    run.info = info = src.info
    run.live = bool(info.live or run.realtime) if run.live is None else (run.live or run.realtime)
    if run.live and not run.realtime and not info.live and os.path.isfile(run.input_spec):
        # A file decodes far faster than real time: "live", it would drop ~90 % of its frames as
        # stale. Paced at its own rate it behaves as the feed it stands in for.
        run.realtime = True
        getattr(src, "notes", []).append(f"{info.name or run.input_spec}: a file, not a live feed: --live reads "
                                         f"it at its own frame rate (as --realtime does) instead of dropping the "
                                         f"frames decoded faster than that")
    if run.planar is None:
        run.planar = planar_path_fits(src, info, run.sink_opts)
    if run.planar:
        src.picture = "yuv420p"


def ignore_notes(rects, width: int, height: int) -> list[str]:
    """What the ``--ignore`` rectangles do on a ``width`` x ``height`` input that the user may not mean.

    Raises SettingError when together they leave no part of the frame to track (each frame would fall
    back); a rectangle wholly outside the frame ignores nothing, and is said so.
    """
    if not rects or not width or not height:
        return []
    import numpy as np

    free = np.ones((height, width), bool)
    notes = []
    for x, y, w, h in rects:
        if x >= width or y >= height:
            notes.append(f"--ignore {x},{y},{w},{h} lies outside the {width}x{height} frame: it ignores nothing")
        free[y:y + h, x:x + w] = False
    if not free.any():
        raise SettingError(f"--ignore leaves nothing of the {width}x{height} frame to measure the motion on")
    return notes


def _stabilizer(run: _Run):
    """The stabilizer of this run: planned (offline modes, after their first pass) or one-pass."""
    info, config, taps = run.info, run.config, run.taps
    # A rate the encoder cannot store is a setting this input cannot take: refused before any pass reads a frame.
    check_frame_rate(run.sink_opts.codec, resolve_codec(run.sink_opts)[1], info.fps)
    if run.live:
        why = live_refusal(config, info.fps)
        if why:
            raise SettingError(f"{info.name or run.input_spec}: {why}")
    for note in ignore_notes(config.features.ignore_px, info.width, info.height):
        getattr(run.src, "notes", []).append(note)
    on_output = taps.frame if taps else None
    if run.motion_file is not None and not needs_two_passes(config):
        # A one-pass smoother from the motion measured before: this run's own pipeline (limiter,
        # feedback, trace), only the measuring skipped, so it gives what one pass would.
        motion = motionfile.read_motion(run.motion_file, config, info, run.max_frames)
        stab = Stabilizer(config, fps=info.fps, on_frame=run.on_frame, on_output=on_output, motion=motion)
    elif needs_two_passes(config):
        plan = first_pass(run.input_spec, info, config, run.source_opts or SourceOptions(), run.live,
                          run.max_frames, run.analysis_progress, run.motion_file)
        stab = PlannedStabilizer(plan, config, info.fps, on_frame=run.on_frame, on_output=on_output)
    else:
        stab = Stabilizer(config, fps=info.fps, on_frame=run.on_frame, on_output=on_output,
                          record_tracks=any(getattr(t, "needs_tracks", False) for t in taps.taps))
    # The look-ahead's frames must fit in memory: refused now, not killed hours in.
    note = check_look_ahead(stab.lag_frames, info.width, info.height, bool(run.planar))
    if note:
        getattr(run.src, "notes", []).append(note)
    return stab


def _live_sink_options(run: _Run) -> list[str]:
    """Low-latency encoding for a live run, with the x264 preset the machine can hold; the notes to say."""
    if not run.live:
        return []
    notes = []
    opts, info = replace(run.sink_opts, live=True), run.info
    if opts.live_preset and (opts.codec or "libx264") == "libx264":
        preset = opts.live_preset
        if preset == "auto":
            preset = live_preset(info.width, info.height, info.fps)
            notes.append(f"live: x264 preset {preset} for {info.width}x{info.height} at {info.fps:g} fps "
                         f"(--preset chooses another)")
        opts = replace(opts, preset=preset)
    run.sink_opts = opts
    return notes


def _write(run: _Run) -> None:
    """Open the output, run the frame loop, finalise and put the video in place, then the diagnostics."""
    src, info, stab, target, taps, result = run.src, run.info, run.stab, run.target, run.taps, run.result
    output, t0 = target.path, run.t0
    lat = result.latency
    lat.live, lat.feed_fps = run.live, info.fps or 0.0  # --stats reads a live run against the feed's period
    sink = writer = reader = None
    old_xfsz = None

    def note_signal(name: str | None):
        """A stop: a signal's name, or None when ``should_stop`` asked for it."""
        result.interrupted = True
        if name is not None:
            result.signal = result.signal or name
        if writer is not None:
            writer.hurry()
        hurry_pipes()  # a tap's FIFO too: a stalled reader must not hold the stop up for the whole limit

    try:
        fd, target.fd = target.fd, None  # a FIFO opened with the run's other outputs: the sink's now
        sink = open_sink(target.write_path, info, run.sink_opts, open_timeout_s=run.stall_timeout_s, fd=fd)
        writer = ThreadedWriter(sink, on_written=lambda s: lat.to_written.add(s * 1e3),
                                stall_timeout_s=run.stall_timeout_s if target.in_place else None)
        result.dropped_streams = list(sink.dropped_streams)
        result.warnings += getattr(src, "notes", []) + getattr(sink, "notes", [])
        taps.start(info)
        result.stats = stab.stats
        # A file-size limit (ulimit -f) must fail the write with EFBIG, reported
        # and cleaned up, not kill the process and leave a corrupt partial file.
        # CPython ignores SIGXFSZ already; an embedding application may not.
        old_xfsz = _set_signal("SIGXFSZ", signal.SIG_IGN)
        reader = ThreadedReader(src, live=run.live, realtime=run.realtime, max_frames=run.max_frames).start()
        for tap in taps.taps:
            if hasattr(tap, "watch"):  # the live view shows latency and live drops as they come
                tap.watch(latency=lat, reader=reader)
        end = run_stream(reader, stab, writer, output, lat, run.progress, run.should_stop, on_stop=note_signal)
        with deferred_signals(note_signal):  # at once: from here a signal must not cost the finished video
            _finish(run, end, sink, writer, reader)
    except BaseException as e:
        if writer is not None:
            writer.abort()
        if sink is not None and not (writer is not None and writer.blocked):
            try:
                sink.close()
            except BaseException:
                pass
        target.discard()
        taps.abort()
        if isinstance(e, OutputStalled):
            result.frames_out = getattr(sink, "frames_written", result.frames_out)  # what the reader was given
            if result.interrupted:  # asked to stop, and the output could not even take the last frames
                result.seconds = lat.seconds = time.perf_counter() - t0
                result.tap_errors = taps.errors
                return
            where = "stdout" if output == "-" else output
            raise StabError(f"{where}: the reader took no data for {e.seconds:g} s; stopped after "
                            f"{result.frames_out} frames (--stall-timeout sets the limit)") from None
        raise
    finally:
        # A reader still blocked in a read (a silent network source) keeps its
        # container: the process is ending that run, and closing it under the read could crash.
        if reader is None or reader.stop():
            src.close()
        if old_xfsz is not None:
            signal.signal(signal.SIGXFSZ, old_xfsz)


def _mismatch_line(run: _Run, end) -> str:
    """What stopped the output at a frame the plan does not have.

    A motion file that ends before the input, or has another frame at that
    place (measured on another input, or on part of it), is an error: the
    output holds only part of the input. A frame the first pass of this run
    saw otherwise is damage read differently the second time: a frame past it
    could get another frame's correction.
    """
    name, n = run.info.name or "input", end.frames_in
    if run.motion_file is None:
        return f"{name}: frame {n} did not decode as in the first pass; the output stops there"
    if end.plan_ran_out:
        line = (f"{name}: {run.motion_file} covers only {n} frames and the input goes on; the output stops there "
                f"(give --max-frames {n}, or run `stabcli detect` on this input)")
    else:
        line = (f"{name}: frame {n} is not at the time {run.motion_file} has for it (measured on another input?); "
                f"the output stops there (run `stabcli detect` on this input)")
    run.result.ended_early = line  # exit 1 with the video kept, as for an input that ended early
    return line


def _finish(run: _Run, end, sink, writer, reader) -> None:
    """After the loop (signals deferred): account for the input, close the video, put it in place, then the taps."""
    src, info, target, result, lat = run.src, run.info, run.target, run.result, run.result.latency
    result.frames_in, result.frames_out = end.frames_in, end.frames_out
    result.downstream_closed, result.stalled = end.downstream_closed, end.stalled
    if end.plan_mismatch:
        result.warnings.append(_mismatch_line(run, end))
    result.dropped = lat.dropped = reader.dropped
    result.decode_errors = src.decode_errors
    if not (result.interrupted or result.downstream_closed or result.stalled):
        stopped = (run.max_frames is not None and result.frames_in + result.dropped >= run.max_frames
                   ) or end.plan_mismatch
        result.frames_missing, said = input_warnings(info, src, result.frames_in + result.dropped, end.span,
                                                     stopped)
        result.ended_early = next((w for w in said if ": ended early" in w), result.ended_early)
        result.warnings += said
    if not result.stalled:
        try:
            with writing(target.path):
                writer.close()
        except DownstreamClosed:
            result.downstream_closed = True
        except OutputStalled:
            result.stalled = True
    if result.stalled:
        raise OutputStalled(writer.stall_timeout_s)
    # Counted by the sink: an interrupt between handing a frame over and counting it must not
    # make the summary one short of what the file holds.
    result.frames_out = getattr(sink, "frames_written", result.frames_out)
    if not (result.interrupted or result.downstream_closed) and getattr(sink, "timestamps_repaired", 0):
        result.warnings.append(f"{info.name or 'input'}: {sink.timestamps_repaired} damaged or "
                               f"discontinuous timestamps replaced to keep the output playable")
    # The wait for a sender to start is in open_source(), before t0; the wait that told a live
    # feed had ended (no data for the timeout) is not work either.
    result.seconds = lat.seconds = max(0.0, time.perf_counter() - run.t0 - getattr(src, "idle_s", 0.0))
    lat.frames = result.frames_out
    if target.is_file and result.frames_out == 0 and result.interrupted:
        # Stopped before its first frame was written: nothing to keep, and nothing lost. A signal
        # ends the command as one that came before the run ("interrupted; nothing written", 130).
        target.discard()
        run.taps.abort()
        if result.signal is not None:
            raise Stopped(signal_number(result.signal))
        return
    if target.is_file:
        _put_in_place(target, result.frames_out, run.input_spec)
    # The video is safe; diagnostics come after it, so none of theirs can cost it.
    run.taps.close()
    result.tap_errors = run.taps.errors


def planar_path_fits(src, info, sink_opts: SinkOptions) -> bool:
    """Can the frames stay in their YUV 4:2:0 planes from decoder to encoder?"""
    from .io.avsource import AVSource
    from .io.sinks import resolve_codec

    # Full-range input (yuvj420p, or color_range JPEG) stays on the BGR path: its planes would
    # reach an encoder that marks them limited range (washed-out blacks, clipped highlights).
    # Taps do not decide it: diagnostics observe, they never change the result (a tap that
    # draws gets BGR copies of the pictures, see stabcli.diagnostics.taps).
    return (isinstance(src, AVSource) and info.pix_fmt == "yuv420p" and not getattr(src, "full_range", True)
            and info.width % 2 == 0 and info.height % 2 == 0
            and resolve_codec(sink_opts)[1] == "yuv420p")


def _put_in_place(target: Target, frames_out: int, input_spec: str) -> None:
    """Put the finished partial file in place; remove it if there is nothing to keep."""
    if frames_out == 0:
        target.discard()
        raise StabError(f"{input_spec}: no frame could be stabilized")
    target.commit()
