"""Many files in one command: plan the outputs, run them in parallel, report each one.

A batch is a list of :class:`Job` (one input, one output, optional trace and
plot folder), planned up front by :func:`plan_jobs` so that name clashes are
refused before any work. Each job runs :func:`stabcli.job.stabilize_file`
through :func:`run_job`, which never raises: a bad file is a
:class:`JobResult` with ``status="failed"`` and the one-line message, and the
other files go on.

Three runners share that contract:

* :func:`run_local` with ``jobs=1``: in this process, one file after another.
* :func:`run_local` with ``jobs>1``: a pool of *spawned* processes (fork would
  copy OpenCV's and FFmpeg's threads in an undefined state), OpenCV limited
  to one thread per worker so N files do not fight over the cores.
* :func:`run_on_cluster`: one Dask distributed task per file. Paths are sent
  as absolute paths and opened by the workers, so inputs and outputs must be
  on storage every worker sees under the same path (NFS, a cluster file system).

Stopping: workers ignore SIGINT; the runner sets a stop flag instead, which a
running file sees at its next frame (it then finalises its output, as a
single run does on Ctrl-C) and a file not yet started sees before it opens
anything (``status="cancelled"``, no output written).

Progress goes to an *observer* (``started(i, total_frames)``,
``advanced(i, frames_done)``, ``finished(i, result)``); :class:`BatchDisplay`
is the tqdm one used by the CLI, :class:`NullObserver` the default.
"""

from __future__ import annotations

import glob
import os
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

from .config import StabilizerConfig
from .errors import SettingError, StabError
from .io.sinks import SinkOptions
from .progress import advance, bar_label

#: Extensions a folder input is scanned for (lower case, compared case-insensitively).
VIDEO_EXTS = (".mp4", ".mkv", ".mov", ".avi", ".ts", ".webm", ".m4v")

#: An output counts as complete when it is at most this many frames short of
#: the input (or 2 %, whichever is more): container durations are rounded and
#: the last frame's own length is not always counted.
COMPLETE_TOLERANCE_FRAMES = 2

#: Seconds between progress messages from a worker (and between stop-flag
#: checks on a cluster, where each check is a round trip to the scheduler).
REPORT_INTERVAL_S = 0.25


@dataclass(frozen=True)
class Job:
    """One file of a batch. Paths are absolute; ``label`` is the input as the user spelled it."""

    index: int
    input: str
    output: str
    label: str
    transforms: str | None = None  # per-file trace CSV
    plot_dir: str | None = None  # per-file plot folder


@dataclass(frozen=True)
class BatchSettings:
    """What every job of a batch shares (sent to each worker, so it must pickle)."""

    config: StabilizerConfig = field(default_factory=StabilizerConfig)
    sink_opts: SinkOptions = field(default_factory=SinkOptions)
    overwrite: bool = False
    skip_existing: bool = False
    max_frames: int | None = None
    plot_format: str = "png"
    #: cv2.setNumThreads in the worker; None leaves OpenCV's default (all cores)
    cv_threads: int | None = None


@dataclass
class JobResult:
    """How one file went. ``status``: ok, skipped, failed, interrupted or cancelled."""

    index: int
    label: str
    output: str
    status: str
    frames: int = 0
    seconds: float = 0.0
    message: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


# --------------------------------------------------------------------------- planning

def _is_glob(spec: str) -> bool:
    return any(c in spec for c in "*?[")


def _is_video_name(name: str) -> bool:
    # Hidden files include the .NAME.partial.EXT files of runs in progress or killed.
    return not name.startswith(".") and os.path.splitext(name)[1].lower() in VIDEO_EXTS


