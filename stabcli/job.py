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
from dataclasses import dataclass, field, replace

from .config import StabilizerConfig
from .diagnostics.taps import TapSet
from .errors import SettingError, StabError
from .io.damage import input_warnings
from .io.reader import ThreadedReader
from .io.sinks import SinkOptions, live_preset, open_sink
from .io.sources import SourceOptions, open_source
from .io.target import Target, plan_targets
from .io.writer import STALL_TIMEOUT_S, OutputStalled, ThreadedWriter
from .latency import LatencyStats
from .memory import check_look_ahead
from .modes import live_refusal, needs_two_passes
from .offline import PlannedStabilizer, first_pass
from .pipeline import Stabilizer
from .signals import deferred_signals, stop_on_signals
from .stream import DownstreamClosed, run_stream, writing
from .trace import FrameRecord, RunStats


@dataclass
class RunResult:
    frames_in: int = 0
    frames_out: int = 0
    seconds: float = 0.0
    stats: RunStats = field(default_factory=RunStats)
    latency: LatencyStats = field(default_factory=LatencyStats)
    decode_errors: int = 0
    dropped: int = 0  # live frames skipped because processing fell behind
    interrupted: bool = False
    #: the stop signal that ended the run (SIGINT for Ctrl-C), if one did
    signal: str | None = None
    #: the output took no data for the stall limit (its reader stopped reading)
    stalled: bool = False
    #: one line per diagnostics output that failed ("PATH: reason"); the video was kept
    tap_errors: list[str] = field(default_factory=list)
    #: what was chosen for the user (a live encoder preset), one sentence each
    notes: list[str] = field(default_factory=list)
    downstream_closed: bool = False
    dropped_streams: list[str] = field(default_factory=list)
    output: str = ""
    #: frames the input's container declares but that did not decode (truncated or damaged file)
    frames_missing: int = 0
    #: magnification of the output (1 / (1 - crop)); chosen per clip by --crop auto
    zoom: float = 1.0
    #: the frames stayed in their YUV 4:2:0 planes from decoder to encoder (stabcli.picture)
    planar: bool = False
    #: what the user should know about the input beyond the summary, one sentence each
    warnings: list[str] = field(default_factory=list)
    #: the one of ``warnings`` that says the input stopped before its declared end ("" if it did not)
    ended_early: str = ""
    #: the run was live (frames dropped when late, no look-ahead)
    live: bool = False
    #: --crop auto stopped at its bound: the zoom it would have chosen with more room (0: it did not)
    zoom_wanted: float = 0.0
    #: the input as opened (:class:`~stabcli.io.StreamInfo`): size, fps, declared frames
    info: object = None

    @property
    def fps(self) -> float:
        return self.frames_out / self.seconds if self.seconds > 0 else 0.0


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
    target = output if isinstance(output, Target) else plan_targets(input_spec, [("-o", output)], overwrite)[0]
    taps = taps if isinstance(taps, TapSet) else TapSet(taps)
    with stop_on_signals():
        src, info, live, realtime, planar = _open_input(input_spec, source_opts, sink_opts or SinkOptions(), live,
                                                        realtime, planar)
        try:
            if on_start:
                on_start(info)
            t0 = time.perf_counter()
            stab = _stabilizer(input_spec, src, info, config or StabilizerConfig(), source_opts, live, max_frames,
                               analysis_progress, motion_file, planar, on_frame, taps)
        except BaseException:
            src.close()
            raise
        sink_opts, notes = _live_sink_options(sink_opts or SinkOptions(), info, live)
        result = RunResult(output=target.path, zoom=_zoom_of(stab), planar=bool(planar), notes=notes, live=live,
                           zoom_wanted=getattr(getattr(stab, "plan", None), "zoom_wanted", 0.0), info=info)
        _write(src, info, stab, target, sink_opts, taps, result,
               t0, live, realtime, max_frames, progress, stall_timeout_s, should_stop, input_spec)
        return result


def _open_input(input_spec, source_opts, sink_opts: SinkOptions, live, realtime, planar):
    """Open the input; decide live/realtime and the render path: ``(src, info, live, realtime, planar)``."""
    src = open_source(input_spec, source_opts or SourceOptions(copy_audio=sink_opts.copy_audio))
    info = src.info
    live = bool(info.live or realtime) if live is None else (live or realtime)
    if live and not realtime and not info.live and os.path.isfile(input_spec):
        # A file decodes far faster than real time: "live", it would drop ~90 % of its frames as
        # stale. Paced at its own rate it behaves as the feed it stands in for.
        realtime = True
        getattr(src, "notes", []).append(f"{info.name or input_spec}: a file, not a live feed: --live reads it "
                                         f"at its own frame rate (as --realtime does) instead of dropping the "
                                         f"frames decoded faster than that")
    if planar is None:
        planar = planar_path_fits(src, info, sink_opts)
    if planar:
        src.picture = "yuv420p"
    return src, info, live, realtime, planar


