"""Run a batch on this machine: in this process, or a pool of spawned worker processes.

Workers ignore SIGINT and die with their parent; the runner stops them
through a shared flag that a running file sees at its next frame. A worker
sent SIGTERM (how the batch process's death reaches it) finalises the file it
is on and starts no other. Each worker gets one file at a time on its own
pipe, so a worker that dies costs only the file it was on (not the pool, as
with concurrent.futures, whose pool breaks and fails every file with it).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field

from .job import JobResult, NullObserver, _failed, run_job
from .plan import BatchSettings, Job


@dataclass
class _Worker:
    """What a pool worker process knows, set once by :func:`_init_worker` (a process has one)."""

    stop: object  # multiprocessing Event: the batch asks every file to stop
    queue: object  # multiprocessing Queue: progress reports to the batch process
    ppid: int  # the batch process
    #: the batch process is dying or gone (or this worker was sent SIGTERM): no file starts, the process ends.
    #: A plain flag, not a threading.Event: the SIGTERM handler sets it, and a handler that took the Event's
    #: lock while the main thread held it (setting it too) would wait for itself for ever.
    orphaned: bool = False
    busy: threading.Event = field(default_factory=threading.Event)  # a file is being stabilized or reported


_WORKER: _Worker | None = None


#: Seconds an orphaned worker lets its running file finalise before it exits.
ORPHAN_GRACE_S = 30.0


def _die_with_parent() -> None:
    """A worker never outlives the batch process, however that process ends (SIGKILL included).

    Linux sends the worker SIGTERM when its parent dies (PR_SET_PDEATHSIG),
    which a running file takes as a clean stop (finalised and kept) and which
    marks the worker orphaned (:func:`_pool_task`, :func:`_on_sigterm`): it
    starts no other file. A worker left waiting for its next task would then
    wait for ever (other workers hold the task pipe open), so a watchdog thread
    ends the process once it is orphaned, by that signal or by a new parent:
    it lets the running file finish (at most :data:`ORPHAN_GRACE_S`), then exits.

    The signal comes when the *thread* that spawned the worker ends, which under
    SIGKILL can be a while before the last thread of the batch process has: the
    batch process is then still the worker's parent (``getppid`` unchanged), so
    the signal itself, not the parent's pid, has to say that the batch is over.
    """
    import signal
    import sys

    w = _WORKER
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    def watch() -> None:
        # _orphaned() asks the parent's pid too: the batch may have died before the prctl, and no signal comes then.
        while not _orphaned():
            time.sleep(0.2)
        w.orphaned = True
        deadline = time.monotonic() + ORPHAN_GRACE_S
        while w.busy.is_set() and time.monotonic() < deadline:
            time.sleep(0.1)
        os._exit(1)

    threading.Thread(target=watch, name="stabcli-orphan-watch", daemon=True).start()


def _orphaned() -> bool:
    """The batch process is dying or gone (asked directly too: the watchdog looks only every 0.2 s)."""
    return _WORKER.orphaned or os.getppid() != _WORKER.ppid


def _on_sigterm(signum, frame) -> None:
    """SIGTERM between files (a run has its own handler): the batch is over for this worker.

    Only noted, never raised: raised, it could cut a step in two (a partial file
    probed but not yet removed); the file about to start sees the note and is
    cancelled, and the watchdog ends the idle process. Nothing here may take a lock
    the interrupted main thread could hold.
    """
    _WORKER.orphaned = True


def _init_worker(stop, queue, ppid: int) -> None:
    """Set up a pool worker; ``ppid`` is the batch process's pid, as the batch process saw it.

    Asked here, ``os.getppid()`` would give the pid of whoever adopted the
    worker if the batch process died while it was starting.
    """
    import signal

    global _WORKER
    _WORKER = _Worker(stop, queue, ppid)
    # Ctrl-C, a closed terminal (SIGHUP) and Ctrl-\ reach the whole process group; the parent
    # turns them into the stop flag, so an idle worker is not killed mid-handshake and a busy
    # one finalises its file instead of dying. SIGTERM is how the parent's death reaches a
    # worker (_die_with_parent): a run treats it as a clean stop, and between files it is noted,
    # not obeyed at once, so it never kills the worker halfway through starting a file.
    for name in ("SIGINT", "SIGHUP", "SIGQUIT"):
        signal.signal(getattr(signal, name), signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    _die_with_parent()


def _run_one(job: Job, settings: BatchSettings) -> JobResult:
    """Run one file in a pool worker; a file stopped by anything but the batch's stop flag ends the worker."""
    w = _WORKER
    try:
        # Orphaned first: a dead batch process may hold the lock of the shared stop flag.
        result = run_job(job, settings, report=lambda i, kind, n: w.queue.put((i, kind, n)),
                         should_stop=lambda: _orphaned() or w.stop.is_set())
    except KeyboardInterrupt:  # a signal before the file's first frame: nothing written
        result = JobResult(job.index, job.label, job.output, "interrupted")
    return result


