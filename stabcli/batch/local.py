"""Run a batch on this machine: in this process, or a pool of spawned worker processes.

Workers ignore SIGINT and die with their parent; the runner stops them
through a shared flag that a running file sees at its next frame. A worker
sent SIGTERM (how the batch process's death reaches it) finalises the file it
is on and starts no other.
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
    busy: threading.Event = field(default_factory=threading.Event)  # a file is being stabilized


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


def _pool_task(job: Job, settings: BatchSettings) -> JobResult:
    """Run one file in a pool worker; a file stopped by anything but the batch's stop flag ends the worker."""
    w = _WORKER
    w.busy.set()
    try:
        # Orphaned first: a dead batch process may hold the lock of the shared stop flag.
        result = run_job(job, settings, report=lambda i, kind, n: w.queue.put((i, kind, n)),
                         should_stop=lambda: _orphaned() or w.stop.is_set())
    except KeyboardInterrupt:  # a signal before the file's first frame: nothing written
        result = JobResult(job.index, job.label, job.output, "interrupted")
    finally:
        w.busy.clear()
    if result.status == "interrupted" and (_orphaned() or not w.stop.is_set()):
        # Not the batch's flag, so the batch died or this worker was sent SIGTERM (a run takes
        # it over from _on_sigterm): either way no other file may start here.
        w.orphaned = True
    return result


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
    from ..signals import stop_on_signals

    # SIGTERM and SIGHUP to the batch stop it as Ctrl-C does (stabcli.signals): the flag is set,
    # queued files are cancelled, running ones finalise, and the pool is waited for.
    with stop_on_signals(), cf.ProcessPoolExecutor(n_jobs, mp_context=ctx, initializer=_init_worker,
                                                   initargs=(stop, queue, os.getpid())) as pool:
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