def expand_inputs(specs: list[str]) -> list[tuple[str, bool]]:
    """Files named by ``specs``: ``(path, named_explicitly)`` in order, duplicates dropped.

    A folder gives its video files (by extension, not recursive, sorted); a
    pattern that is not an existing file is expanded here as well, for shells
    (Windows) and callers (subprocess lists) that do not expand it. A folder or
    pattern that yields no video is an error: it is almost always a typo.
    """
    found: list[tuple[str, bool]] = []
    for spec in specs:
        if os.path.isdir(spec):
            names = sorted(n for n in os.listdir(spec) if _is_video_name(n))
            if not names:
                raise StabError(f"{spec}: no video files in this folder ({' '.join(VIDEO_EXTS)})")
            found += [(os.path.join(spec, n), False) for n in names]
        elif _is_glob(spec) and not os.path.exists(spec):
            paths = sorted(p for p in glob.glob(spec) if os.path.isfile(p) and _is_video_name(os.path.basename(p)))
            if not paths:
                raise StabError(f"{spec}: no video file matches")
            found += [(p, False) for p in paths]
        else:
            found.append((spec, True))  # a missing file fails as that file's own error
    seen, unique = set(), []
    for path, explicit in found:
        key = os.path.abspath(path)
        if key not in seen:
            seen.add(key)
            unique.append((path, explicit))
    return unique


def is_batch(specs: list[str], output: str) -> bool:
    """Batch mode: several inputs, a folder or pattern, or an output that is a folder.

    A lone folder or pattern with ``-o name.ext`` is not a batch: that asks for
    one file, and the single run says why it cannot make one.
    """
    if len(specs) > 1 or output.endswith(("/", os.sep)) or os.path.isdir(output):
        return True
    spec = specs[0]
    many = os.path.isdir(spec) or (_is_glob(spec) and not os.path.exists(spec))
    return many and not os.path.splitext(output)[1]


#: Input extensions whose container cannot hold the default encoder (H.264), and what to write instead.
DEFAULT_EXT_FOR = {".webm": ".mkv"}  # Matroska is WebM's superset; --ext webm --codec libvpx-vp9 keeps WebM


def output_name(input_path: str, suffix: str = "_stab", ext: str | None = None) -> str:
    """``clip.mov`` -> ``clip_stab.mov`` (``clip_stab.mp4`` with ``ext="mp4"``; ``.webm`` -> ``.mkv``)."""
    stem, in_ext = os.path.splitext(os.path.basename(input_path))
    out_ext = ("." + ext.lstrip(".")) if ext else DEFAULT_EXT_FOR.get(in_ext.lower(), in_ext)
    return stem + suffix + out_ext


def plan_jobs(specs: list[str], out_dir: str, suffix: str = "_stab", ext: str | None = None,
              transforms_dir: str | None = None, plot_dir: str | None = None) -> list[Job]:
    """Expand ``specs`` and name every output; refuse two files that would write the same name.

    A file found by a folder scan or a pattern that is itself one of this
    batch's outputs (``stabilize in/ -o in/`` run a second time) is left out
    rather than stabilized again; a file named explicitly is never left out.
    """
    check_output_folder(out_dir)
    inputs = expand_inputs(specs)
    planned = [(path, explicit, os.path.abspath(os.path.join(out_dir, output_name(path, suffix, ext))))
               for path, explicit in inputs]
    for path, _, out in planned:
        if out == os.path.abspath(path):
            raise SettingError(f"{path}: its output would be the file itself (--suffix {suffix!r} into its own "
                               f"folder); give a --suffix or another -o folder")
    outputs = {out for _, _, out in planned}
    jobs: list[Job] = []
    claimed: dict[str, str] = {}
    for path, explicit, out in planned:
        if not explicit and os.path.abspath(path) in outputs:
            continue
        stem = os.path.splitext(os.path.basename(path))[0]
        trace = os.path.abspath(os.path.join(transforms_dir, stem + ".csv")) if transforms_dir else None
        plots = os.path.abspath(os.path.join(plot_dir, stem)) if plot_dir else None
        for name in filter(None, (out, trace, plots)):
            if name in claimed:
                raise StabError(f"{claimed[name]} and {path} would both write {name}; "
                                f"rename one or run them separately")
            claimed[name] = path
        jobs.append(Job(len(jobs), os.path.abspath(path), out, path, trace, plots))
    if not jobs:
        raise StabError(f"{', '.join(specs)}: nothing to stabilize (every video found is an output of this batch)")
    return jobs


