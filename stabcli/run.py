"""Stabilize one input into one output: the library call behind the CLI.

Output safety for files: frames go to a hidden ``.NAME.partial.EXT`` beside
the target. On success, and on an interrupt (Ctrl-C, SIGTERM, end of
input), the container is finalised and renamed onto the target, so the
target is always either absent, the previous file, or a complete playable
video. On a real failure (encoder error, disk full) the partial file is
removed and the target is left as it was. Stdout and network outputs are
written directly; a reader that goes away (closed pipe) ends the run quietly.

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
from .errors import StabError
from .io.reader import ThreadedReader
from .io.sinks import SinkOptions, is_stream_path, open_sink, partial_path
from .io.sources import SourceOptions, is_url, open_source
from .io.writer import ThreadedWriter
from .latency import LatencyStats
from .pipeline import Stabilizer
from .trace import FrameRecord, RunStats
from .twopass import detect_motion, needs_two_passes, plan_path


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

    @property
    def fps(self) -> float:
        return self.frames_out / self.seconds if self.seconds > 0 else 0.0


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.exists(b) and os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def is_file_target(output: str) -> bool:
    """A regular file (existing or to be made): written to a partial file, then renamed onto it."""
    return output != "-" and not is_url(output) and not is_stream_path(output)


def check_paths(input_spec: str, output: str, overwrite: bool) -> None:
    """Refuse to clobber the input or an existing output (without ``overwrite``).

    The input is recognised by its inode, so another spelling (``./a/../x.mp4``),
    a symbolic or a hard link is refused too; so is an input that happens to be
    the hidden partial file the output is written to first.
    """
    if not is_file_target(output):
        return
    if os.path.exists(input_spec):
        if _same_file(input_spec, output):
            raise StabError(f"{output}: output is the input file; choose another name")
        if _same_file(input_spec, partial_path(output)):
            raise StabError(f"{input_spec}: is the temporary file {output} is written to first; rename it")
    if os.path.isdir(output):
        raise StabError(f"{output}: is a directory; give an output file name")
    if os.path.exists(output) and not overwrite:
        raise StabError(f"{output}: already exists (use -y to overwrite)")
    # The folder as the kernel resolves it: ``nodir/../x.mp4`` has no folder even
    # though abspath() would tidy ``nodir/..`` away.
    parent = os.path.dirname(output) or "."
    if not os.path.isdir(parent):
        raise StabError(f"{parent}: output folder does not exist")
    if not os.access(parent, os.W_OK):
        raise StabError(f"{os.path.abspath(parent)}: output folder is not writable")
    _probe_create(partial_path(output))


def _probe_create(path: str) -> None:
    """Create and remove ``path`` now, so an output that cannot be written fails before any work.

    ``os.access`` says yes to root everywhere, and says nothing about file
    systems that refuse new files (/proc, some network shares); PyAV opens the
    file only when the first frame is muxed.
    """
    existed = os.path.exists(path)
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT, 0o644))
    except OSError as e:
        raise StabError(f"{os.path.dirname(path)}: cannot create the output there "
                        f"({_WRITE_REASONS.get(e.errno) or e.strerror})") from None
    if not existed:
        os.remove(path)


#: errno -> what a user can do about a failed write.
_WRITE_REASONS = {
    errno.EFBIG: "file too large: a file-size limit (ulimit -f) or the file system's maximum",
    errno.ENOSPC: "no space left on device",
    getattr(errno, "EDQUOT", -1): "disk quota exceeded",  # not in every errno module
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EIO: "input/output error (failing disk or lost network share?)",
}


@contextmanager
def _writing(output: str):
    """Turn a failed encode or write into one StabError that names the output, not its temporary file.

    A closed pipe passes through unchanged: it ends the run quietly instead.
    """
    try:
        yield
    except (OSError, av.error.FFmpegError) as e:
        if _is_broken_pipe(e):
            raise
        code = getattr(e, "errno", None)
        reason = _WRITE_REASONS.get(code) or getattr(e, "strerror", None) or str(e) or type(e).__name__
        where = "stdout" if output == "-" else output
        kept = f"; {output} left as it was" if is_file_target(output) else ""
        raise StabError(f"{where}: write failed ({reason}){kept}") from e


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


def missing_frames(info, frames_read: int, span: TimeSpan) -> tuple[int, bool]:
    """Frames the container declares but that never decoded: ``(count, exact)``.

    A counted total (MP4's sample table) is compared as is. Otherwise the
    declared duration is compared with where the decoded frames end, and the
    gap is converted at the rate the frames actually came at: a variable-rate
    file's nominal rate says little about its count, its timestamps do.
    """
    if info.frame_count:
        return max(0, info.frame_count - frames_read), True
    if not info.duration_s or span.frames == 0:
        return 0, False
    period = span.frame_period_s(info.fps)
    gap_s = info.duration_s - (span.last_s + period)
    # Rounding of durations and the last frame's own length: 2 periods or 2 %.
    if gap_s <= max(2 * period, 0.02 * info.duration_s):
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
    missing, exact = (0, True) if stopped_early else missing_frames(info, frames_read, span)
    if missing:
        total = f"{frames_read + missing}" if exact else f"about {frames_read + missing}"
        warnings.append(f"{name}: only {frames_read} of {total} frames could be decoded ({missing} lost: "
                        f"the file is truncated or damaged)")
    resized = getattr(src, "resized_frames", 0)
    if resized:
        warnings.append(f"{name}: {resized} frames changed size mid-stream and were scaled to "
                        f"{info.width}x{info.height}")
    return missing, warnings


class _Terminate(Exception):
    pass


def _finishing(result: RunResult) -> list:
    """From here on the output is being finalised: a further Ctrl-C or SIGTERM is noted, not obeyed.

    Obeyed, it would land in the failure path and delete the partial file with
    every frame done so far. Returns the previous handlers, to restore.
    """
    def note(signum, frame):
        result.interrupted = True

    return [(name, _set_signal(name, note)) for name in ("SIGINT", "SIGTERM")]


def _is_broken_pipe(e: BaseException) -> bool:
    if isinstance(e, BrokenPipeError):
        return True
    return isinstance(e, (OSError, av.error.FFmpegError)) and getattr(e, "errno", None) in (errno.EPIPE,
                                                                                          errno.ECONNRESET)


def stabilize_file(input_spec: str, output: str, config: StabilizerConfig | None = None,
                   sink_opts: SinkOptions | None = None, overwrite: bool = False,
                   on_frame: Callable[[FrameRecord], None] | None = None,
                   progress: Callable[[int], None] | None = None,
                   on_start: Callable[[object], None] | None = None,
                   max_frames: int | None = None, taps: list | None = None,
                   source_opts: SourceOptions | None = None, live: bool | None = None,
                   realtime: bool = False, analysis_progress: Callable[[int], None] | None = None,
                   planar: bool | None = None) -> RunResult:
    """Stabilize ``input_spec`` into ``output``.

    Parameters
    ----------
    input_spec : a file, ``-`` (stdin), a camera (``0``, ``/dev/video0``) or an URL.
    output : a file, ``-`` (stdout) or an URL.
    live : zero look-ahead, low-latency encoding, stale frames dropped; ``None``
        decides from the input (cameras and streaming URLs are live; stdin and http are not).
    realtime : pace a file at its own frame rate (rehearse a live feed); implies live.
    progress : called with the number of frames written after each one.
    on_start : called with the source's :class:`~stabcli.io.StreamInfo` once open.
    max_frames : stop after that many input frames (a preview).
    taps : objects with ``start(info)``, ``frame(record, source, output)`` and
        ``close()`` (dumps, plots, overlay videos, the live view); each sees every
        output frame. A tap with ``watch(latency=, reader=)`` is also handed the
        run's :class:`~stabcli.latency.LatencyStats` and reader (its drop count).
    analysis_progress : called with the number of frames analysed by the first
        pass of an offline mode (``l1``, ``--crop auto``: see :mod:`stabcli.twopass`).
    planar : warp the YUV 4:2:0 planes as decoded, with no conversion to BGR and
        back (:mod:`stabcli.picture`); ``None`` does so whenever the input and
        the encoder are both 4:2:0 and no tap needs BGR pictures.
    """
    sink_opts = sink_opts or SinkOptions()
    source_opts = source_opts or SourceOptions(copy_audio=sink_opts.copy_audio)
    check_paths(input_spec, output, overwrite)
    src = open_source(input_spec, source_opts)
    info = src.info
    live = bool(info.live or realtime) if live is None else (live or realtime)
    taps = list(taps or [])

    def on_output(rec, source, out):
        for tap in taps:
            tap.frame(rec, source, out)

    if planar is None:
        planar = planar_path_fits(src, info, sink_opts, taps)
    if planar:
        src.picture = "yuv420p"
    if on_start:
        on_start(info)
    t0 = time.perf_counter()
    plan = None
    if needs_two_passes(config or StabilizerConfig()):
        try:
            plan = _first_pass(input_spec, info, config or StabilizerConfig(), source_opts, live, max_frames,
                               analysis_progress)
        except BaseException:
            src.close()
            raise
    stab = Stabilizer(config, fps=info.fps, on_frame=on_frame,
                      record_tracks=any(getattr(t, "needs_tracks", False) for t in taps),
                      on_output=on_output if taps else None, plan=plan)
    if live and stab.lag_frames:
        src.close()
        raise StabError(f"live input needs a causal smoother (kalman or none); "
                        f"{stab.config.smoothing.method} looks {stab.lag_frames} frames ahead")
    if live:
        from dataclasses import replace

        sink_opts = replace(sink_opts, live=True)
    file_out = is_file_target(output)
    target = partial_path(output) if file_out else output
    result = RunResult(output=output, zoom=plan.zoom if plan is not None else stab.config.render.zoom,
                       planar=bool(planar))
    lat = result.latency
    sink = writer = None
    reader = None
    old_term = old_xfsz = None
    shielded = None
    try:
        sink = open_sink(target, info, sink_opts)
        writer = ThreadedWriter(sink, on_written=lambda s: lat.to_written.add(s * 1e3))
        result.dropped_streams = list(sink.dropped_streams)
        for tap in taps:
            tap.start(info)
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

        def on_term(signum, frame):
            raise _Terminate()

        old_term = _set_signal("SIGTERM", on_term)
        # A file-size limit (ulimit -f) must fail the write with EFBIG, reported
        # and cleaned up, not kill the process and leave a corrupt partial file.
        # CPython ignores SIGXFSZ already; an embedding application may not.
        old_xfsz = _set_signal("SIGXFSZ", signal.SIG_IGN)
        reader = ThreadedReader(src, live=live, realtime=realtime, max_frames=max_frames).start()
        for tap in taps:
            if hasattr(tap, "watch"):  # the live view shows latency and live drops as they come
                tap.watch(latency=lat, reader=reader)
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
                    result.warnings.append(f"{info.name or 'input'}: frame {result.frames_in} did not decode as in "
                                           f"the first pass; the output stops there")
                    plan_cut = True
                    break
                result.frames_in += 1
                span.add(fr.time_s)
                pending[result.frames_in - 1] = (fr.pts, item.read_at)
                t = fr.time_s if fr.time_s == fr.time_s else None  # NaN -> use fps
                w0 = time.perf_counter()
                outs = stab.push(fr.image, t)
                lat.work.add((time.perf_counter() - w0) * 1e3)
                emit(outs)
            emit(stab.flush())
        except (KeyboardInterrupt, _Terminate):
            result.interrupted = True
            shielded = _finishing(result)
            emit(stab.flush())
        except BaseException as e:
            if not _is_broken_pipe(e):
                raise
            result.downstream_closed = True
        if shielded is None:
            shielded = _finishing(result)
        result.dropped = lat.dropped = reader.dropped
        result.decode_errors = src.decode_errors
        if not (result.interrupted or result.downstream_closed):
            stopped = (max_frames is not None and result.frames_in + result.dropped >= max_frames) or plan_cut
            result.frames_missing, said = input_warnings(info, src, result.frames_in + result.dropped, span, stopped)
            result.warnings += said
        try:
            with _writing(output):
                writer.close()
        except BaseException as e:
            if not _is_broken_pipe(e):
                raise
            result.downstream_closed = True
        if not (result.interrupted or result.downstream_closed) and getattr(sink, "timestamps_repaired", 0):
            result.warnings.append(f"{info.name or 'input'}: {sink.timestamps_repaired} damaged or "
                                   f"discontinuous timestamps replaced to keep the output playable")
        for tap in taps:
            tap.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        if sink is not None:
            try:
                sink.close()
            except BaseException:
                pass
        if file_out and os.path.exists(target):
            os.remove(target)
        raise
    finally:
        for name, old in shielded or ():
            if old is not None:
                signal.signal(getattr(signal, name), old)
        # A reader still blocked in a read (a silent network source) keeps its
        # container: the process is ending that run, and closing it under the read could crash.
        if reader is None or reader.stop():
            src.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if old_xfsz is not None:
            signal.signal(signal.SIGXFSZ, old_xfsz)
    result.seconds = lat.seconds = time.perf_counter() - t0
    lat.frames = result.frames_out
    if file_out:
        _put_in_place(target, output, result.frames_out, input_spec)
    return result


def planar_path_fits(src, info, sink_opts: SinkOptions, taps: list) -> bool:
    """Can the frames stay in their YUV 4:2:0 planes from decoder to encoder?"""
    from .io.sinks import resolve_codec
    from .io.sources import AVSource

    # Full-range input (yuvj420p, or color_range JPEG) stays on the BGR path: its planes would
    # reach an encoder that marks them limited range (washed-out blacks, clipped highlights).
    # A tap must say it needs no pictures (needs_pictures = False): an unknown one gets BGR.
    return (isinstance(src, AVSource) and info.pix_fmt == "yuv420p" and not getattr(src, "full_range", True)
            and info.width % 2 == 0 and info.height % 2 == 0
            and resolve_codec(sink_opts)[1] == "yuv420p"
            and all(getattr(t, "needs_pictures", True) is False for t in taps))


def _first_pass(input_spec: str, info, config: StabilizerConfig, source_opts: SourceOptions, live: bool,
                max_frames: int | None, progress: Callable[[int], None] | None):
    """Offline modes: read the whole file once for its motion, and plan every frame's correction."""
    from .smoothing import is_offline, make_smoother

    mode = f"the {config.smoothing.method} smoother" if is_offline(config.smoothing.method) else "--crop auto"
    try:  # a bad setting (l1 without a crop) fails now, not after a pass over the whole file
        make_smoother(config.smoothing, info.fps, (info.width, info.height), config.render.zoom)
    except ValueError as e:
        raise StabError(str(e)) from None
    if live or input_spec == "-" or not os.path.isfile(input_spec):
        raise StabError(f"{info.name or input_spec}: {mode} reads the input twice; give it a file "
                        f"(not a pipe, camera or stream), or use a one-pass smoother (kalman, lag)")
    from dataclasses import replace

    src = open_source(input_spec, replace(source_opts, copy_audio=False, picture="gray"))
    try:
        frames = ((f.image, f.time_s if f.time_s == f.time_s else None) for f in src)
        if max_frames is not None:
            from itertools import islice

            frames = islice(frames, max_frames)
        motion = detect_motion(frames, config, info.fps, progress)
    finally:
        src.close()
    return plan_path(motion, config)


def _put_in_place(partial: str, output: str, frames_out: int, input_spec: str) -> None:
    """Rename the finished partial file onto ``output``; remove it if there is nothing to keep."""
    if frames_out == 0:
        os.remove(partial)
        raise StabError(f"{input_spec}: no frame could be stabilized")
    try:
        os.replace(partial, output)
    except OSError as e:
        os.remove(partial)
        raise StabError(f"{output}: cannot put the finished file in place ({e.strerror or e})") from None
