"""The one exception type the CLI turns into a one-line message."""


class StabError(Exception):
    """A problem the user can act on (bad input, unwritable output, ...)."""