def check_output_folder(out_dir: str) -> None:
    """Refuse a file name as a batch's output folder: several inputs into ``-o out.mp4`` would make a folder of it."""
    from .io.encoding import guess_muxer

    if os.path.isdir(out_dir) or out_dir.endswith(("/", os.sep)):
        return
    if os.path.exists(out_dir):
        raise SettingError(f"-o {out_dir}: several inputs need an output folder, and this is a file; "
                           f"give a folder (-o steady/)")
    if os.path.splitext(out_dir)[1] and guess_muxer(out_dir):
        raise SettingError(f"-o {out_dir}: several inputs need an output folder, not a video file name; "
                           f"give a folder (-o steady/), or one input")


# --------------------------------------------------------------------------- resuming

def declared_frames(path: str) -> int | None:
    """Frame count the container declares (sample table, else duration x rate); None if unreadable."""
    import av

    try:
        with av.open(path) as c:
            if not c.streams.video:
                return None
            from .io.sources import pick_video_stream

            v = pick_video_stream(c)[0]  # the stream a run stabilizes
            if v.frames:
                return int(v.frames)
            rate = float(v.average_rate or v.guessed_rate or 0)
            if c.duration and rate:
                return round(c.duration / 1e6 * rate)
            if v.duration and v.time_base and rate:
                return round(float(v.duration * v.time_base) * rate)
            return None
    except (av.error.FFmpegError, OSError, ValueError):
        return None


def playable_frames(path: str) -> int | None:
    """Frames ``path`` really holds: video packets demuxed to the end, the last GOP decoded; None if unreadable.

    A header only says what the file was meant to hold: Matroska writes its
    duration first, so a file cut to a third still declares the whole. The
    packets are counted (reading the file, not decoding it), and the frames
    from the last keyframe on are decoded, so a damaged tail counts for what
    decodes of it.
    """
    import av

    try:
        with av.open(path) as c:
            if not c.streams.video:
                return None
            v = c.streams.video[0]
            count, tail = 0, []
            for packet in c.demux(v):
                if packet.size == 0:
                    continue
                count += 1
                if packet.is_keyframe:
                    tail = []
                tail.append(packet)
            decoded = 0
            for packet in tail:
                try:
                    decoded += len(v.decode(packet))
                except av.error.FFmpegError:
                    pass
            try:
                decoded += len(v.decode(None))
            except av.error.FFmpegError:
                pass
            return count - len(tail) + decoded
    except (av.error.FFmpegError, OSError, ValueError):
        return None


def output_is_complete(input_path: str, output_path: str, max_frames: int | None = None) -> bool:
    """True when ``output_path`` holds a finished stabilization of ``input_path``.

    Finished means: the file's video packets, read to its end with the last
    GOP decoded (:func:`playable_frames`), number the input's declared frame
    count (or ``max_frames``), less a small tolerance. Reading an output
    costs about what copying it would (no decoding but its last GOP); it tells
    a finished file from a truncated one (an MKV cut short still declares its
    whole duration) and from an interrupted run (Ctrl-C finalises a shorter,
    playable file under the target name), but not from a file damaged in the
    middle after it was written. The hidden ``.NAME.partial.EXT`` leftovers
    are never targets.
    """
    if not os.path.isfile(output_path):
        return False
    have = playable_frames(output_path)
    if not have:
        return False
    want = declared_frames(input_path)
    if want is None:
        return True  # the input's length is unknown: a readable video is all we can ask
    if max_frames:
        want = min(want, max_frames)
    return have >= want - max(COMPLETE_TOLERANCE_FRAMES, 0.02 * want)


# --------------------------------------------------------------------------- one job

