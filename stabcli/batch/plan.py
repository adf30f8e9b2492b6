"""Plan a batch: the inputs (files, folders, patterns) and, for each, its output and diagnostics paths.

Name clashes and unusable folders are refused here, before any work.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass, field, replace

from ..config import StabilizerConfig
from ..errors import SettingError, StabError
from ..io.sinks import SinkOptions
from ..io.writer import STALL_TIMEOUT_S

#: Extensions a folder input is scanned for (lower case, compared case-insensitively).
VIDEO_EXTS = (".mp4", ".mkv", ".mov", ".avi", ".ts", ".webm", ".m4v")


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
    #: ``--stall-timeout``: seconds an output FIFO may wait for its reader, and any output a stalled
    #: reader may take no data, before the file fails (None: for ever), as in a single run
    stall_timeout_s: float | None = STALL_TIMEOUT_S


def _is_glob(spec: str) -> bool:
    return any(c in spec for c in "*?[")


def _is_video_name(name: str) -> bool:
    # Hidden files include the .NAME.partial.EXT files of runs in progress or killed.
    return not name.startswith(".") and os.path.splitext(name)[1].lower() in VIDEO_EXTS


def expand_inputs(specs: list[str]) -> list[tuple[str, bool]]:
    """Files named by ``specs``: ``(path, named_explicitly)`` in order, duplicates dropped.

    A folder gives its video files (by extension, not recursive, sorted); a
    pattern that is not an existing file is expanded here as well, for shells
    (Windows) and callers (subprocess lists) that do not expand it. Both take
    regular files only (FIFOs and folders named like videos are left out). A folder or
    pattern that yields no video is an error: it is almost always a typo.
    """
    found: list[tuple[str, bool]] = []
    for spec in specs:
        if os.path.isdir(spec):
            # Regular files only: a FIFO named like a video blocked the whole batch on its open,
            # waiting for a writer that never came; a folder named like one is no video either.
            names = sorted(n for n in os.listdir(spec) if _is_video_name(n) and os.path.isfile(os.path.join(spec, n)))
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
              transforms_dir: str | None = None, plot_dir: str | None = None, skip_existing: bool = False) -> list[Job]:
    """Expand ``specs`` and name every output; refuse two files that would write the same name.

    A file found by a folder scan or a pattern that is itself one of this
    batch's outputs (``stabilize in/ -o in/`` run a second time) is left out
    rather than stabilized again; a file named explicitly is never left out.
    """
    for option, value in (("--suffix", suffix), ("--ext", ext or "")):
        if any(sep and sep in value for sep in (os.sep, os.altsep, "\0")):
            # "/../../x" wrote outside the -o folder, where -y could replace anything
            raise SettingError(f"{option} {value!r}: a name part, not a path: no {os.sep} in it")
    from ..io.target import check_output_name

    for option, folder in (("-o", out_dir), ("--transforms", transforms_dir), ("--plot", plot_dir)):
        if folder:
            check_output_name(folder, option)  # -o file:///tmp/x/ made a local folder tree "file:/tmp/x"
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
    return _inputs_written(jobs, skip_existing)


def _inputs_written(jobs: list[Job], skip_existing: bool) -> list[Job]:
    """No job may write a file another job reads (``a.mp4 a_stab.mp4 -o ./``: the second is a's output):
    each run checks its outputs against its own input only, and the jobs run in any order. With
    ``--skip-existing`` (a batch run again into its own folder, ``*.mp4`` expanded by the shell) such an
    input is left out, as a folder scan leaves out its outputs; otherwise the batch is refused.
    One stat per file: a batch of thousands is planned at once."""
    from ..io.target import file_id

    readers = {file_id(j.input): j for j in jobs}
    readers.pop(None, None)  # an output not there yet is no input
    dropped: set[int] = set()
    for job in jobs:
        for name in filter(None, (job.output, job.transforms)):
            other = readers.get(file_id(name))
            if other is None or other is job:
                continue
            if skip_existing and name == job.output:
                dropped.add(other.index)
                continue
            raise StabError(f"{other.label}: is an input of this batch and would be written as the output of "
                            f"{job.label}; give a --suffix or another -o folder, or leave it out "
                            f"(--skip-existing: a batch run again into its own folder leaves its outputs out)")
    kept = [j for j in jobs if j.index not in dropped]
    return [replace(j, index=i) for i, j in enumerate(kept)]


def check_output_folder(out_dir: str) -> None:
    """Refuse a file name as a batch's output folder: several inputs into ``-o out.mp4`` would make a folder of it."""
    from ..io.encoding import guess_muxer

    if os.path.isdir(out_dir) or out_dir.endswith(("/", os.sep)):
        return
    if os.path.exists(out_dir):
        raise SettingError(f"-o {out_dir}: several inputs need an output folder, and this is a file; "
                           f"give a folder (-o steady/)")
    if os.path.splitext(out_dir)[1] and guess_muxer(out_dir):
        raise SettingError(f"-o {out_dir}: several inputs need an output folder, not a video file name; "
                           f"give a folder (-o steady/), or one input")
