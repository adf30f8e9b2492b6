"""FFmpeg's own words for a failure: its log, listened to while one call runs.

FFmpeg functions return a bare error code (EINVAL, even EBUSY for a picture
size it refuses) and say the reason in their log, which PyAV keeps quiet.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager

import av
import av.logging

# PyAV's default level, None, makes its callback compare a line's level with None: a line logged
# by another thread (a network input's reader) while the level goes back to None raised a
# TypeError inside PyAV and printed a traceback on stderr. So the level, once raised, goes back
# to PANIC instead (every line but a panic skipped, as None skips them all), and a line that does
# reach Python's logging outside a capture goes nowhere, as with None.
QUIET = av.logging.PANIC
_libav = logging.getLogger("libav")
_libav.addHandler(logging.NullHandler())
_libav.propagate = False


def restore_level(level) -> None:
    """Put PyAV's log level back to ``level`` (None: the quiet default, as :data:`QUIET`)."""
    av.logging.set_level(QUIET if level is None else level)


@contextmanager
def listening():
    """Collect FFmpeg's error lines during the block; yields a list that holds them, joined, afterwards.

    Nothing is printed: what is worth saying, the caller says in its own message.
    """
    said: list[str] = []
    old = av.logging.get_level()
    av.logging.set_level(av.logging.ERROR)
    try:
        # Every thread's lines: while the level is up, a line from another thread that
        # this did not capture would reach Python's logging and print on stderr.
        with av.logging.Capture(local=False) as logs:
            try:
                yield said
            finally:
                text = " ".join(m.strip() for level, _, m in logs if level <= av.logging.ERROR and m.strip())
                said.append(text.rstrip(".,"))
    finally:
        restore_level(old)
