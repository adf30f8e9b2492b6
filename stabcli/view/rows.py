"""The numbers a page charts, one small row per frame, from a trace row.

A live run and a finished run's trace give the same rows
(:func:`stabcli.diagnostics.dump.record_row` makes a trace row of a frame
record), so the page draws both with one code. Keys are short: a page
connecting mid-run is sent a few thousand of them at once.

====  =================================================================
t     presentation time (s)                f     frame index
dx    raw frame-to-frame motion x (px)     sx    smoothed camera's motion x (px)
dy    ... y (px)                           sy    ... y (px)
da    ... angle (deg)                      sa    ... angle (deg)
cx    correction applied x (px)            cy    ... y (px)
lim   limit factor (1 = as wanted, < 1 = held by the crop budget)
gx    smoother gain x, y, angle (null when the smoother has none)
gy
ga
tx    share of the motion model's forecast the plan followed, x, y, angle (planner-hp; null without a model)
ty
ta
inl   inliers of the motion fit             fb    fallback reason ("" when none)
cut   1 when the smoother restarted (scene cut)
wk    stabilization work (ms), mean over the frames since the last row that has it
wr    read -> written (ms), likewise (live runs only)
====  =================================================================
"""

from __future__ import annotations

import math

DEG = 180.0 / math.pi


def _num(v: float, digits: int) -> float | None:
    """Rounded for the wire (a page draws a few hundred pixels); NaN and inf become null."""
    return round(v, digits) if math.isfinite(v) else None


def view_row(tr: dict, prev_smooth: tuple[float, float, float] | None) -> dict:
    """The page's row of one trace row; ``prev_smooth`` is the previous frame's smooth path (x, y, angle).

    The smoothed camera's motion is the difference of its path, as in
    :mod:`stabcli.diagnostics.plots` (0 on the first frame).
    """
    smooth = (tr["smooth_x_px"], tr["smooth_y_px"], tr["smooth_angle_rad"])
    ds = (0.0, 0.0, 0.0) if prev_smooth is None else tuple(a - b for a, b in zip(smooth, prev_smooth))
    return {
        "t": _num(tr["time_s"], 4), "f": tr["frame"],
        "dx": _num(tr["dx_px"], 3), "dy": _num(tr["dy_px"], 3), "da": _num(tr["da_rad"] * DEG, 4),
        "sx": _num(ds[0], 3), "sy": _num(ds[1], 3), "sa": _num(ds[2] * DEG, 4),
        "cx": _num(tr["corr_x_px"], 2), "cy": _num(tr["corr_y_px"], 2), "lim": _num(tr["limit_factor"], 3),
        "gx": _num(tr["gain_x"], 4), "gy": _num(tr["gain_y"], 4), "ga": _num(tr["gain_angle"], 4),
        "tx": _num(tr["trust_x"], 3), "ty": _num(tr["trust_y"], 3), "ta": _num(tr["trust_angle"], 3),
        "inl": tr["inliers"], "fb": tr["fallback"] or "", "cut": int(bool(tr["scene_cut"])),
    }


def smooth_of(tr: dict) -> tuple[float, float, float]:
    return tr["smooth_x_px"], tr["smooth_y_px"], tr["smooth_angle_rad"]


def rows_of_columns(columns: dict) -> list[dict]:
    """Every frame of a trace read back as columns (:func:`~stabcli.diagnostics.dump.read_trace`)."""
    names = list(columns)
    n = len(columns["frame"])
    rows, prev = [], None
    for i in range(n):
        tr = {k: columns[k][i].item() if hasattr(columns[k][i], "item") else columns[k][i] for k in names}
        rows.append(view_row(tr, prev))
        prev = smooth_of(tr)
    return rows
