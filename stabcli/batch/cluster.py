"""Run a batch on a Dask distributed cluster: one task per file, paths every worker sees."""

from __future__ import annotations

import ipaddress
import os
import re
import socket
import time
import uuid

from ..errors import StabError
from .job import REPORT_INTERVAL_S, JobResult, NullObserver, run_job
from .local import ORPHAN_GRACE_S, _outcome, _salvage
from .plan import BatchSettings, Job

#: Seconds a stopped batch waits for the files already running on workers to finalise.
STOP_GRACE_S = ORPHAN_GRACE_S

_HOST = re.compile(r"[A-Za-z0-9_]([A-Za-z0-9_.-]*[A-Za-z0-9_])?")


def check_address(address: str) -> str:
    """The scheduler address ``--cluster`` names, as Dask spells it (``tcp://`` when none is given).

    Raises ValueError with why it cannot be one: Dask itself answers a malformed address
    with a traceback, and only after its connect timeout for a port out of range.
    """
    text = address.strip()
    if not text:
        raise ValueError("an empty address; give the scheduler's, tcp://HOST:PORT")
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    scheme = scheme.lower()
    if scheme not in ("tcp", "tls"):
        raise ValueError(f"{scheme}:// is not a scheduler address stabcli can use; give tcp://HOST:PORT "
                         f"(or tls://HOST:PORT)")
    if scheme == "tls":
        _check_tls_config()
    if any(c in rest for c in "/?#@ "):
        raise ValueError("a scheduler address is HOST:PORT only, e.g. tcp://10.0.0.5:8786")
    if rest.startswith("["):
        end = rest.find("]")
        if end < 0:
            raise ValueError("an IPv6 address without its closing ]; write e.g. tcp://[::1]:8786")
        host, tail = rest[1:end], rest[end + 1:]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ValueError(f"[{host}] is not an IPv6 address") from None
        if tail and not tail.startswith(":"):
            raise ValueError("a scheduler address is HOST:PORT only, e.g. tcp://[::1]:8786")
        shown, port, sep = f"[{host}]", tail[1:], tail[:1]
    else:
        host, sep, port = rest.rpartition(":")
        if not sep:
            host = rest
        elif ":" in host:
            raise ValueError("an IPv6 address goes in brackets: tcp://[::1]:8786")
        if not host or not _HOST.fullmatch(host):
            raise ValueError(f"{host or 'no host'}: not a host name or address; give tcp://HOST:PORT")
        shown = host
    if not sep:
        raise ValueError("no port; give the scheduler's, e.g. tcp://HOST:8786")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"port {port or '(none)'}: not a port number (1-65535)")
    return f"{scheme}://{shown}:{int(port)}"


def _check_tls_config() -> None:
    """tls:// takes its certificates from Dask's configuration (stabcli passes none): refuse it without them."""
    try:
        import dask
    except ImportError:
        return  # said by run_on_cluster: Dask distributed is not installed
    if not dask.config.get("distributed.comm.tls.ca-file", None):
        raise ValueError("tls:// needs the TLS certificates in Dask's configuration (distributed.comm.tls.ca-file, "
                         "client.cert, client.key); stabcli passes none of its own")


def connect(address: str, connect_timeout_s: float = 10.0):
    """A Dask client of the scheduler at ``address`` (checked by :func:`check_address`); StabError if none."""
    try:
        from distributed import Client
    except ImportError:
        raise StabError("--cluster needs Dask distributed: pip install stabcli[cluster]") from None
    try:
        return Client(address, timeout=connect_timeout_s)
    except (OSError, TimeoutError) as e:
        raise StabError(f"{address}: cannot reach the Dask scheduler ({e})") from None
    except Exception as e:  # what Dask raises for a scheduler it cannot talk to (a TLS setup, a handshake)
        raise StabError(f"{address}: cannot connect to the Dask scheduler ({type(e).__name__}: {e})") from None


def worker_count(client) -> int | None:
    """Workers the scheduler has now (None: it would not say)."""
    try:
        return len(client.scheduler_info().get("workers", {}))
    except Exception:
        return None


def _attempts_name(stop_name: str, job: Job) -> str:
    return f"{stop_name}-attempts-{job.index}"


def _attempts(variable) -> list:
    """``(host, pid)`` of each worker process that has taken this file so far ([] for the first)."""
    try:
        return [tuple(a) for a in variable.get(timeout=0)]
    except Exception:  # never set: this is the first attempt
        return []


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        pass
    return True


def _drop_partials(job: Job, pid: int) -> None:
    """Remove what worker ``pid`` had half written of ``job`` (its video and trace partials)."""
    from ..io.target import partial_name

    for path in filter(None, (job.output, job.transforms)):
        try:
            os.unlink(partial_name(path, pid))
        except OSError:
            pass


