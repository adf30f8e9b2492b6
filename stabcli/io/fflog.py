"""FFmpeg's own words for a failure: its log, listened to while one call runs.

FFmpeg functions return a bare error code (EINVAL, even EBUSY for a picture
size it refuses) and say the reason in their log, which PyAV keeps quiet.
"""

from __future__ import annotations

from contextlib import contextmanager

import av
import av.logging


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
        av.logging.set_level(old)
