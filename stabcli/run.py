"""Stabilize one input into one output: the library call behind the CLI.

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

import errno
import os
import signal
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import av

from .config import StabilizerConfig
from .diagnostics.taps import TapSet
from .errors import StabError
from .io.reader import ThreadedReader
from .io.sinks import SinkOptions, open_sink
from .io.sources import SourceOptions, open_source
from .io.target import Target, plan_targets, write_reason, written_in_place
from .io.writer import STALL_TIMEOUT_S, OutputStalled, ThreadedWriter
from .latency import LatencyStats
from .memory import check_look_ahead
from .pipeline import Stabilizer
from .signals import deferred_signals, stop_on_signals
from .trace import FrameRecord, RunStats
from .twopass import MotionPass, detect_motion, needs_two_passes, plan_path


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

    @property
    def fps(self) -> float:
        return self.frames_out / self.seconds if self.seconds > 0 else 0.0


def is_file_target(output: str) -> bool:
    """A regular file (existing or to be made): written to a partial file, then put in place."""
    return not written_in_place(output)


class DownstreamClosed(Exception):
    """The video's reader went away (a closed pipe or connection): the run ends quietly."""


@contextmanager
def _writing(output: str):
    """Turn a failed encode or write into one StabError that names the output, not its temporary file.

    A closed pipe becomes :class:`DownstreamClosed`: only the video's own
    writes can say its reader left (a failing progress line on stderr cannot).
    """
    try:
        yield
    except (OSError, av.error.FFmpegError) as e:
        if _is_broken_pipe(e):
            raise DownstreamClosed() from e
        where = "stdout" if output == "-" else output
        kept = f"; {output} left as it was" if is_file_target(output) else ""
        raise StabError(f"{where}: write failed ({write_reason(e)}){kept}") from e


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


@dataclass
class TimeSpan:
    """First and last timestamp (s) of the frames read, to compare with the declared duration."""

    first_s: float = float("nan")
    last_s: float = float("nan")
    frames: int = 0

    def add(self, t: float) -> None:
        if t == t:  # NaN: the frame had no timestamp
            if self.frames == 0:
                self.first_s = t
            self.last_s = t
            self.frames += 1

    def frame_period_s(self, fps: float) -> float:
        """Mean spacing of the frames read; 1/fps when there are too few to tell."""
        if self.frames >= 2 and self.last_s > self.first_s:
            return (self.last_s - self.first_s) / (self.frames - 1)
        return 1.0 / fps if fps else 1.0 / 30


def missing_frames(info, frames_read: int, span: TimeSpan, read_until_s: float = float("nan")) -> tuple[int, bool]:
    """Frames the container declares but that never decoded: ``(count, exact)``.

    A counted total (MP4's sample table) is compared as is. Otherwise the
    declared duration is compared with where the decoded frames end, and the
    gap is converted at the rate the frames actually came at: a variable-rate
    file's nominal rate says little about its count, its timestamps do.

    The file is read to its end when any stream got there (``read_until_s``,
    from the video's start): FLV declares one duration for all streams, and
    audio that outlasts the video is not lost video. A header's duration may
    count from 0 or from the first timestamp (Matroska's DURATION tag is the
    last timestamp, so a recording that starts at 1:00:00 declares 1:00:03);
    the smaller gap is taken, so an intact file is never called truncated.
    """
    if info.frame_count:
        return max(0, info.frame_count - frames_read), True
    if not info.duration_s or span.frames == 0:
        return 0, False
    period = span.frame_period_s(info.fps)
    end_s = span.last_s + period
    if end_s < read_until_s:
        end_s = read_until_s
    start_s = getattr(info, "start_s", 0.0)
    duration_s = info.duration_s - start_s if 0 < start_s < info.duration_s else info.duration_s
    gap_s = duration_s - end_s
    # Rounding of durations and the last frame's own length: 2 periods or 2 %.
    if gap_s <= max(2 * period, 0.02 * duration_s):
        return 0, False
    return round(gap_s / period), False


