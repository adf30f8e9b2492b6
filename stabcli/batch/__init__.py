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
``advanced(i, frames_done)``, ``finished(i, result)``): the command line's
is :class:`stabcli.cli.display.BatchDisplay` (tqdm), :class:`NullObserver` the default.
"""

from .cluster import check_address, connect, run_on_cluster, worker_count
from .job import JobResult, NullObserver, run_job
from .local import run_local
from .plan import VIDEO_EXTS, BatchSettings, Job, expand_inputs, is_batch, output_name, plan_jobs
from .resume import declared_frames, output_is_complete, playable_frames

__all__ = ["BatchSettings", "Job", "JobResult", "NullObserver", "VIDEO_EXTS", "declared_frames", "expand_inputs",
           "is_batch", "output_is_complete", "output_name", "plan_jobs", "playable_frames", "run_job", "run_local",
           "run_on_cluster", "check_address", "connect", "worker_count"]
