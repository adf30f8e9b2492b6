"""Every signal that can be caught ends a run the way Ctrl-C does.

A service manager stops a run with SIGTERM, a closed terminal or a dropped SSH
session sends SIGHUP, Ctrl-\\ sends SIGQUIT, and timers or scripts send SIGALRM
or SIGUSR1. Left at their defaults they kill the process and leave a hidden,
unplayable partial file; here each raises :class:`Stopped` (a
``KeyboardInterrupt``), so the run finalises what it wrote and exits 130.

So do the less common ones whose default also kills: SIGSTKFLT, SIGTRAP (sent, not a
debugger's) and the real-time signals SIGRTMIN..SIGRTMAX, which a robot's supervisor may use
as its own stop. Left out: the faults a program cannot go on from (SIGSEGV, SIGBUS, SIGFPE,
SIGILL, SIGSYS, SIGABRT) and SIGKILL / SIGSTOP, which no program can catch.

A signal the parent process set to *ignored* stays ignored (``nohup``, a batch
worker that leaves Ctrl-C to its parent): that was someone's decision.
"""

from __future__ import annotations

import signal
from contextlib import contextmanager

#: Signals whose default action ends the process and that a program may catch.
STOP_SIGNALS = ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGVTALRM",
                "SIGPROF", "SIGXCPU", "SIGIO", "SIGPWR", "SIGSTKFLT", "SIGTRAP", "SIGEMT", "SIGLOST")


def signal_name(signum: int) -> str:
    """``SIGTERM``; a real-time signal as ``SIGRTMIN+3`` (the enum names only its ends)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        low = getattr(signal, "SIGRTMIN", None)
        return f"SIGRTMIN+{signum - low}" if low is not None and signum > low else f"signal {signum}"


def signal_number(name: str) -> int:
    """The number of a :func:`signal_name` (``SIGRTMIN+3`` too)."""
    base, _, k = name.partition("+")
    return int(getattr(signal, base)) + int(k or 0)


class Stopped(KeyboardInterrupt):
    """A signal asked the run to end; ``signame`` says which (``SIGTERM``)."""

    def __init__(self, signum: int):
        super().__init__(signal_name(signum))
        self.signame = signal_name(signum)


def _raise_stopped(signum, frame):
    raise Stopped(signum)


def _signals():
    for name in STOP_SIGNALS:
        sig = getattr(signal, name, None)
        if sig is not None:
            yield sig
    if hasattr(signal, "SIGRTMIN"):
        yield from range(signal.SIGRTMIN, signal.SIGRTMAX + 1)


def _install(handler) -> list:
    """Set ``handler`` on every stop signal not ignored; the previous handlers, to restore."""
    saved = []
    for sig in _signals():
        try:
            old = signal.getsignal(sig)
            if old == signal.SIG_IGN:
                continue
            signal.signal(sig, handler)
        except (ValueError, OSError):  # not the main thread, or not settable here
            continue
        saved.append((sig, old))
    return saved


def _restore(saved: list) -> None:
    for sig, old in saved:
        try:
            signal.signal(sig, old if old is not None else signal.SIG_DFL)
        except (ValueError, OSError):
            pass


def install_stop_handlers() -> None:
    """For a process's whole life (the command-line entry): every stop signal raises :class:`Stopped`."""
    _install(_raise_stopped)


@contextmanager
def stop_on_signals():
    """While inside, every stop signal raises :class:`Stopped` in the main thread (a no-op elsewhere)."""
    saved = _install(_raise_stopped)
    try:
        yield
    finally:
        _restore(saved)


@contextmanager
def deferred_signals(note):
    """While inside, a stop signal only calls ``note(signame)``: the output is being finalised.

    Obeyed then, a signal would land in the failure path and delete the partial
    file with every frame done so far; finalising is bounded in time instead
    (see :class:`stabcli.io.writer.ThreadedWriter`).
    """
    def handler(signum, frame):
        note(signal_name(signum))

    saved = _install(handler)
    try:
        yield
    finally:
        _restore(saved)
