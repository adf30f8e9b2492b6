"""The diagnostics files of one run: which paths they take, and their taps once those are planned.

Shared by a single run (the CLI) and a batch job, so that both ask for the
same files under the same option names and make the same taps from them.
"""

from __future__ import annotations

import os

from .taps import abort_tap


def diagnostics_wanted(config, transforms: str | None = None, plot_dir: str | None = None,
                       plot_format: str = "png", show_tracks: str | None = None,
                       compare: str | None = None) -> list[tuple[str, str]]:
    """``(option, path)`` of every diagnostics file asked for (the figures of ``--plot`` one by one)."""
    from .report import figure_paths

    wanted = [("--transforms", transforms), ("--show-tracks", show_tracks), ("--compare", compare)]
    if plot_dir:
        wanted += [("--plot", p) for p in figure_paths(plot_dir, plot_format, smoother=config.smoothing.method)]
    return [(role, path) for role, path in wanted if path]


def make_taps(targets, config, title: str, plot_dir: str | None = None, plot_format: str = "png") -> list:
    """The taps writing the planned diagnostics ``targets`` (:class:`~stabcli.io.target.Target`, by role).

    Should one fail to open, those already made are aborted (their partial files
    removed) and the error goes on to the caller.
    """
    from . import CompareTap, PlotTap, TraceWriter, TrackOverlayTap

    by_role: dict[str, list] = {}
    for t in targets:
        by_role.setdefault(t.role, []).append(t)
    taps: list = []
    try:
        writer = None
        if "--transforms" in by_role:
            writer = TraceWriter(by_role["--transforms"][0], config)
            taps.append(writer)
        if plot_dir:
            # A trace on stdout or into a FIFO cannot be read back: the plots then keep their own copy.
            dump = writer if writer is not None and writer.target.is_file else None
            taps.append(PlotTap(plot_dir, title=title, ext=plot_format, crop_percent=config.render.crop_percent,
                                dump=dump, targets=by_role.get("--plot", []), smoother=config.smoothing.method))
        if "--show-tracks" in by_role:
            taps.append(TrackOverlayTap(by_role["--show-tracks"][0]))
        if "--compare" in by_role:
            taps.append(CompareTap(by_role["--compare"][0]))
    except BaseException:
        for tap in taps:
            abort_tap(tap)
        raise
    return taps


def title_of(input_spec: str) -> str:
    """What the figures and the view call an input: its file name, or "camera N"."""
    return f"camera {input_spec}" if input_spec.isdigit() else os.path.basename(input_spec)
