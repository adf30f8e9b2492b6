"""Diagnostics recorded during a run, drawn afterwards.

* :mod:`.dump`: per-frame trace as data (CSV or JSON file, or in memory) and
  :func:`~.dump.read_trace` to load it back as columns.
* :mod:`.plots`: figures drawn from those columns (matplotlib, imported lazily).
* :mod:`.overlay`: videos for eyes: tracked features over the source, and
  original beside stabilized.

Every class here is a *tap* for :func:`stabcli.job.stabilize_file`: it has
``start(info)``, ``frame(record, source_image, output_image)``, ``close()``
and ``needs_tracks``.
"""

from .dump import COLUMNS, TraceRecorder, TraceWriter, read_trace, record_row, trace_columns
from .overlay import CompareTap, TrackOverlayTap
from .plots import plot_features, plot_gain, plot_motion, plot_path, plot_summary
from .report import PlotTap, plot_all

__all__ = ["COLUMNS", "TraceRecorder", "TraceWriter", "read_trace", "record_row", "trace_columns",
           "CompareTap", "TrackOverlayTap", "PlotTap", "plot_all", "plot_features", "plot_gain",
           "plot_motion", "plot_path", "plot_summary"]
