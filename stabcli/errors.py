"""The one exception type the CLI turns into a one-line message."""


class StabError(Exception):
    """A problem the user can act on (bad input, unwritable output, ...)."""


class SettingError(StabError):
    """A setting that cannot work with this input (found once it is open): a usage error, exit 2."""

    exit_code = 2