def _build_taps(job: Job, settings: BatchSettings, overwrite: bool) -> tuple:
    """The job's video target and its taps, every file checked together (:func:`stabcli.io.target.plan_targets`)."""
    from .diagnostics.plots import figure_paths
    from .io.target import plan_targets

    wanted = [("-o", job.output)]
    if job.transforms:
        wanted.append(("--transforms", job.transforms))
    if job.plot_dir:
        os.makedirs(job.plot_dir, exist_ok=True)
        wanted += [("--plot", p) for p in figure_paths(job.plot_dir, settings.plot_format,
                                                        smoother=settings.config.smoothing.method)]
    targets = plan_targets(job.input, wanted, overwrite)
    taps: list = []
    writer = None
    if job.transforms:
        from .diagnostics import TraceWriter

        writer = TraceWriter(targets[1], settings.config)
        taps.append(writer)
    if job.plot_dir:
        from .diagnostics import PlotTap

        taps.append(PlotTap(job.plot_dir, title=os.path.basename(job.input), ext=settings.plot_format,
                            crop_percent=settings.config.render.crop_percent, dump=writer,
                            targets=[t for t in targets if t.role == "--plot"],
                            smoother=settings.config.smoothing.method))
    return targets[0], taps


def run_job(job: Job, settings: BatchSettings, report: Callable[[int, str, int], None] | None = None,
            should_stop: Callable[[], bool] | None = None) -> JobResult:
    """Stabilize one file of a batch; every outcome, failures included, is the returned result.

    Parameters
    ----------
    report : called as ``report(index, "start", total_frames)`` once the input
        is open, then ``report(index, "frames", frames_done)`` at most every
        :data:`REPORT_INTERVAL_S`.
    should_stop : polled before the file starts and as frames are written; once
        it says yes the run stops as on Ctrl-C (output finalised and kept).
    """
    from .job import stabilize_file

    result = JobResult(job.index, job.label, job.output, "ok")
    if should_stop and should_stop():
        result.status = "cancelled"
        return result
    overwrite = settings.overwrite
    if settings.skip_existing and os.path.exists(job.output):
        if output_is_complete(job.input, job.output, settings.max_frames):
            result.status = "skipped"
            result.frames = playable_frames(job.output) or 0
            return result
        overwrite = True  # an interrupted or damaged output of an earlier batch: redo it
    if settings.cv_threads is not None:
        import cv2

        cv2.setNumThreads(settings.cv_threads)

    last = [0.0]

    def progress(n: int) -> None:
        now = time.monotonic()
        if now - last[0] < REPORT_INTERVAL_S:
            return
        last[0] = now
        if report:
            report(job.index, "frames", n)

    def on_start(info) -> None:
        if report:
            total = info.frame_count or 0
            report(job.index, "start", min(total, settings.max_frames) if settings.max_frames and total else total)

    try:
        target, taps = _build_taps(job, settings, overwrite)
        run = stabilize_file(job.input, target, settings.config, settings.sink_opts, overwrite=overwrite,
                             progress=progress, on_start=on_start, max_frames=settings.max_frames, taps=taps,
                             live=False, should_stop=should_stop)
    except StabError as e:
        return _failed(result, str(e), job)
    except MemoryError:
        return _failed(result, "out of memory", job)
    except OSError as e:
        return _failed(result, f"{getattr(e, 'filename', None) or job.label}: {e.strerror or e}", job)
    except Exception as e:  # one file's bug must not end the batch; it is reported with its type
        return _failed(result, f"internal error (please report it): {type(e).__name__}: {e}", job)
    result.frames, result.seconds, result.warnings = run.frames_out, run.seconds, list(run.warnings)
    if run.interrupted:
        result.status = "interrupted"
    elif run.tap_errors:  # the video is complete; a trace or a figure is not
        _failed(result, "; ".join(run.tap_errors), job)
    if report:
        report(job.index, "frames", run.frames_out)
    return result