def _stabilizer(input_spec, src, info, config: StabilizerConfig, source_opts, live, max_frames, analysis_progress,
                motion_file, planar, on_frame, taps):
    """The stabilizer of this run: planned (offline modes, after their first pass) or one-pass."""
    if live:
        why = live_refusal(config, info.fps)
        if why:
            raise SettingError(f"{info.name or input_spec}: {why}")
    on_output = taps.frame if taps else None
    if needs_two_passes(config) or motion_file is not None:
        plan = first_pass(input_spec, info, config, source_opts or SourceOptions(), live, max_frames,
                          analysis_progress, motion_file)
        stab = PlannedStabilizer(plan, config, info.fps, on_frame=on_frame, on_output=on_output)
    else:
        stab = Stabilizer(config, fps=info.fps, on_frame=on_frame, on_output=on_output,
                          record_tracks=any(getattr(t, "needs_tracks", False) for t in taps.taps))
    # The look-ahead's frames must fit in memory: refused now, not killed hours in.
    note = check_look_ahead(stab.lag_frames, info.width, info.height, bool(planar))
    if note:
        getattr(src, "notes", []).append(note)
    return stab


def _zoom_of(stab) -> float:
    plan = getattr(stab, "plan", None)
    return plan.zoom if plan is not None else stab.config.render.zoom


def _live_sink_options(sink_opts: SinkOptions, info, live: bool) -> tuple[SinkOptions, list[str]]:
    """Low-latency encoding for a live run, with the x264 preset the machine can hold (said in a note)."""
    if not live:
        return sink_opts, []
    notes = []
    sink_opts = replace(sink_opts, live=True)
    if sink_opts.live_preset and (sink_opts.codec or "libx264") == "libx264":
        preset = sink_opts.live_preset
        if preset == "auto":
            preset = live_preset(info.width, info.height, info.fps)
            notes.append(f"live: x264 preset {preset} for {info.width}x{info.height} at {info.fps:g} fps "
                         f"(--preset chooses another)")
        sink_opts = replace(sink_opts, preset=preset)
    return sink_opts, notes


def _write(src, info, stab, target: Target, sink_opts: SinkOptions, taps: TapSet, result: RunResult, t0: float,
           live: bool, realtime: bool, max_frames, progress, stall_timeout_s, should_stop, input_spec) -> None:
    """Open the output, run the frame loop, finalise and put the video in place, then the diagnostics."""
    output = target.path
    lat = result.latency
    sink = writer = reader = None
    old_xfsz = None

    def note_signal(name: str | None):
        """A stop: a signal's name, or None when ``should_stop`` asked for it."""
        result.interrupted = True
        if name is not None:
            result.signal = result.signal or name
        if writer is not None:
            writer.hurry()

    try:
        sink = open_sink(target.write_path, info, sink_opts)
        writer = ThreadedWriter(sink, on_written=lambda s: lat.to_written.add(s * 1e3),
                                stall_timeout_s=stall_timeout_s if target.in_place else None)
        result.dropped_streams = list(sink.dropped_streams)
        result.warnings += getattr(src, "notes", []) + getattr(sink, "notes", [])
        taps.start(info)
        result.stats = stab.stats
        # A file-size limit (ulimit -f) must fail the write with EFBIG, reported
        # and cleaned up, not kill the process and leave a corrupt partial file.
        # CPython ignores SIGXFSZ already; an embedding application may not.
        old_xfsz = _set_signal("SIGXFSZ", signal.SIG_IGN)
        reader = ThreadedReader(src, live=live, realtime=realtime, max_frames=max_frames).start()
        for tap in taps.taps:
            if hasattr(tap, "watch"):  # the live view shows latency and live drops as they come
                tap.watch(latency=lat, reader=reader)
        end = run_stream(reader, stab, writer, output, lat, progress, should_stop, on_stop=note_signal)
        with deferred_signals(note_signal):  # at once: from here a signal must not cost the finished video
            result.frames_in, result.frames_out = end.frames_in, end.frames_out
            result.downstream_closed, result.stalled = end.downstream_closed, end.stalled
            if end.plan_mismatch:
                # The file decoded differently the second time (damage read otherwise): a frame past
                # this point could get another frame's correction, so the output stops there.
                result.warnings.append(f"{info.name or 'input'}: frame {end.frames_in} did not decode as in the "
                                       f"first pass; the output stops there")
            result.dropped = lat.dropped = reader.dropped
            result.decode_errors = src.decode_errors
            if not (result.interrupted or result.downstream_closed or result.stalled):
                stopped = (max_frames is not None and result.frames_in + result.dropped >= max_frames
                           ) or end.plan_mismatch
                result.frames_missing, said = input_warnings(info, src, result.frames_in + result.dropped,
                                                             end.span, stopped)
                result.ended_early = next((w for w in said if ": ended early" in w), "")
                result.warnings += said
            if not result.stalled:
                try:
                    with writing(output):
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
            result.seconds = lat.seconds = max(0.0, time.perf_counter() - t0 - getattr(src, "idle_s", 0.0))
            lat.frames = result.frames_out
            if target.is_file:
                _put_in_place(target, result.frames_out, input_spec)
            # The video is safe; diagnostics come after it, so none of theirs can cost it.
            taps.close()
            result.tap_errors = taps.errors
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
