"""Process entry of ``stabilize`` and ``stabcli``: signals and standard streams first, then the CLI.

Before anything heavy is imported: every catchable stop signal is turned into
a clean stop (:mod:`stabcli.signals`), so a Ctrl-C or SIGTERM in the first
moments is one line and exit 130, not a traceback or a silent death; and a
standard stream the caller closed (``2>&-``) is reopened on ``/dev/null``, so
no file this run opens can take its number and receive FFmpeg's log lines.
"""

from __future__ import annotations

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


def _prepare() -> None:
    from .signals import install_stop_handlers

    install_stop_handlers()
    _reopen_closed_std_fds()


def _run(prog_name: str, module: str) -> int:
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