def _cluster_task(job: Job, settings: BatchSettings, stop_name: str) -> JobResult:
    """One file on a Dask worker; the stop flag is a named distributed.Event, polled at most every 0.25 s.

    The scheduler runs a file again when the worker it was on dies: each attempt notes its host
    and pid in a named Variable, and the next one removes what a dead one half wrote (its partial
    file is named by its pid), which else stayed hidden in the output folder.
    """
    from distributed import Event, Variable

    attempts = Variable(_attempts_name(stop_name, job))
    earlier = _attempts(attempts)
    here = socket.gethostname()
    for host, pid in earlier:
        if host != here or not _alive(pid):  # on another host: the scheduler took that worker for gone
            _drop_partials(job, pid)
    attempts.set(earlier + [(here, os.getpid())])
    stop = Event(stop_name)
    last = [0.0, False]

    def should_stop() -> bool:
        now = time.monotonic()
        if now - last[0] >= REPORT_INTERVAL_S:
            last[0], last[1] = now, stop.is_set()
        return last[1]

    return run_job(job, settings, should_stop=should_stop)


def _started_keys(client) -> set | None:
    """Keys of the tasks the scheduler has handed to a worker (None: it would not say)."""
    try:
        return {str(k) for keys in client.processing().values() for k in keys}
    except Exception:
        return None


def run_on_cluster(jobs: list[Job], settings: BatchSettings, address, observer=None,
                   connect_timeout_s: float = 10.0) -> tuple[list[JobResult], bool]:
    """Run each job as one task on the Dask distributed scheduler at ``address`` (or a connected Client).

    Workers open the same absolute paths as this machine: inputs and outputs
    must be on storage shared under the same path. Workers need stabcli installed.

    A stop signal (Ctrl-C, SIGTERM, SIGHUP...) sets the stop flag every task polls,
    cancels at once the tasks no worker has taken (reported not started: with no
    worker at all, that is every one), and waits at most :data:`STOP_GRACE_S` for the
    running ones to finalise their files. The client is closed on the way out.
    """
    from ..signals import deferred_signals

    observer = observer or NullObserver()
    client = connect(address, connect_timeout_s) if isinstance(address, str) else address
    from distributed import Event, as_completed

    results: dict[int, JobResult] = {}
    asked: list[str] = []  # stop signals received, noted by the handler (raised, they broke no wait)

    def finish(job: Job, result: JobResult) -> None:
        results[job.index] = result
        observer.finished(job.index, result)

    try:
        with deferred_signals(asked.append):
            stop = Event(f"stabcli-stop-{uuid.uuid4().hex}", client=client)
            stop.clear()
            # pure=False: the same file submitted twice (a rerun) is work to do, not a cached result.
            futures = {client.submit(_cluster_task, job, settings, stop.name, pure=False, retries=0,
                                     key=f"stabilize-{job.index}-{uuid.uuid4().hex[:8]}"): job for job in jobs}
            done = as_completed(list(futures))
            deadline = None
            while len(results) < len(jobs):
                if asked and deadline is None:
                    stop.set()  # first: a task that starts from now on sees it before it opens anything
                    deadline = time.monotonic() + STOP_GRACE_S
                    started = _started_keys(client)
                    if started is not None:
                        unstarted = [f for f, j in futures.items() if j.index not in results
                                     and not f.done() and str(f.key) not in started]
                        client.cancel(unstarted)
                        for fut in unstarted:
                            job = futures[fut]
                            finish(job, JobResult(job.index, job.label, job.output, "cancelled"))
                for fut in done.next_batch(block=False) if done.has_ready() else []:
                    job = futures[fut]
                    if job.index not in results:
                        finish(job, _ended(client, fut, job, stop.name))
                if deadline is not None and time.monotonic() > deadline:
                    break
                time.sleep(0.1)
            for fut, job in futures.items():  # still running when the grace ran out
                if job.index not in results:
                    finish(job, JobResult(job.index, job.label, job.output, "interrupted",
                                          message=f"{job.label}: still running on its worker "
                                                  f"{STOP_GRACE_S:g} s after the stop"))
    finally:
        client.close()
    return [results[j.index] for j in jobs], bool(asked)


def _ended(client, fut, job: Job, stop_name: str) -> JobResult:
    """The result of a finished task; its attempts' record dropped (what a dead worker left salvaged first)."""
    from distributed import Variable

    attempts = Variable(_attempts_name(stop_name, job), client=client)
    result = _outcome(fut, job, "Dask worker lost")
    if fut.status == "error":  # not the file's own failure (run_job never raises): the workers died
        kept = "".join(_salvage(job, pid) for _, pid in _attempts(attempts))
        result.message += kept
    try:
        attempts.delete()
    except Exception:
        pass
    return result
