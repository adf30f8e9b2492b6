"""Run a batch on a Dask distributed cluster: one task per file, paths every worker sees."""

from __future__ import annotations

import time
import uuid

from ..errors import StabError
from .job import REPORT_INTERVAL_S, JobResult, NullObserver, run_job
from .local import _outcome
from .plan import BatchSettings, Job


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
