"""Every file a ``stabilize`` run writes, checked and planned before the first frame."""

from __future__ import annotations

import os

import click

from ..entry import say
from ..errors import StabError
from ..io.sinks import SinkOptions
from .common import fail


def check_outputs(outputs, sink_opts: SinkOptions, given, quiet: bool) -> None:
    """Try the container and encoder of every video output in memory; exit 2 with one line if one cannot work.

    ``outputs`` holds ``(label, path, options or None)``: how the user named it
    (``-o x.mp4``), where it goes, and its own options (None: ``sink_opts``).
    """
    from ..errors import SettingError
    from ..io.encoding import check_output

    for label, path, opts in outputs:
        try:
            plan = check_output(path, opts or sink_opts, given, label)
        except SettingError as e:
            fail(str(e), 2)
        for warning in plan.warnings:  # about the user's own setting: said even with -q
            say(f"stabilize: warning: {warning}")
        if not quiet:
            for note in plan.notes:
                say(f"stabilize: note: {note}")


def plan_outputs(input, output, overwrite, config, stats_json, transforms, plot_dir, plot_format, show_tracks,
                 compare, motion_file=None, stall_timeout_s=None):
    """Every file this run writes, checked together before any work; the video's target and the taps.

    One rule for all (:mod:`stabcli.io.target`): never the input, never each
    other, never an existing file without -y, partial then put in place. A
    diagnostics output that is a FIFO is opened now, once its reader is there
    (``stall_timeout_s`` at most, None: for ever): one nobody reads is refused
    before any work, not found out at its first frame or, for --stats-json and
    the figures, after the whole run.
    Returns ``(video target, stats target or None, taps)``.
    """
    from ..diagnostics.files import diagnostics_wanted, make_taps, title_of
    from ..io.target import check_output_name, open_fifos, plan_targets

    if transforms:
        from ..diagnostics.dump import trace_format

        try:
            trace_format(transforms)
        except StabError as e:
            raise click.BadParameter(str(e), param_hint="--transforms") from None
    wanted = [("-o", output)] + ([("--stats-json", stats_json)] if stats_json else [])
    wanted += diagnostics_wanted(config, transforms, plot_dir, plot_format, show_tracks, compare)
    try:
        if plot_dir:
            check_output_name(plot_dir, "--plot")  # file:///tmp/p made a local folder tree "file:"
            os.makedirs(plot_dir, exist_ok=True)
        targets = plan_targets(input, wanted, overwrite, reads=[("--motion-file", motion_file)])
    except StabError as e:
        fail(str(e), getattr(e, "exit_code", 1))
    except OSError as e:
        fail(f"{plot_dir}: cannot create plot folder ({e.strerror or e})")
    video, stats = targets[0], (targets[1] if stats_json else None)
    try:
        open_fifos(targets, stall_timeout_s)  # the video's too: a two-pass run found out after its first pass
        taps = make_taps(targets[1 + bool(stats_json):], config, title_of(input), plot_dir, plot_format)
    except (StabError, OSError) as e:
        fail(str(e))
    return video, stats, taps


#: ``--stats-json``'s format name and version (the keys of version 1 only ever get company)
STATS_FORMAT, STATS_VERSION = "stabcli-stats", 1


def write_stats_json(target, result, config) -> None:
    """``--stats-json``: what made the run (as a trace's header), the ``--stats`` figures and the run's totals.

    The figures of ``--stats`` stay at the top level (``frames``, ``fps``,
    ``work_ms``, ...), as they always were; ``meta`` is the trace header
    (:func:`~stabcli.diagnostics.dump.trace_meta`) and ``run`` the summary line's numbers.
    """
    import json

    from ..diagnostics.dump import trace_meta

    st = result.stats
    doc = {"format": STATS_FORMAT, "version": STATS_VERSION, "meta": trace_meta(config, result.info)}
    doc.update(result.latency.as_dict())
    doc["run"] = {"frames_in": result.frames_in, "frames_out": result.frames_out, "zoom": result.zoom,
                  "fallback_frames": st.fallback_frames, "fallbacks": dict(st.fallbacks), "limited": st.limited,
                  "scene_cuts": st.scene_cuts, "correction_mean_px": st.corr_mean_px,
                  "correction_max_px": st.corr_max_px, "fixed_layer_frames": st.fixed_frames,
                  "fixed_layer_share_max": st.fixed_share_max, "live": result.live, "planar": result.planar,
                  "interrupted": result.interrupted, "decode_errors": result.decode_errors,
                  "warnings": list(result.warnings)}
    target.write_bytes((json.dumps(doc, indent=2) + "\n").encode())


def open_view(address: str, input: str, config) -> object:
    """The live view's tap, listening already (a port in use is a usage error); its URL on stderr."""
    from ..view import ViewTap

    try:
        view = ViewTap(address, crop_percent=config.render.crop_percent,
                       title="camera " + input if input.isdigit() else os.path.basename(input))
    except StabError as e:
        raise click.BadParameter(str(e), param_hint="--view") from None
    say(f"view: {view.url}")  # even with -q: the page cannot be found without it
    return view