def input_warnings(info, src, frames_read: int, span: TimeSpan, stopped_early: bool) -> tuple[int, list[str]]:
    """Frames lost from a damaged input, and the sentences that tell the user what was lost.

    Parameters
    ----------
    info : the source's StreamInfo (declared count or duration).
    src : the source (``resized_frames`` if it scaled pictures whose size changed).
    frames_read : frames that decoded (live frames dropped on purpose included).
    span : timestamps of the frames that decoded.
    stopped_early : the run stopped on purpose (``max_frames``): nothing was lost.
    """
    name = info.name or "input"
    warnings = []
    read_until = getattr(src, "read_until_s", float("nan"))
    missing, exact = (0, True) if stopped_early else missing_frames(info, frames_read, span, read_until)
    if missing:
        total = f"{frames_read + missing}" if exact else f"about {frames_read + missing}"
        why = getattr(src, "read_error", None) or "the file is truncated or damaged"
        warnings.append(f"{name}: ended early: only {frames_read} of {total} frames could be decoded ({missing} "
                        f"lost: {why})")
    elif getattr(src, "read_error", None) and not stopped_early and not info.live:
        # (A live feed has no end but the timeout: that it ended is no news.)
        warnings.append(f"{name}: ended early after {frames_read} frames ({src.read_error})")
    resized = getattr(src, "resized_frames", 0)
    if resized:
        warnings.append(f"{name}: {resized} frames changed size mid-stream and were scaled to "
                        f"{info.width}x{info.height}")
    return missing, warnings


def _is_broken_pipe(e: BaseException) -> bool:
    if isinstance(e, BrokenPipeError):
        return True
    return isinstance(e, (OSError, av.error.FFmpegError)) and getattr(e, "errno", None) in (errno.EPIPE,
                                                                                          errno.ECONNRESET)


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
        pass of an offline mode (``l1``, ``--crop auto``: see :mod:`stabcli.twopass`).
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
    with stop_on_signals():
        return _stabilize(input_spec, target, config or StabilizerConfig(), sink_opts or SinkOptions(), on_frame,
                          progress, on_start, max_frames, TapSet(taps), source_opts, live, realtime,
                          analysis_progress, planar, stall_timeout_s, should_stop, motion_file)