def _serve(conn, settings: BatchSettings, stop, queue, ppid: int) -> None:
    """A pool worker's life: take a file from ``conn``, send back its result, until told to end.

    Busy until the result is sent: the watchdog of an orphaned worker must not end the
    process between a finished file and its report (the batch would call it lost).
    """
    _init_worker(stop, queue, ppid)
    w = _WORKER
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):  # the batch process is gone
            break
        if job is None:
            break
        w.busy.set()
        try:
            if w.orphaned:  # SIGTERM came before this file: handed back unstarted, for another worker
                conn.send((JobResult(job.index, job.label, job.output, "cancelled"), False))
                break
            result = _run_one(job, settings)
            # Not the batch's flag, so the batch died or this worker was sent SIGTERM (a run takes
            # it over from _on_sigterm): either way no other file may start in this process.
            if result.status == "interrupted" and (_orphaned() or not w.stop.is_set()):
                w.orphaned = True
            conn.send((result, not w.orphaned))  # False: this worker ends, send it nothing more
        except (BrokenPipeError, EOFError, OSError):
            break
        finally:
            w.busy.clear()
        if w.orphaned:
            break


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


@dataclass
class _Slot:
    """One worker process as the batch sees it: its pipe, and the file it is on (None: idle)."""

    process: object
    conn: object
    job: Job | None = None
    ending: bool = False  # it said it ends (sent SIGTERM): it gets no more files


#: Times a file whose worker died before the file started is handed to another worker.
UNSTARTED_RETRIES = 1


def _result(conn) -> tuple[JobResult | None, bool]:
    """``(result, more)`` a worker has sent: its file's result (None: none yet, or the worker is
    gone) and whether it takes another file."""
    try:
        return conn.recv() if conn.poll() else (None, True)
    except (EOFError, OSError):
        return None, False


def _death(process) -> str:
    """Why a worker process ended, for the line of the file it was on."""
    from ..signals import signal_name

    code = process.exitcode
    if code is not None and code < 0:
        hint = "; out of memory?" if signal_name(-code) == "SIGKILL" else ""
        return f"worker process died (killed by {signal_name(-code)}{hint})"
    return f"worker process died (exit code {code})"


def _salvage(job: Job, pid: int, keep: bool = True) -> str:
    """What worker ``pid``, killed, left of ``job``; the end of the file's failure line.

    A streamed container (Matroska, MPEG-TS) cut by the kill plays as far as it was written: it is
    put in place, never over a file. What does not play (an MP4 has no index until it is closed)
    and the half-written trace are removed, not left hidden in the folder.
    """
    from ..io.target import partial_name
    from .resume import playable_frames

    kept = ""
    for path in filter(None, (job.output, job.transforms)):
        partial = partial_name(path, pid)
        if not os.path.isfile(partial):
            continue
        frames = playable_frames(partial) if keep and path == job.output else None
        if frames:
            try:
                os.link(partial, path)  # fails if a file has that name: nothing is replaced
            except OSError:
                return f"; {frames} frames kept in {partial}"
            kept = f"; {frames} frames kept"
        try:
            os.unlink(partial)
        except OSError:
            pass
    return kept