def _failed(result: JobResult, message: str, job: Job) -> JobResult:
    """Mark ``result`` failed with a one-line message that names the file as the user spelled it."""
    message = " ".join(message.split()).replace(job.input, job.label)
    if job.label not in message:  # encoder and container errors name no file
        message = f"{job.label}: {message}"
    result.status = "failed"
    result.message = message
    return result


# --------------------------------------------------------------------------- runners

class NullObserver:
    """Progress observer that shows nothing (the library default)."""

    def started(self, index: int, total_frames: int) -> None: ...

    def advanced(self, index: int, frames_done: int) -> None: ...

    def finished(self, index: int, result: JobResult) -> None: ...


# Worker-process globals, set once per process by _init_worker.
_STOP = None
_QUEUE = None
_ORPHANED = None  # threading.Event: the batch process died (see _die_with_parent)
_BUSY = None  # threading.Event: a file is being stabilized
_PPID = 0  # the batch process
#: Seconds an orphaned worker lets its running file finalise before it exits.
ORPHAN_GRACE_S = 30.0


def _die_with_parent() -> None:
    """A worker never outlives the batch process, however that process ends (SIGKILL included).

    Linux sends the worker SIGTERM the moment its parent dies (PR_SET_PDEATHSIG),
    which a running file takes as a clean stop (finalised and kept). A worker
    left waiting for its next task would then wait for ever (other workers hold
    the task pipe open), so a watchdog thread also notices the new parent:
    it stops the running file as the batch's stop flag would, lets it finish
    (at most :data:`ORPHAN_GRACE_S`), and ends the process.
    """
    import signal
    import sys
    import threading

    ppid = os.getppid()
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(0.2)
        _ORPHANED.set()
        deadline = time.monotonic() + ORPHAN_GRACE_S
        while _BUSY.is_set() and time.monotonic() < deadline:
            time.sleep(0.1)
        os._exit(1)

    threading.Thread(target=watch, name="stabcli-orphan-watch", daemon=True).start()


def _orphaned() -> bool:
    """The batch process is gone (asked directly too: the watchdog looks only every 0.2 s)."""
    return _ORPHANED.is_set() or os.getppid() != _PPID


def _init_worker(stop, queue) -> None:
    import signal
    import threading

    global _STOP, _QUEUE, _ORPHANED, _BUSY, _PPID
    _STOP, _QUEUE, _PPID = stop, queue, os.getppid()
    _ORPHANED, _BUSY = threading.Event(), threading.Event()
    # Ctrl-C, a closed terminal (SIGHUP) and Ctrl-\ reach the whole process group; the parent
    # turns them into the stop flag, so an idle worker is not killed mid-handshake and a busy
    # one finalises its file instead of dying. SIGTERM stays: it is how the parent's death
    # reaches a worker (_die_with_parent), and a run treats it as a clean stop.
    for name in ("SIGINT", "SIGHUP", "SIGQUIT"):
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    _die_with_parent()


def _pool_task(job: Job, settings: BatchSettings) -> JobResult:
    _BUSY.set()
    try:
        return run_job(job, settings, report=lambda i, kind, n: _QUEUE.put((i, kind, n)),
                       should_stop=lambda: _STOP.is_set() or _orphaned())
    finally:
        _BUSY.clear()


def _drain(queue, observer, timeout: float) -> None:
    import queue as queue_mod

    try:
        item = queue.get(timeout=timeout)
        while True:
            index, kind, n = item
            (observer.started if kind == "start" else observer.advanced)(index, n)
            item = queue.get_nowait()
    except queue_mod.Empty:
        pass


