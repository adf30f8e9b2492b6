"""The one exception type the CLI turns into a one-line message."""


class StabError(Exception):
    """A problem the user can act on (bad input, unwritable output, ...)."""


class SettingError(StabError):
    """A setting that cannot work (a container, encoder or option refused, or one this input cannot
    take once it is open): found before the first frame. The CLI exits 2 for it, as for any usage error.
    """

    exit_code = 2


def stop_behind(e: BaseException) -> KeyboardInterrupt | None:
    """The stop signal behind ``e``, if any: raised inside a C extension's initialisation it comes out
    as that extension's error (pybind11's ImportError "initialization failed"), the stop its cause."""
    for _ in range(20):
        if e is None or isinstance(e, KeyboardInterrupt):
            return e
        e = e.__cause__ or e.__context__
    return None


def is_internal(e: BaseException) -> bool:
    """A failure no user can act on (a bug): shown as "internal error", with a traceback under STABCLI_DEBUG=1."""
    return isinstance(e, Exception) and not isinstance(e, (StabError, MemoryError, OSError)) and stop_behind(e) is None


def failure_line(e: BaseException, where: str = "file", write_path: str | None = None) -> tuple[str, int]:
    """The one line and exit code that say what stopped a command (never a traceback).

    ``where`` is what the user named (the output, a job's input): an OSError on
    the hidden partial file ``write_path`` is reported under that name.
    """
    if isinstance(e, StabError):
        return str(e), getattr(e, "exit_code", 1)
    e = stop_behind(e) or e
    if isinstance(e, KeyboardInterrupt):
        name = getattr(e, "signame", "SIGINT")
        return ("interrupted" if name == "SIGINT" else f"stopped by {name}"), 130
    if isinstance(e, MemoryError):
        return "out of memory", 1
    if isinstance(e, OSError):
        name = getattr(e, "filename", None)
        return f"{where if name is None or name == write_path else name}: {e.strerror or e}", 1
    return f"internal error (please report it): {type(e).__name__}: {e}", 1
