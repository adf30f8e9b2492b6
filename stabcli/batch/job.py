"""One file of a batch: run it, never raise; a bad file is a :class:`JobResult` with its one-line message."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ..errors import failure_line
from .plan import BatchSettings, Job
from .resume import is_video_file, output_is_complete, playable_frames

#: Seconds between progress messages from a worker (and between stop-flag
#: checks on a cluster, where each check is a round trip to the scheduler).
REPORT_INTERVAL_S = 0.25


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


def _build_taps(job: Job, settings: BatchSettings, overwrite: bool) -> tuple:
    """The job's video target and its taps, every file checked together (:func:`stabcli.io.target.plan_targets`).

    Every FIFO among them, the video's too, is opened now, as a single run opens them: one nobody
    reads fails this file within ``--stall-timeout``, before it starts. Should the taps fail to
    be made, the FIFOs are closed again: the batch goes on, and their readers would wait for its end.
    """
    from ..diagnostics.files import diagnostics_wanted, make_taps, title_of
    from ..io.target import open_fifos, plan_targets

    wanted = diagnostics_wanted(settings.config, job.transforms, job.plot_dir, settings.plot_format)
    if job.plot_dir:
        os.makedirs(job.plot_dir, exist_ok=True)
    targets = plan_targets(job.input, [("-o", job.output)] + wanted, overwrite)
    open_fifos(targets, settings.stall_timeout_s)
    try:
        taps = make_taps(targets[1:], settings.config, title_of(job.input), job.plot_dir, settings.plot_format)
    except BaseException:
        for t in targets:
            t.release()
        raise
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
    from ..job import stabilize_file

    result = JobResult(job.index, job.label, job.output, "ok")
    if should_stop and should_stop():
        result.status = "cancelled"
        return result
    overwrite = settings.overwrite
    if settings.skip_existing and os.path.lexists(job.output):
        from ..io.target import same_file

        if same_file(job.input, job.output):  # a link to the input is no finished output of it
            return _failed(result, f"{job.output}: output is the input file; choose another name", job)
        if output_is_complete(job.input, job.output, settings.max_frames):
            result.status = "skipped"
            result.frames = playable_frames(job.output) or 0
            return result
        # A shorter or cut-short video is what an interrupted or crashed run leaves under the
        # output's name: redo it. Anything else there (notes, another kind of file) is nobody's
        # output of ours, and is replaced with -y only, as without --skip-existing.
        overwrite = overwrite or is_video_file(job.output)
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
                             live=False, should_stop=should_stop, stall_timeout_s=settings.stall_timeout_s)
    except Exception as e:  # one file's failure (a bug too) must not end the batch: its one line
        return _failed(result, failure_line(e, job.label)[0], job)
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


class NullObserver:
    """Progress observer that shows nothing (the library default)."""

    def started(self, index: int, total_frames: int) -> None: ...

    def advanced(self, index: int, frames_done: int) -> None: ...

    def finished(self, index: int, result: JobResult) -> None: ...