def run_local(jobs: list[Job], settings: BatchSettings, n_jobs: int | None = None,
              observer=None) -> tuple[list[JobResult], bool]:
    """Run ``jobs`` on this machine, ``n_jobs`` files at a time (default: one per core).

    Returns the results in job order and whether the batch was interrupted.
    """
    observer = observer or NullObserver()
    n_jobs = max(1, min(n_jobs or os.cpu_count() or 1, len(jobs)))
    if n_jobs == 1:
        return _run_in_process(jobs, settings, observer)
    import concurrent.futures as cf
    import multiprocessing as mp
    from dataclasses import replace

    settings = replace(settings, cv_threads=1 if settings.cv_threads is None else settings.cv_threads)
    ctx = mp.get_context("spawn")
    stop, queue = ctx.Event(), ctx.Queue()
    results: dict[int, JobResult] = {}
    interrupted = False
    from .signals import stop_on_signals

    # SIGTERM and SIGHUP to the batch stop it as Ctrl-C does (stabcli.signals): the flag is set,
    # queued files are cancelled, running ones finalise, and the pool is waited for.
    with stop_on_signals(), cf.ProcessPoolExecutor(n_jobs, mp_context=ctx, initializer=_init_worker,
                                                   initargs=(stop, queue)) as pool:
        pending = {}
        try:
            for job in jobs:
                pending[pool.submit(_pool_task, job, settings)] = job
        except KeyboardInterrupt:
            interrupted = True
            stop.set()
        while pending:
            try:
                _drain(queue, observer, 0.1)
                for fut in [f for f in pending if f.done()]:
                    job = pending.pop(fut)
                    results[job.index] = _outcome(fut, job, "worker process died")
                    observer.finished(job.index, results[job.index])
            except KeyboardInterrupt:
                # Not-started files see the flag and return at once; running ones finalise.
                interrupted = True
                stop.set()
    return [results[j.index] for j in jobs], interrupted


def _run_in_process(jobs, settings, observer) -> tuple[list[JobResult], bool]:
    results: list[JobResult] = []

    def report(i, kind, n):
        (observer.started if kind == "start" else observer.advanced)(i, n)

    for job in jobs:
        if results and results[-1].status == "interrupted":
            res = JobResult(job.index, job.label, job.output, "cancelled")
        else:
            try:
                res = run_job(job, settings, report=report)
            except KeyboardInterrupt:  # between two files, or in an input's open
                res = JobResult(job.index, job.label, job.output, "interrupted")
        results.append(res)
        observer.finished(job.index, res)
    return results, any(r.status == "interrupted" for r in results)


def _outcome(fut, job: Job, lost: str) -> JobResult:
    try:
        return fut.result()
    except Exception as e:  # the worker itself died (crash, OOM kill), not the file's own error
        return _failed(JobResult(job.index, job.label, job.output, "failed"), f"{lost} ({type(e).__name__}: {e})",
                       job)


def _cluster_task(job: Job, settings: BatchSettings, stop_name: str) -> JobResult:
    """One file on a Dask worker; the stop flag is a named distributed.Event, polled at most every 0.25 s."""
    from distributed import Event

    stop = Event(stop_name)
    last = [0.0, False]

    def should_stop() -> bool:
        now = time.monotonic()
        if now - last[0] >= REPORT_INTERVAL_S:
            last[0], last[1] = now, stop.is_set()
        return last[1]

    return run_job(job, settings, should_stop=should_stop)


def run_on_cluster(jobs: list[Job], settings: BatchSettings, address: str, observer=None,
                   connect_timeout_s: float = 10.0) -> tuple[list[JobResult], bool]:
    """Run each job as one task on the Dask distributed scheduler at ``address``.

    Workers open the same absolute paths as this machine: inputs and outputs
    must be on storage shared under the same path. Workers need stabcli installed.
    """
    try:
        from distributed import Client, Event, as_completed
    except ImportError:
        raise StabError("--cluster needs Dask distributed: pip install stabcli[cluster]") from None
    observer = observer or NullObserver()
    try:
        client = Client(address, timeout=connect_timeout_s)
    except (OSError, TimeoutError) as e:
        raise StabError(f"{address}: cannot reach the Dask scheduler ({e})") from None
    results: dict[int, JobResult] = {}
    interrupted = False
    try:
        stop = Event(f"stabcli-stop-{uuid.uuid4().hex}", client=client)
        stop.clear()
        # pure=False: the same file submitted twice (a rerun) is work to do, not a cached result.
        futures = {client.submit(_cluster_task, job, settings, stop.name, pure=False, retries=0,
                                 key=f"stabilize-{job.index}-{uuid.uuid4().hex[:8]}"): job for job in jobs}
        remaining = as_completed(list(futures))
        while len(results) < len(jobs):
            try:
                for fut in remaining:
                    job = futures[fut]
                    results[job.index] = _outcome(fut, job, "Dask worker lost")
                    observer.finished(job.index, results[job.index])
            except KeyboardInterrupt:
                interrupted = True
                stop.set()
    finally:
        client.close()
    return [results[j.index] for j in jobs], interrupted


