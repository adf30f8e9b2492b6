"""The one exception type the CLI turns into a one-line message."""


class StabError(Exception):
    """A problem the user can act on (bad input, unwritable output, ...)."""


class SettingError(StabError):
    """A setting that cannot work (a container, encoder or option refused, or one this input cannot
    take once it is open): found before the first frame. The CLI exits 2 for it, as for any usage error.
    """

    exit_code = 2