def run_local(jobs: list[Job], settings: BatchSettings, n_jobs: int | None = None,
              observer=None) -> tuple[list[JobResult], bool]:
    """Run ``jobs`` on this machine, ``n_jobs`` files at a time (default: one per core).

    Returns the results in job order and whether the batch was interrupted.

    A worker that dies (the kernel's OOM killer, a crash, a signal sent to it alone)
    costs the file it was on, never the others: the batch hands files out one at a
    time on each worker's own pipe, so it knows which file a dead worker held, and
    starts another worker for the files still to do.
    """
    observer = observer or NullObserver()
    n_jobs = max(1, min(n_jobs or os.cpu_count() or 1, len(jobs)))
    if n_jobs == 1:
        return _run_in_process(jobs, settings, observer)
    import multiprocessing as mp
    from collections import deque
    from dataclasses import replace
    from multiprocessing.connection import wait

    from ..signals import deferred_signals

    settings = replace(settings, cv_threads=1 if settings.cv_threads is None else settings.cv_threads)
    ctx = mp.get_context("spawn")
    stop, queue = ctx.Event(), ctx.Queue()
    todo = deque(jobs)
    results: dict[int, JobResult] = {}
    slots: list[_Slot] = []
    asked: list[str] = []  # the stop signals received, noted by the handler (it may not take a lock)
    started: set[int] = set()  # files a worker has opened (its "start" report)
    retries = {j.index: UNSTARTED_RETRIES for j in jobs}

    class Seen:  # notes each file's start on its way to the observer
        def started(self, index, total):
            started.add(index)
            observer.started(index, total)

        def advanced(self, index, n):
            observer.advanced(index, n)
    seen = Seen()

    def finish(job: Job, result: JobResult) -> None:
        results[job.index] = result
        observer.finished(job.index, result)

    def spawn() -> _Slot:
        mine, theirs = ctx.Pipe()
        p = ctx.Process(target=_serve, args=(theirs, settings, stop, queue, os.getpid()), daemon=True)
        p.start()
        theirs.close()
        return _Slot(p, mine)

    # Ctrl-C, SIGTERM, SIGHUP... to the batch stop it (stabcli.signals): the flag is set, files
    # not yet handed out are cancelled, running ones finalise, and the workers are waited for.
    # Noted, not raised: raised, a stop could fall between a worker's result and its record.
    stop_at = None  # when the batch was told to stop
    with deferred_signals(asked.append):
        try:
            while todo or any(s.job for s in slots):
                if asked and not stop.is_set():
                    stop.set()
                if stop.is_set():
                    stop_at = stop_at or time.monotonic()
                    if len(asked) > 1 or time.monotonic() - stop_at > ORPHAN_GRACE_S:
                        # A file that never looks at the flag (blocked opening a FIFO with no writer, a
                        # stalled source) would hold the stop for ever: a second signal, or the grace, ends it.
                        for slot in slots:
                            if slot.job is not None and slot.process.is_alive():
                                slot.process.kill()
                    while todo:
                        job = todo.popleft()
                        finish(job, JobResult(job.index, job.label, job.output, "cancelled"))
                while todo and sum(not s.ending for s in slots) < n_jobs:
                    slots.append(spawn())
                for slot in slots:
                    if slot.job is None and not slot.ending and todo:
                        slot.job = todo.popleft()
                        try:
                            slot.conn.send(slot.job)
                        except OSError:  # it died idle: the file goes to the next worker
                            todo.appendleft(slot.job)
                            slot.job = None
                wait([s.conn for s in slots] + [s.process.sentinel for s in slots], timeout=0.1)
                _drain(queue, seen, 0)
                for slot in list(slots):
                    dead = not slot.process.is_alive()  # asked first: a result sent before its end is in the pipe
                    result, more = _result(slot.conn)
                    slot.ending = slot.ending or not more
                    if result is not None and slot.job is not None:
                        job, slot.job = slot.job, None
                        if result.status == "cancelled" and not stop.is_set():
                            todo.appendleft(job)  # a worker sent SIGTERM as it took the file: not the batch's stop
                        else:
                            finish(job, result)
                    if dead:
                        slot.process.join()
                        slots.remove(slot)
                        job, slot.job = slot.job, None
                        if job is None:
                            continue
                        _drain(queue, seen, 0)
                        if stop.is_set():
                            why = "stopped: its worker did not end within the stop's grace (ended now)"
                            late = _failed(JobResult(job.index, job.label, job.output, "interrupted"),
                                           why + _salvage(job, slot.process.pid), job)
                            late.status = "interrupted"  # the batch's stop, not the file's failure
                            finish(job, late)
                        elif job.index not in started and retries[job.index] > 0:
                            # Died before the file was opened (a stop signal as it took it, say): the file
                            # itself had no part in it, once. Twice, it may have: then it fails.
                            retries[job.index] -= 1
                            _salvage(job, slot.process.pid, keep=False)
                            todo.appendleft(job)
                        else:
                            lost = _death(slot.process) + _salvage(job, slot.process.pid)
                            finish(job, _failed(JobResult(job.index, job.label, job.output, "failed"), lost, job))
        finally:
            stop.set()  # on the way out by an error too: running files finalise rather than run on
            for slot in slots:
                try:
                    slot.conn.send(None)
                except OSError:
                    pass
            for slot in slots:
                slot.process.join(ORPHAN_GRACE_S)
                if slot.process.is_alive():
                    slot.process.kill()
    _drain(queue, seen, 0)
    return [results[j.index] for j in jobs], bool(asked)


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