# --------------------------------------------------------------------------- reporting

class BatchDisplay:
    """tqdm on stderr: an overall bar (files done) and one line per running file.

    Bars for running files take the free line nearest the top, so at most
    ``jobs`` file lines show at once.
    """

    def __init__(self, jobs: list[Job], file=None):
        import sys

        from tqdm import tqdm

        self._tqdm = tqdm
        self._file = file or sys.stderr
        self._labels = {j.index: bar_label(j.label) for j in jobs}
        self._bars: dict[int, object] = {}
        self._free: list[int] = []
        self.overall = tqdm(total=len(jobs), unit="file", desc="batch", position=0, file=self._file,
                            dynamic_ncols=True, mininterval=0.5)

    def _line(self) -> int:
        if self._free:
            self._free.sort()
            return self._free.pop(0)
        return len(self._bars) + 1

    def started(self, index: int, total_frames: int) -> None:
        if index not in self._bars:
            self._bars[index] = self._tqdm(total=total_frames or None, unit="frame", desc=self._labels[index],
                                           position=self._line(), leave=False, file=self._file,
                                           dynamic_ncols=True, mininterval=0.5)

    def advanced(self, index: int, frames_done: int) -> None:
        bar = self._bars.get(index)
        if bar is not None:
            advance(bar, frames_done)

    def finished(self, index: int, result: JobResult) -> None:
        bar = self._bars.pop(index, None)
        if bar is not None:
            self._free.append(bar.pos if bar.pos >= 0 else -bar.pos)
            bar.close()
        advance(self.overall, self.overall.n + 1)  # the last file's step is drawn once, by close()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self.overall.close()


def status_text(r: JobResult) -> str:
    if r.status == "failed":
        return f"FAILED: {r.message}"
    if r.status == "interrupted":
        return f"interrupted ({r.frames} frames kept)"
    if r.status == "skipped":
        return "skipped (already complete)"
    if r.status == "cancelled":
        return "not started"
    return "ok"


def summary_table(results: list[JobResult]) -> list[str]:
    """The end-of-batch table as lines: file, frames, fps, status (with the error message)."""
    width = max([4] + [len(r.label) for r in results])
    lines = [f"{'file':<{width}}  {'frames':>6}  {'fps':>6}  status"]
    for r in results:
        frames = str(r.frames) if r.frames or r.status in ("ok", "interrupted") else "-"
        fps = f"{r.fps:.1f}" if r.seconds > 0 else "-"
        lines.append(f"{r.label:<{width}}  {frames:>6}  {fps:>6}  {status_text(r)}")
    return lines


def totals_line(results: list[JobResult], seconds: float) -> str:
    counts: dict[str, int] = {}
    for r in results:
        counts[r.status] = counts.get(r.status, 0) + 1
    order = [("ok", "done"), ("skipped", "skipped"), ("failed", "failed"), ("interrupted", "interrupted"),
             ("cancelled", "not started")]
    parts = [f"{counts[k]} {word}" for k, word in order if counts.get(k)]
    frames = sum(r.frames for r in results if r.status in ("ok", "interrupted"))
    return f"{len(results)} files: {', '.join(parts)}; {frames} frames in {seconds:.1f} s"
