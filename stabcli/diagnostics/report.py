"""The report's figures as files: which figures a run gets, drawing them all from a trace, the plot tap.

The figures themselves are :mod:`.plots`; this is what ``--plot DIR`` and
``stabcli plot`` make of them.
"""

from __future__ import annotations

import os

from ..errors import StabError
from .plots import FIGURES, has_gain, plot_features, plot_gain, plot_motion, plot_path, plot_summary, require_frames

#: Smoothers that record a Kalman gain: the others get no gain figure (it would be empty).
GAIN_SMOOTHERS = ("kalman", "kalman-cv", "imm", "planner", "planner-hp", "lag")


def figure_names(smoother: str | None = None, trace: dict | None = None) -> tuple[str, ...]:
    """The figures drawn for a run of ``smoother`` (or, without one, for ``trace`` by what it holds).

    :data:`FIGURES`, less ``gain`` where there is no Kalman gain to draw (l1, gaussian, tripod, none).
    """
    if smoother is not None:
        gain = smoother in GAIN_SMOOTHERS
    else:
        gain = trace is None or has_gain(trace)
    return FIGURES if gain else tuple(n for n in FIGURES if n != "gain")


def figure_paths(out_dir, ext: str = "png", stem: str | None = None, smoother: str | None = None,
                 trace: dict | None = None) -> list[str]:
    """The files :func:`plot_all` writes into ``out_dir`` for ``smoother`` (or, without one, for ``trace``),
    in :data:`FIGURES` order: the figures :func:`plot_all` draws, one to one."""
    ext = ext.lower().lstrip(".")
    return [os.path.join(os.fspath(out_dir), f"{stem}_{name}.{ext}" if stem else f"{name}.{ext}")
            for name in figure_names(smoother, trace)]


def _save(figure, target, ext: str, dpi: int) -> None:
    """Write ``figure`` where ``target``'s bytes go: its partial file, or a FIFO (opened once its reader is there)."""
    if not target.in_place:
        figure.savefig(target.write_path, format=ext, dpi=dpi)
        return
    with target.open_file("wb") as f:
        figure.savefig(f, format=ext, dpi=dpi)


def plot_all(trace: dict, out_dir, title: str = "", ext: str = "png", crop_percent: float | None = 10.0,
             size: tuple[int, int] | None = None, stem: str | None = None, dpi: int = 100,
             targets: list | None = None, smoother: str | None = None) -> list[str]:
    """Write every figure to ``out_dir`` (made if missing) and return the paths.

    Files are ``motion``, ``path``, ``gain`` (where there is a Kalman gain), ``features`` and ``summary``
    with extension ``ext`` (``png``, ``svg`` or ``pdf``), prefixed by
    ``stem + "_"`` when given (several clips in one folder). ``targets``
    (:class:`~stabcli.io.target.Target` for :func:`figure_paths`, checked
    with a run's other outputs) says how each is written; without them an
    existing figure is replaced. Each figure goes to a partial file first.
    """
    from ..io.target import Target

    ext = ext.lower().lstrip(".")
    if ext not in ("png", "svg", "pdf"):
        raise ValueError(f"plot format must be png, svg or pdf, not {ext!r}")
    require_frames(trace)
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    figures = {
        "motion": lambda: plot_motion(trace, title),
        "path": lambda: plot_path(trace, title, crop_percent, size),
        "gain": lambda: plot_gain(trace, title, crop_percent, size),
        "features": lambda: plot_features(trace, title),
        "summary": lambda: plot_summary(trace, title, crop_percent, size),
    }
    # The gain figure only where there is a gain (by the smoother the targets were planned for).
    names = figure_names(smoother, trace)
    if targets is None:
        targets = [Target.single(os.path.join(out_dir, f"{stem}_{n}.{ext}" if stem else f"{n}.{ext}"), "--plot")
                   for n in names]
    for name, target in zip(names, targets):
        try:
            _save(figures[name](), target, ext, dpi)
        except OSError as e:
            target.discard()
            from ..io.target import write_reason

            raise StabError(f"{target.path}: cannot write the figure ({write_reason(e)})") from None
        except BaseException:
            target.discard()
            raise
        target.commit()
    return [t.path for t in targets]


class PlotTap:
    """Tap that draws :func:`plot_all` when the run closes.

    Records the run in memory (a :class:`~.dump.TraceRecorder`), or, given
    ``dump`` (a :class:`~.dump.TraceWriter` of the same run), re-reads that
    file at the end instead, so memory stays flat on long runs.

    Parameters
    ----------
    out_dir : str
        Folder for the figures (made now, so a bad path fails before the run).
    title : str
        Names the clip in every figure title.
    ext, crop_percent, stem : see :func:`plot_all`.
    size : (int, int), optional
        Frame size for the crop budget lines; taken from the stream when omitted.
    dump : TraceWriter, optional
        Read the trace back from this writer's file instead of keeping it in memory.
    """

    needs_tracks = False
    needs_pictures = False  # numbers only: given the pictures as they are (no BGR copy made for it)

    def __init__(self, out_dir, title: str = "", ext: str = "png", crop_percent: float | None = 10.0,
                 size: tuple[int, int] | None = None, stem: str | None = None, dump=None,
                 targets: list | None = None, smoother: str | None = None):
        from .dump import TraceRecorder

        self.out_dir = os.fspath(out_dir)
        try:
            os.makedirs(self.out_dir, exist_ok=True)
        except OSError as e:
            raise StabError(f"{self.out_dir}: cannot create plot folder ({e.strerror or e})") from None
        self.title, self.ext, self.crop_percent, self.size, self.stem = title, ext, crop_percent, size, stem
        self.dump = dump
        self.targets = targets
        self.smoother = smoother  # the figures drawn: those planned for it (see figure_paths)
        self._recorder = None if dump is not None else TraceRecorder()
        self.paths: list[str] = []

    def start(self, info) -> None:
        if self.size is None:
            self.size = (info.width, info.height)

    def frame(self, record, source_image=None, output_image=None) -> None:
        if self._recorder is not None:
            self._recorder.add(record)

    def abort(self) -> None:
        """The run failed, or this tap did: draw nothing (figures are written only by :meth:`close`)."""
        self._recorder = None
        self.dump = None
        for target in self.targets or []:
            target.release()  # a figure's FIFO opened ahead: its reader sees the end now, not at exit

    def close(self) -> None:
        if self._recorder is None and self.dump is None:
            return
        if self.dump is not None:
            from .dump import read_trace

            self.dump.close()  # idempotent; the file must be complete before it is read
            trace = read_trace(self.dump.path)
        else:
            trace = self._recorder.columns()
        if len(trace["frame"]):
            self.paths = plot_all(trace, self.out_dir, self.title, self.ext, self.crop_percent, self.size, self.stem,
                                  targets=self.targets, smoother=self.smoother)
        self._recorder = self.dump = None  # drawn once
