"""Helpers for the benchmarks: measured subprocesses and plain-text tables."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field


@dataclass
class Measured:
    """Outcome of one measured subprocess.

    Attributes
    ----------
    seconds : float
        Wall time from spawn to exit.
    rss_mb : float
        Peak resident set size in MiB (see :func:`run_measured` for the floor).
    cpu_s : float
        User + system CPU time of the process, all threads.
    returncode : int
        Exit code (negative: killed by that signal).
    stdout : str
        Everything the process wrote to stdout.
    stderr_tail : str
        The last lines of stderr, for error messages.
    report : dict
        The JSON object the process printed as its last stdout line, if any.
    """

    seconds: float
    rss_mb: float
    cpu_s: float
    returncode: int
    stdout: str = ""
    stderr_tail: str = ""
    report: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.returncode == 0


def run_measured(cmd: list[str], cwd: str | None = None) -> Measured:
    """Run ``cmd`` to completion and measure its wall time and peak RSS.

    Parameters
    ----------
    cmd : list of str
        Program and arguments.
    cwd : str, optional
        Working directory of the process.

    Returns
    -------
    Measured
        If the last stdout line is a JSON object it is parsed into ``report``.

    Notes
    -----
    ``os.wait4`` returns the rusage of exactly this child, whereas
    ``getrusage(RUSAGE_CHILDREN).ru_maxrss`` is the maximum over every child
    reaped so far, so it could not tell two measurements apart. That is also
    why ``Popen.wait``/``communicate`` are not used: they would reap the child
    first and its rusage would be lost.

    Linux carries the parent's peak RSS into the child across fork and exec,
    so ``rss_mb`` is at least the caller's own peak: keep the caller small.
    """
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        # Files, not pipes: a chatty child can never block on a full pipe while we sit in wait4.
        proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=out, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)  # so Popen does not wait again
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    m = Measured(seconds, usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime, proc.returncode, stdout,
                 "\n".join(stderr.strip().splitlines()[-3:]))
    lines = stdout.strip().splitlines()
    if lines and lines[-1].startswith("{"):
        try:
            m.report = json.loads(lines[-1])
        except json.JSONDecodeError:
            pass
    return m


def format_table(header: list[str], rows: list[list[str]], indent: str = "  ") -> str:
    """Left-align the first column, right-align the others, as plain text.

    Parameters
    ----------
    header : list of str
        Column titles.
    rows : list of list of str
        Cells, already formatted. A row of two cells under a wider header is
        a note: its second cell runs on after the first column and does not
        widen any column.

    Returns
    -------
    str
        The table, one line per row, with a rule under the header.
    """
    def is_note(r):
        return len(r) == 2 < len(header)

    widths = [max(len(str(c)) for c in col) for col in zip(header, *(r for r in rows if not is_note(r)))]
    widths[0] = max([widths[0], *(len(r[0]) for r in rows if is_note(r))])

    def line(cells):
        first = str(cells[0]).ljust(widths[0])
        rest = [str(c).rjust(w) for c, w in zip(cells[1:], widths[1:])]
        return indent + "  ".join([first, *rest]).rstrip()

    rule = indent + "  ".join("-" * w for w in widths)
    body = [indent + r[0].ljust(widths[0]) + "  " + r[1] if is_note(r) else line(r) for r in rows]
    return "\n".join([line(header), rule, *body])


def own_peak_rss_mb() -> float | None:
    """This process's peak RSS (VmHWM) in MiB, or None where /proc is missing."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def source_fingerprint(folder: str) -> str:
    """A short hash of every ``*.py`` under ``folder`` (paths and contents).

    Other people edit the package while benchmarks run: comparing the
    fingerprint before and after a run tells whether one code version was
    measured throughout.
    """
    h = hashlib.sha1()
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(root, name)
            h.update(os.path.relpath(path, folder).encode())
            with open(path, "rb") as f:
                h.update(f.read())
    return h.hexdigest()[:12]


def git_revision(repo: str) -> str:
    """``<short commit>`` plus ``+dirty`` when the work tree differs from it; ``?`` without git."""
    try:
        rev = subprocess.run(["git", "-C", repo, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", repo, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"
    return rev + ("+dirty" if dirty else "")


def run_measured_drained(cmd: list[str], cwd: str | None = None) -> tuple[Measured, int]:
    """Like :func:`run_measured`, but stdout is a pipe that a thread drains as fast as it can.

    For a process that writes a stream to stdout (``-o -``): the pipe stands
    for a consumer that never holds the writer back. The bytes are counted
    and thrown away, so ``Measured.stdout`` is empty and ``report`` is ``{}``.

    Returns
    -------
    (Measured, int)
        The measurement and the number of bytes read from the pipe.
    """
    import threading

    total = [0]

    def drain(fd: int) -> None:
        while True:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                return
            total[0] += len(chunk)

    with tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err)
        reader = threading.Thread(target=drain, args=(proc.stdout.fileno(),), daemon=True)
        reader.start()
        _, status, usage = os.wait4(proc.pid, 0)  # see run_measured: Popen.wait would lose the rusage
        seconds = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        reader.join()
        proc.stdout.close()
        err.seek(0)
        stderr = err.read()
    m = Measured(seconds, usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime, proc.returncode, "",
                 "\n".join(stderr.strip().splitlines()[-3:]))
    return m, total[0]


def run_child_script(script: str, kind: str, *args: str) -> Measured:
    """Run ``script --child KIND ARGS`` in a fresh interpreter (each benchmark's child jobs)."""
    import sys

    return run_measured([sys.executable, os.path.abspath(script), "--child", kind, *args])


def failure(m: Measured) -> str:
    """Why ``m`` failed, in one line."""
    tail = m.stderr_tail.splitlines()[-1] if m.stderr_tail else ""
    return f"failed (exit {m.returncode}): {tail[-160:]}"


def print_end(stabcli_dir: str, fingerprint: str, t_start: float, *extra: str) -> None:
    """The closing lines of a benchmark: a warning if stabcli changed under it, then the load."""
    if source_fingerprint(stabcli_dir) != fingerprint:
        print("WARNING: stabcli's source changed during this run; its figures may mix code versions")
    parts = [f"end: load average {'%.2f %.2f %.2f' % os.getloadavg()}", *extra,
             f"whole run {time.perf_counter() - t_start:.0f} s"]
    print("; ".join(parts))