def _stabilize(input_spec, target: Target, config, sink_opts, on_frame, progress, on_start, max_frames,
               taps: TapSet, source_opts, live, realtime, analysis_progress, planar, stall_timeout_s,
               should_stop, motion_file) -> RunResult:
    output = target.path
    source_opts = source_opts or SourceOptions(copy_audio=sink_opts.copy_audio)
    src = open_source(input_spec, source_opts)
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
    if on_start:
        on_start(info)
    t0 = time.perf_counter()
    plan = None
    if needs_two_passes(config) or motion_file is not None:
        try:
            plan = _first_pass(input_spec, info, config, source_opts, live, max_frames, analysis_progress,
                               motion_file)
        except BaseException:
            src.close()
            raise
    stab = Stabilizer(config, fps=info.fps, on_frame=on_frame,
                      record_tracks=any(getattr(t, "needs_tracks", False) for t in taps.taps),
                      on_output=taps.frame if taps else None, plan=plan)
    try:  # the look-ahead's frames must fit in memory: refused now, not killed hours in
        note = check_look_ahead(stab.lag_frames, info.width, info.height, bool(planar))
    except StabError:
        src.close()
        raise
    if note:
        getattr(src, "notes", []).append(note)
    # The planner's --delay (at most 5 frames) is a live mode: the operator chose those frames.
    sc = stab.config.smoothing
    allowed = sc.delay_frames if sc.method == "planner" else 0
    if live and stab.lag_frames > allowed:
        src.close()
        raise StabError(f"live input needs a causal smoother (kalman, planner or none); "
                        f"{stab.config.smoothing.method} looks {stab.lag_frames} frames ahead")
    notes: list[str] = []
    if live:
        from dataclasses import replace

        from .io.sinks import live_preset

        sink_opts = replace(sink_opts, live=True)
        if sink_opts.live_preset and (sink_opts.codec or "libx264") == "libx264":
            preset = sink_opts.live_preset
            if preset == "auto":
                preset = live_preset(info.width, info.height, info.fps)
                notes.append(f"live: x264 preset {preset} for {info.width}x{info.height} at {info.fps:g} fps "
                             f"(--preset chooses another)")
            sink_opts = replace(sink_opts, preset=preset)
    result = RunResult(output=output, zoom=plan.zoom if plan is not None else stab.config.render.zoom,
                       planar=bool(planar), notes=notes, live=live,
                       zoom_wanted=getattr(plan, "zoom_wanted", 0.0))
    lat = result.latency
    lat.live, lat.feed_fps = live, info.fps or 0.0
    sink = writer = None
    reader = None
    old_xfsz = None

    def note_signal(name):
        result.interrupted = True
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
        # (pts, read_at) of the frames inside the stabilizer, by input index: output k is
        # input k, and an interrupt inside push() may lose outputs it had finished.
        pending: dict[int, tuple] = {}
        span = TimeSpan()
        plan_cut = False

        def emit(images):
            first = stab.frames_out - len(images)
            for k in [k for k in pending if k < first]:
                del pending[k]  # finished inside an interrupted push, never returned
            for i, img in enumerate(images):
                pts, read_at = pending.pop(first + i)
                lat.to_encoder.add((time.perf_counter() - read_at) * 1e3)
                with _writing(output):
                    writer.write(img, pts, read_at)
                result.frames_out += 1
                if progress:
                    progress(result.frames_out)

        # A file-size limit (ulimit -f) must fail the write with EFBIG, reported
        # and cleaned up, not kill the process and leave a corrupt partial file.
        # CPython ignores SIGXFSZ already; an embedding application may not.
        old_xfsz = _set_signal("SIGXFSZ", signal.SIG_IGN)
        reader = ThreadedReader(src, live=live, realtime=realtime, max_frames=max_frames).start()
        for tap in taps.taps:
            if hasattr(tap, "watch"):  # the live view shows latency and live drops as they come
                tap.watch(latency=lat, reader=reader)
        try:
            try:
                for item in reader:
                    if item.packet is not None:
                        with _writing(output):
                            writer.copy_packet(item.packet)
                        continue
                    fr = item.frame
                    if plan is not None and not plan.matches(result.frames_in, fr.time_s):
                        # The file decoded differently the second time (damage read otherwise): a
                        # frame past this point could get another frame's correction, so stop here.
                        result.warnings.append(f"{info.name or 'input'}: frame {result.frames_in} did not decode "
                                               f"as in the first pass; the output stops there")
                        plan_cut = True
                        break
                    if should_stop is not None and should_stop():
                        raise KeyboardInterrupt
                    result.frames_in += 1
                    span.add(fr.time_s)
                    pending[result.frames_in - 1] = (fr.pts, item.read_at)
                    t = fr.time_s if fr.time_s == fr.time_s else None  # NaN -> use fps
                    w0 = time.perf_counter()
                    outs = stab.push(fr.image, t, fr.luma)
                    lat.work.add((time.perf_counter() - w0) * 1e3)
                    emit(outs)
                emit(stab.flush())
            except KeyboardInterrupt as e:
                note_signal(getattr(e, "signame", "SIGINT"))
                with deferred_signals(note_signal):
                    emit(stab.flush())
        except DownstreamClosed:
            result.downstream_closed = True
        except OutputStalled:
            result.stalled = True
        with deferred_signals(note_signal):
            result.dropped = lat.dropped = reader.dropped
            result.decode_errors = src.decode_errors
            if not (result.interrupted or result.downstream_closed or result.stalled):
                stopped = (max_frames is not None and result.frames_in + result.dropped >= max_frames) or plan_cut
                result.frames_missing, said = input_warnings(info, src, result.frames_in + result.dropped, span,
                                                             stopped)
                result.ended_early = next((w for w in said if ": ended early" in w), "")
                result.warnings += said
            if not result.stalled:
                try:
                    with _writing(output):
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
                return result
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
    return result


