"""``stabilize`` with several inputs: plan the jobs, run them here or on a cluster, print the table."""

from __future__ import annotations

import os

from ..entry import say
from ..errors import StabError
from .common import QuietStderr, fail
from .display import BatchDisplay, summary_table, totals_line
from .outputs import check_outputs


def run_batch(inputs, output, settings, transforms, plot_dir, suffix, out_ext, n_jobs, cluster, quiet,
              given=frozenset()) -> int:
    """Batch mode: plan, run (here or on a cluster), print the table; the exit code.

    0 all done or skipped; 1 any file failed (or was stopped alone); 2 a setting that cannot work; 130 interrupted.
    """
    import time

    from .. import batch
    from ..errors import SettingError

    try:
        jobs = batch.plan_jobs(inputs, output, suffix, out_ext, transforms, plot_dir, settings.skip_existing)
    except SettingError as e:
        fail(str(e), 2)
    except StabError as e:
        fail(str(e))
    # One try per container the batch writes (the inputs' own extensions, or --ext).
    by_ext = {os.path.splitext(j.output)[1].lower(): j.output for j in jobs}
    check_outputs([(f"--ext {out_ext}" if out_ext else f"{path}", path, None) for path in by_ext.values()],
                  settings.sink_opts, given, quiet)
    # The scheduler before any folder is made: one that cannot be reached leaves nothing behind.
    client = None
    if cluster:
        try:
            client = batch.connect(cluster)
        except StabError as e:
            fail(str(e))
        if batch.worker_count(client) == 0:
            # Said, not refused: an adaptive or queued cluster gets its workers after the client connects.
            say(f"stabilize: the cluster at {cluster} has no workers yet; waiting for one (Ctrl-C stops)")
    try:
        for folder in filter(None, (output, transforms, plot_dir)):
            os.makedirs(folder, exist_ok=True)
    except (StabError, OSError) as e:
        if client is not None:
            client.close()
        if isinstance(e, StabError):
            fail(str(e))
        fail(f"{e.filename or output}: {e.strerror or e}")
    display = None if quiet else BatchDisplay(jobs, file=QuietStderr())
    t0 = time.perf_counter()
    try:
        if client is not None:
            results, interrupted = batch.run_on_cluster(jobs, settings, client, observer=display)
        else:
            results, interrupted = batch.run_local(jobs, settings, n_jobs, observer=display)
    except StabError as e:
        fail(str(e), bar=display.overall if display else None)
    finally:
        if display is not None:
            display.close()
    seconds = time.perf_counter() - t0
    for r in results:
        for warning in r.warnings:
            say(f"stabilize: warning: {warning}")
    if quiet:
        # Failures are not progress chatter: named even with -q.
        for r in results:
            if r.status == "failed":
                say(f"stabilize: error: {r.message}")
    else:
        for line in summary_table(results):
            say(line)
        say(f"stabilize: {totals_line(results, seconds)}; wrote {output}")
    if interrupted:
        return 130
    # A file interrupted while the batch went on (its worker was sent SIGTERM) is not done either.
    return 1 if any(r.status in ("failed", "interrupted") for r in results) else 0
