"""A finished run's charts: the page of the live view, fed from a saved trace (``stabcli view``)."""

from __future__ import annotations

import numpy as np

from ..diagnostics.plots import crop_budget_px
from .address import ViewAddress
from .hub import Hub
from .rows import rows_of_columns
from .server import ViewServer


def trace_hub(columns: dict, name: str, crop_percent: float = 10.0, size: tuple[int, int] | None = None) -> Hub:
    """A hub holding every row of a trace, its stream already ended (the page charts the whole run).

    ``size`` is the run's frame size, for the crop budget lines; the trace
    does not hold it, so without it the correction is drawn without them.
    """
    hub = Hub(window_s=None)
    t = columns["time_s"]
    steps = np.diff(t[np.isfinite(t)])
    steps = steps[steps > 0]
    fps = float(1.0 / np.median(steps)) if len(steps) else None
    budget = [round(b, 2) for b in crop_budget_px(crop_percent, size)] if size else None
    hub.set_info({"mode": "trace", "name": name, "pictures": False, "fps": fps, "budget": budget,
                  "crop": crop_percent, "width": size[0] if size else None, "height": size[1] if size else None})
    rows = rows_of_columns(columns)
    hub.add_rows(rows)
    hub.set_status({"frames": len(rows), "fallbacks": int(np.count_nonzero(columns["fallback"] != "")),
                    "limited": int(np.count_nonzero(columns["limit_factor"] < 1.0)), "ended": True})
    hub.end()
    return hub


def serve_trace(columns: dict, name: str, address: ViewAddress, crop_percent: float = 10.0,
                size: tuple[int, int] | None = None, token: str | None = None) -> ViewServer:
    """Start serving a trace's charts at ``address`` (until the returned server is closed)."""
    return ViewServer(trace_hub(columns, name, crop_percent, size), address, token)