def planar_path_fits(src, info, sink_opts: SinkOptions) -> bool:
    """Can the frames stay in their YUV 4:2:0 planes from decoder to encoder?"""
    from .io.sinks import resolve_codec
    from .io.sources import AVSource

    # Full-range input (yuvj420p, or color_range JPEG) stays on the BGR path: its planes would
    # reach an encoder that marks them limited range (washed-out blacks, clipped highlights).
    # Taps do not decide it: diagnostics observe, they never change the result (a tap that
    # draws gets BGR copies of the pictures, see stabcli.diagnostics.taps).
    return (isinstance(src, AVSource) and info.pix_fmt == "yuv420p" and not getattr(src, "full_range", True)
            and info.width % 2 == 0 and info.height % 2 == 0
            and resolve_codec(sink_opts)[1] == "yuv420p")


def detect_file(input_spec: str, config: StabilizerConfig | None = None, source_opts: SourceOptions | None = None,
                max_frames: int | None = None, progress: Callable[[int], None] | None = None) -> MotionPass:
    """The first pass on its own: the motion into every frame of ``input_spec`` (``stabcli detect``).

    Only the luma is decoded, and only each frame's motion is kept (a few
    numbers a frame, never a picture). :mod:`stabcli.motionfile` writes it.
    """
    from dataclasses import replace
    from itertools import islice

    config = config or StabilizerConfig()
    src = open_source(input_spec, replace(source_opts or SourceOptions(), copy_audio=False, picture="gray"))
    try:
        frames = ((f.image, f.time_s if f.time_s == f.time_s else None) for f in src)
        if max_frames is not None:
            frames = islice(frames, max_frames)
        return detect_motion(frames, config, src.info.fps, progress)
    finally:
        src.close()


def _first_pass(input_spec: str, info, config: StabilizerConfig, source_opts: SourceOptions, live: bool,
                max_frames: int | None, progress: Callable[[int], None] | None, motion_file: str | None = None):
    """Offline modes: the motion of the whole file (measured now, or read from ``motion_file``), then the plan."""
    from . import motionfile
    from .smoothing import is_offline, make_smoother

    mode = f"the {config.smoothing.method} smoother" if is_offline(config.smoothing.method) else "--crop auto"
    try:  # a bad setting (l1 without a crop) fails now, not after a pass over the whole file
        make_smoother(config.smoothing, info.fps, (info.width, info.height), config.render.zoom)
    except ValueError as e:
        raise StabError(str(e)) from None
    if motion_file is not None:  # the first pass was run before (stabcli detect): the input is read once
        return plan_path(motionfile.read_motion(motion_file, config, info), config)
    if live or input_spec == "-" or not os.path.isfile(input_spec):
        raise StabError(f"{info.name or input_spec}: {mode} reads the input twice; give it a file "
                        f"(not a pipe, camera or stream), a --motion-file from `stabcli detect`, or use a "
                        f"one-pass smoother (kalman, lag)")
    motion = detect_file(input_spec, config, source_opts, max_frames, progress)
    # Through the motion file's own format, so this run and `stabcli detect` + --motion-file
    # plan from the very same numbers.
    motion, _ = motionfile.loads(motionfile.dumps(motion, config, info.name or input_spec))
    return plan_path(motion, config)


def _put_in_place(target: Target, frames_out: int, input_spec: str) -> None:
    """Put the finished partial file in place; remove it if there is nothing to keep."""
    if frames_out == 0:
        target.discard()
        raise StabError(f"{input_spec}: no frame could be stabilized")
    target.commit()
