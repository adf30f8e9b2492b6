"""The taps of one run, kept apart from the video's fate.

A tap (trace dump, plots, overlay video) observes: when one fails (a full
disk under ``--transforms``, a read-only ``--plot`` folder, a FIFO whose reader
stopped reading for ``--stall-timeout``: :mod:`stabcli.io.pipe`) it is aborted (its
partial file removed), dropped for the rest of the run and reported with its
own path; the video goes on and is kept. A tap has ``start(info)``,
``frame(record, source_image, output_image)``, ``close()`` and optionally
``abort()`` (drop what it wrote) and ``path`` (named in messages).

Taps never decide how the video is made: a run whose pictures stay in their
YUV planes stays so with any tap on. A tap that draws (``needs_pictures``
true, or not said) gets BGR copies, converted once per frame for all of them;
one that declares ``needs_pictures = False`` gets the pictures as they are.
"""

from __future__ import annotations

from typing import Protocol

from ..errors import StabError
from ..io.target import write_reason
from ..picture import YUV420


class Tap(Protocol):
    """What a tap provides. Optional as well: ``abort()`` (remove what it wrote: the run or
    the tap failed), ``path`` (the file it writes, named in messages), ``needs_pictures``
    (False: YUV planes are fine, no BGR copy), ``needs_tracks`` (the tracked points in each
    record) and ``watch(latency=, reader=)`` (the run's live figures, for the view).
    """

    def start(self, info) -> None:
        """The input is open: ``info`` is its :class:`~stabcli.io.StreamInfo`."""

    def frame(self, record, source_image, output_image) -> None:
        """One output frame: its :class:`~stabcli.trace.FrameRecord`, the picture before and after."""

    def close(self) -> None:
        """The video is in place: finish (and put in place) what this tap writes."""


def tap_name(tap) -> str:
    """What a message calls ``tap``: the file or folder it writes, else its type."""
    for attr in ("path", "out_dir"):
        value = getattr(tap, attr, None)
        if value:
            return str(value)
    return type(tap).__name__


def _reason(e: BaseException) -> str:
    if isinstance(e, OSError):
        return write_reason(e)
    return " ".join(str(e).split()) or type(e).__name__


def abort_tap(tap) -> None:
    """Drop what ``tap`` wrote, whatever state it is in."""
    try:
        (getattr(tap, "abort", None) or tap.close)()
    except Exception:
        pass


class TapSet:
    """Fan a run's frames out to its taps; a failing tap is aborted and reported, never fatal."""

    def __init__(self, taps: list[Tap] | None):
        self.taps = list(taps or [])
        #: one line per tap that failed: "PATH: what went wrong"
        self.errors: list[str] = []

    def __bool__(self) -> bool:
        return bool(self.taps)

    def _call(self, method: str, *args) -> None:
        for tap in list(self.taps):
            self._one(tap, method, *args)

    def _one(self, tap, method: str, *args) -> None:
        try:
            getattr(tap, method)(*args)
        except Exception as e:
            self.taps.remove(tap)
            abort_tap(tap)
            # A StabError names its own file already (e.g. one figure of a --plot folder).
            self.errors.append(str(e) if isinstance(e, StabError) else f"{tap_name(tap)}: {_reason(e)}")

    def start(self, info) -> None:
        self._call("start", info)

    def frame(self, record, source_image, output_image) -> None:
        if isinstance(source_image, YUV420) and any(getattr(t, "needs_pictures", True) for t in self.taps):
            bgr = (source_image.to_bgr(), output_image.to_bgr())
            for tap in list(self.taps):
                pictures = bgr if getattr(tap, "needs_pictures", True) else (source_image, output_image)
                self._one(tap, "frame", record, *pictures)
            return
        self._call("frame", record, source_image, output_image)

    def close(self) -> None:
        """Finish every tap (files put in place); failures are collected in :attr:`errors`."""
        self._call("close")
        self.taps = []

    def abort(self) -> None:
        """The run failed: drop every tap's partial file."""
        for tap in self.taps:
            abort_tap(tap)
        self.taps = []
