"""Process entry of ``stabilize`` and ``stabcli``: signals and standard streams first, then the CLI.

Before anything heavy is imported: every catchable stop signal is turned into
a clean stop (:mod:`stabcli.signals`), so a Ctrl-C or SIGTERM in the first
moments is one line and exit 130, not a traceback or a silent death; and a
standard stream the caller closed (``2>&-``) is reopened on ``/dev/null``, so
no file this run opens can take its number and receive FFmpeg's log lines.

Standard output is written through :class:`_Stdout`, so a write to it that
fails, wherever in a command (``--help``, ``--version``, a table, JSON), ends
the run here: one line and exit 1 (``>/dev/full``), or quietly when its
reader left (``| head``), never a traceback.
"""

from __future__ import annotations

import errno
import io
import os
import sys

#: Standard file descriptors that were closed when the process started (reopened on /dev/null).
CLOSED_STD_FDS: set[int] = set()


def _reopen_closed_std_fds() -> None:
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            null = os.open(os.devnull, os.O_RDWR)
            if null != fd:
                os.dup2(null, fd)
                os.close(null)
            CLOSED_STD_FDS.add(fd)


def say(line: str) -> None:
    """Write one line to stderr; a stderr that is closed, full or gone never decides a run's fate."""
    stream = sys.stderr
    if stream is None:
        return
    try:
        stream.write(line + "\n")
        stream.flush()
    except (OSError, ValueError):
        pass


class _Stdout(io.RawIOBase):
    """Standard output (fd 1) under ``sys.stdout``, recording the first write that fails.

    A failed write is an ``OSError`` wherever it happens (``print``, ``click.echo``,
    ``--help``, the flush at the end): :func:`_run` answers for all of them in one
    place, from what was recorded here. After a failure fd 1 is ``/dev/null``, so
    whatever is still buffered goes nowhere instead of failing again at exit.
    (The video written to ``-`` goes to fd 1 through FFmpeg, not through here.)
    """

    failed: OSError | None = None

    def writable(self) -> bool:
        return True

    def fileno(self) -> int:
        return 1

    def isatty(self) -> bool:
        return os.isatty(1)

    def write(self, data) -> int:
        try:
            return os.write(1, data)
        except BlockingIOError:
            raise
        except OSError as e:
            if _Stdout.failed is None:
                _Stdout.failed = e
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.close(null)
            raise


def _wrap_stdout() -> None:
    old = sys.stdout
    if old is None:
        return
    try:
        if old.fileno() != 1:
            return
    except (OSError, ValueError, AttributeError):
        return
    _Stdout.failed = None
    try:
        old.flush()
    except (OSError, ValueError):
        return
    sys.stdout = io.TextIOWrapper(io.BufferedWriter(_Stdout()), encoding=old.encoding, errors=old.errors,
                                  line_buffering=old.line_buffering)


def _stdout_failed(prog_name: str, finished: int | None = None) -> int | None:
    """The exit code of a run whose standard output failed (None: it did not).

    A reader that left (``| head``) ends the run quietly, as ``stabilize`` ends
    when the reader of its video leaves: with the command's own code if it
    ``finished`` (it may have had an error of its own to report), else 0. Any
    other failure (a full disk, an I/O error) is one line on stderr and exit 1.
    """
    e = _Stdout.failed
    if e is None:
        return None
    if isinstance(e, BrokenPipeError) or e.errno in (errno.EPIPE, errno.ECONNRESET):
        return finished or 0
    say(f"{prog_name}: error: cannot write to standard output ({e.strerror or e})")
    return 1


def _prepare() -> None:
    from .signals import install_stop_handlers

    install_stop_handlers()
    _reopen_closed_std_fds()
    _wrap_stdout()


def _run(prog_name: str, module: str) -> int:
    """:func:`_run_command`, then standard output flushed; a failed stdout decides the outcome."""
    try:
        code = _run_command(prog_name, module)
        sys.stdout.flush()
    except SystemExit as e:  # a command's own sys.exit (and Click's, after a closed pipe)
        try:
            sys.stdout.flush()
        except OSError:
            pass
        failed = _stdout_failed(prog_name)
        if failed is None:
            raise
        return failed
    except BaseException:
        failed = _stdout_failed(prog_name)
        if failed is None:
            raise
        return failed
    failed = _stdout_failed(prog_name, finished=code)
    return code if failed is None else failed


def _run_command(prog_name: str, module: str) -> int:
    try:
        _prepare()
        import click

        command = __import__(f"stabcli.{module}", fromlist=["main"]).main
        # standalone_mode=False: a Ctrl-C while Click parses is ours to report (Click would say
        # "Aborted!" and exit 1); usage errors are shown as Click shows them.
        try:
            command.main(prog_name=prog_name, standalone_mode=False)
        except click.ClickException as e:
            try:
                e.show()
            except (OSError, ValueError):
                pass
            return e.exit_code
        except click.Abort:
            say(f"{prog_name}: error: interrupted")
            return 130
        return 0
    except KeyboardInterrupt:
        say(f"{prog_name}: error: interrupted")
        return 130
    except Exception as e:
        from .errors import stop_behind

        if stop_behind(e) is None:
            raise
        say(f"{prog_name}: error: interrupted")  # a stop inside a C extension's import (errors.stop_behind)
        return 130


def stabilize() -> None:
    """The ``stabilize`` command."""
    sys.exit(_run("stabilize", "cli"))


def toolbox() -> None:
    """The ``stabcli`` command (score, plot, ...)."""
    sys.exit(_run("stabcli", "cli.tools"))
