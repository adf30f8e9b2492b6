"""Figures drawn from a trace (the columns of :func:`~stabcli.diagnostics.dump.read_trace`).

Every ``plot_*`` function takes the column dict and returns a
:class:`matplotlib.figure.Figure` built without pyplot, so nothing touches a
global backend or window state and any number of figures can be drawn from
threads or a server under Agg. matplotlib is imported inside the functions:
``stabilize --help`` and runs without plots never pay for it.

Colours are fixed across figures: the raw (measured, shaky) camera in red,
the smoothed camera in green, the crop budget as dashed black lines.
"""

from __future__ import annotations

import math
import os
import re
from collections import Counter

import numpy as np

from ..errors import StabError

RAW_COLOR = "#d62728"  # matplotlib "tab:red"
SMOOTH_COLOR = "#2ca02c"  # matplotlib "tab:green"
BUDGET_COLOR = "black"
FALLBACK_COLOR = "#d62728"
AXIS_COLORS = {"x": "#1f77b4", "y": "#ff7f0e", "angle": "#9467bd", "scale": "#8c564b"}

#: Figures written by :func:`~stabcli.diagnostics.report.plot_all`, in order (file name stems).
FIGURES = ("motion", "path", "gain", "features", "summary")


def crop_budget_px(crop_percent: float, size: tuple[int, int]) -> tuple[float, float]:
    """Largest translation correction (x, y) in pixels the crop can hide without a border.

    A crop of ``c`` percent zooms by ``1 / (1 - c/100)``; the window then has
    ``c/100 * width/2`` pixels of slack on each side (32 px for 10 % of 640).
    Rotation and zoom corrections use the same slack, so the real budget for
    a pure translation is smaller when the frame is also turned.
    """
    w, h = size
    return crop_percent / 100.0 * w / 2.0, crop_percent / 100.0 * h / 2.0


# ---------------------------------------------------------------- axes painters


def _smoothed_motion(t: dict, col: str) -> np.ndarray:
    """Frame-to-frame motion of the smoothed camera: the difference of its path."""
    p = t[col]
    return np.diff(p, prepend=p[:1]) if len(p) else p


_MOTION = {  # key -> (raw motion column, smooth path column, label, unit conversion)
    "x": ("dx_px", "smooth_x_px", "dx (px)", 1.0),
    "y": ("dy_px", "smooth_y_px", "dy (px)", 1.0),
    "angle": ("da_rad", "smooth_angle_rad", "d angle (deg)", 180.0 / math.pi),
}
_PATH = {
    "x": ("raw_x_px", "smooth_x_px", "x (px)", 1.0),
    "y": ("raw_y_px", "smooth_y_px", "y (px)", 1.0),
    "angle": ("raw_angle_rad", "smooth_angle_rad", "angle (deg)", 180.0 / math.pi),
}


def _mark_cuts(ax, t: dict) -> None:
    for f in t["frame"][t["scene_cut"]]:
        ax.axvline(f, color="0.5", linestyle=":", linewidth=1.0)


def _draw_motion(ax, t: dict, key: str) -> None:
    raw_col, smooth_col, label, k = _MOTION[key]
    ax.plot(t["frame"], t[raw_col] * k, color=RAW_COLOR, linewidth=0.9, label="raw (measured)")
    ax.plot(t["frame"], _smoothed_motion(t, smooth_col) * k, color=SMOOTH_COLOR, linewidth=1.4, label="smoothed")
    _mark_cuts(ax, t)
    ax.set_ylabel(label)
    ax.set_title(f"frame-to-frame motion, {key}", fontsize="medium")


def _draw_path(ax, t: dict, key: str) -> None:
    raw_col, smooth_col, label, k = _PATH[key]
    ax.plot(t["frame"], t[raw_col] * k, color=RAW_COLOR, linewidth=0.9, label="raw camera")
    ax.plot(t["frame"], t[smooth_col] * k, color=SMOOTH_COLOR, linewidth=1.4, label="smoothed camera")
    _mark_cuts(ax, t)
    ax.set_ylabel(label)
    ax.set_title(f"camera path, {key}", fontsize="medium")


def budget_from_trace(t: dict, crop_percent: float | None, size: tuple[int, int] | None):
    """The crop budget (x, y) in pixels per frame, from the zoom each frame was rendered with.

    Traces of an older stabcli have no ``zoom`` column: then the budget of
    ``crop_percent`` (one figure for every frame). None without a frame size.
    """
    if size is None:
        return None
    zoom = t.get("zoom")
    if zoom is not None and len(zoom) and np.isfinite(zoom).all():
        share = 1.0 - 1.0 / np.maximum(zoom, 1.0)
        if np.ptp(share) < 1e-9:  # one zoom for the whole run: one figure, a straight line
            return crop_budget_px(100.0 * float(share[0]), size)
        return share * size[0] / 2.0, share * size[1] / 2.0
    return crop_budget_px(crop_percent, size) if crop_percent else None


def _draw_correction(ax, t: dict, key: str, budget_px) -> None:
    col = {"x": "corr_x_px", "y": "corr_y_px"}[key]
    wanted = t[_PATH[key][1]] - t[_PATH[key][0]]
    ax.plot(t["frame"], wanted, color="0.6", linewidth=0.9, label="wanted (smoothed - raw)")
    ax.plot(t["frame"], t[col], color=AXIS_COLORS[key], linewidth=1.3, label="applied")
    if budget_px is not None:
        varies = np.ndim(budget_px) > 0
        for sign in (1, -1):
            label = None if sign < 0 else (f"crop budget (zoom used) up to +-{np.max(budget_px):.0f} px" if varies
                                            else f"crop budget +-{budget_px:.0f} px")
            if varies:  # --max-zoom: the budget follows the zoom each frame had
                ax.plot(t["frame"], sign * np.asarray(budget_px), color=BUDGET_COLOR, linestyle="--",
                        linewidth=1.0, label=label)
            else:
                ax.axhline(sign * budget_px, color=BUDGET_COLOR, linestyle="--", linewidth=1.0, label=label)
        # Room beyond the budget lines, so they show even when nothing comes near them.
        reach = max(float(np.max(budget_px)), float(np.nanmax(np.abs(np.r_[t[col], wanted]), initial=0.0))) or 1.0
        ax.set_ylim(-1.15 * reach, 1.15 * reach)
    _mark_cuts(ax, t)
    ax.set_ylabel(f"correction {key} (px)")
    ax.set_title(f"correction {key} against the crop budget", fontsize="medium")


def _draw_limit(ax, t: dict) -> None:
    ax.plot(t["frame"], t["limit_factor"], color="0.2", linewidth=1.2)
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("limit factor (1 = as wanted)")
    ax.set_title("share of the wanted correction applied", fontsize="medium")


def has_gain(t: dict) -> bool:
    """Does the trace hold a Kalman gain (kalman, kalman-cv, imm, lag and the planners record one)?"""
    return any(np.isfinite(t[f"gain_{key}"]).any() for key in ("x", "y", "angle", "scale"))


def _draw_gain(ax, t: dict) -> None:
    """One curve per distinct gain: the four axes share one time constant, so their gains coincide.

    Four identical curves drawn over each other would show only the last
    colour and suggest that three axes are missing.
    """
    curves: list[tuple[list[str], np.ndarray]] = []
    for key in ("x", "y", "angle", "scale"):
        g = t[f"gain_{key}"]
        if not np.isfinite(g).any():
            continue
        for keys, other in curves:
            if np.allclose(g, other, rtol=0, atol=1e-9, equal_nan=True):
                keys.append(key)
                break
        else:
            curves.append(([key], g))
    for keys, g in curves:
        label = f"gain {', '.join(keys)}" + (" (equal)" if len(keys) > 1 else "")
        ax.plot(t["frame"], g, color=AXIS_COLORS[keys[0]], linewidth=1.2, label=label)
    if not curves:
        ax.text(0.5, 0.5, "no Kalman gain in this trace (this smoother has no Kalman filter)", transform=ax.transAxes,
                ha="center", va="center", color="0.4")
    _mark_cuts(ax, t)
    ax.set_ylabel("Kalman gain (0..1)")
    ax.set_title("Kalman position gain per axis", fontsize="medium")


def has_trust(t: dict) -> bool:
    """Does the trace say how far a motion model's forecast was followed (planner-hp records it)?"""
    return any(np.isfinite(t.get(f"trust_{key}", ())).any() for key in ("x", "y", "angle"))


def _draw_trust(ax, t: dict) -> None:
    for key in ("x", "y", "angle"):
        trust = t[f"trust_{key}"]
        if np.isfinite(trust).any():
            ax.plot(t["frame"], trust, color=AXIS_COLORS[key], linewidth=1.1, label=f"{key}")
    _mark_cuts(ax, t)
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("forecast followed (0..1)")
    ax.set_title("motion model: share of its forecast the plan followed (0: the pose held)", fontsize="medium")


def _draw_innovation(ax, t: dict) -> None:
    for key in ("x", "y"):
        ax.plot(t["frame"], t[f"innov_{key}_px"], color=AXIS_COLORS[key], linewidth=1.0, label=f"innovation {key}")
    _mark_cuts(ax, t)
    ax.set_ylabel("innovation (px)")
    ax.set_title("Kalman innovation (measured - predicted)", fontsize="medium")


def _fallback_summary(t: dict) -> str:
    reasons = Counter(re.sub(r"\d+(\.\d+)?", "N", r) for r in t["fallback"] if r)
    return "; ".join(f"{k}: {v}" for k, v in reasons.most_common(3))


def _draw_features(ax, t: dict) -> None:
    f = t["frame"]
    ax.plot(f, t["features"], color="0.55", linewidth=1.0, label="features")
    ax.plot(f, t["tracked"], color=AXIS_COLORS["x"], linewidth=1.0, label="tracked")
    ax.plot(f, t["inliers"], color=SMOOTH_COLOR, linewidth=1.3, label="inliers")
    failed = t["fallback"] != ""
    if failed.any():
        ax.scatter(f[failed], t["inliers"][failed], marker="x", color=FALLBACK_COLOR, zorder=3,
                   label=f"fallback ({int(failed.sum())} frames)")
        for x in f[failed]:
            ax.axvline(x, color=FALLBACK_COLOR, alpha=0.15, linewidth=2.0)
        ax.text(0.01, 0.97, _fallback_summary(t), transform=ax.transAxes, va="top", fontsize="small",
                color=FALLBACK_COLOR)
    _mark_cuts(ax, t)
    ax.set_ylim(bottom=0)
    ax.set_ylabel("points per frame")
    ax.set_title("features tracked and inliers", fontsize="medium")


# ---------------------------------------------------------------- figures


def _without_env_backend() -> None:
    """Forget ``MPLBACKEND`` before matplotlib is first imported: the figures are drawn on their own Agg
    canvas and never use a backend, and a misspelt one made the import fail (after a whole run under --plot)."""
    import sys

    if "matplotlib" not in sys.modules:
        os.environ.pop("MPLBACKEND", None)


def _figure(rows: int, cols: int, size_in: tuple[float, float], title: str, what: str):
    _without_env_backend()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, layout="constrained")
    FigureCanvasAgg(fig)  # a canvas of its own: no pyplot, no global backend
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    fig.suptitle(f"{title}: {what}" if title else what)
    return fig, axes


def _finish(axes) -> None:
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            # Beside the panel, not inside it: no corner of a panel is free of data on every clip.
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize="small",
                      frameon=False)
    for ax in axes[-1]:
        ax.set_xlabel("frame")


def require_frames(t: dict) -> None:
    """Refuse a trace with no frames (one line, the plots would be empty)."""
    if len(t.get("frame", ())) == 0:
        raise StabError("the trace has no frames to plot")


def plot_motion(trace: dict, title: str = ""):
    """Frame-to-frame motion dx, dy (px) and d angle (deg): raw red, smoothed green.

    Smoothed motion is the difference of the smoothed path from one frame to
    the next (what the steady camera moves per frame).
    """
    require_frames(trace)
    fig, axes = _figure(3, 1, (11, 7.5), title, "frame-to-frame motion")
    for ax, key in zip(axes[:, 0], ("x", "y", "angle")):
        _draw_motion(ax, trace, key)
    _finish(axes)
    return fig


def budget_use(t: dict, budget_px) -> tuple[np.ndarray, np.ndarray]:
    """Share of the crop budget (x/y translation) the wanted and the applied correction use, per frame."""
    bx, by = (np.maximum(np.asarray(b, float), 1e-9) for b in budget_px)
    wanted = np.maximum(np.abs(t["smooth_x_px"] - t["raw_x_px"]) / bx, np.abs(t["smooth_y_px"] - t["raw_y_px"]) / by)
    applied = np.maximum(np.abs(t["corr_x_px"]) / bx, np.abs(t["corr_y_px"]) / by)
    return wanted, applied


def _draw_budget_use(ax, t: dict, budget_px) -> None:
    if budget_px is None:
        ax.text(0.5, 0.5, "no frame size: budget unknown", transform=ax.transAxes, ha="center", va="center",
                color="0.4")
    else:
        wanted, applied = budget_use(t, budget_px)
        ax.plot(t["frame"], wanted, color="0.6", linewidth=0.9, label="wanted")
        ax.plot(t["frame"], applied, color="0.2", linewidth=1.2, label="applied")
        ax.axhline(1.0, color=BUDGET_COLOR, linestyle="--", linewidth=1.0, label="the crop's edge")
        from ..trace import HELD_CUT

        held = float(np.mean(t["limit_factor"] < 1.0 - HELD_CUT)) if len(t["limit_factor"]) else 0.0
        ax.set_title(f"crop budget used (x/y translation); held by it on {100 * held:.0f} % of the frames",
                     fontsize="medium")
    _mark_cuts(ax, t)
    ax.set_ylabel("share of the budget")


def plot_gain(trace: dict, title: str = "", crop_percent: float | None = 10.0,
              size: tuple[int, int] | None = None):
    """Kalman position gain per axis (the IMM's: its models' gains weighted by their probabilities,
    so it shows how hard the filter smoothed), the innovation in x and y (px), the share of the
    crop budget used (budget as in :func:`plot_path`) and, for a smoother with a motion model
    (planner-hp), how far its plan followed the model's forecast, against frame."""
    require_frames(trace)
    trust = has_trust(trace)
    fig, axes = _figure(4 if trust else 3, 1, (11, 11 if trust else 8.5), title, "Kalman filter and crop budget")
    _draw_gain(axes[0, 0], trace)
    _draw_innovation(axes[1, 0], trace)
    _draw_budget_use(axes[2, 0], trace, budget_from_trace(trace, crop_percent, size))
    if trust:
        # The planner plans its path; its Kalman filter only judges what is jitter.
        axes[0, 0].set_title("Kalman position gain per axis (the planner's reference filter)", fontsize="medium")
        _draw_trust(axes[3, 0], trace)
    _finish(axes)
    return fig


def plot_path(trace: dict, title: str = "", crop_percent: float | None = 10.0,
              size: tuple[int, int] | None = None, budget_px: tuple[float, float] | None = None):
    """Camera path x, y, angle (raw red, smoothed green) and the correction against the crop budget.

    The budget is ``budget_px`` (x, y) if given, else the one of the zoom each
    frame was rendered with (the trace's ``zoom`` column), or of ``crop_percent``
    for an older trace, for frames of ``size`` (w, h) (:func:`budget_from_trace`);
    with no size, the budget lines are left out.
    """
    require_frames(trace)
    if budget_px is None:
        budget_px = budget_from_trace(trace, crop_percent, size)
    fig, axes = _figure(3, 2, (14, 8.5), title, "camera path and correction")
    for ax, key in zip(axes[:, 0], ("x", "y", "angle")):
        _draw_path(ax, trace, key)
    for ax, key, b in zip(axes[:2, 1], ("x", "y"), budget_px or (None, None)):
        _draw_correction(ax, trace, key, b)
    _draw_limit(axes[2, 1], trace)
    _finish(axes)
    return fig


def plot_features(trace: dict, title: str = ""):
    """Features, tracked points and inliers per frame; fallback frames marked with red x."""
    require_frames(trace)
    fig, axes = _figure(1, 1, (11, 4), title, "motion estimation")
    _draw_features(axes[0, 0], trace)
    _finish(axes)
    return fig


def plot_summary(trace: dict, title: str = "", crop_percent: float | None = 10.0,
                 size: tuple[int, int] | None = None, budget_px: tuple[float, float] | None = None):
    """One page with every panel: motion, path, correction, gain and features."""
    require_frames(trace)
    if budget_px is None:
        budget_px = budget_from_trace(trace, crop_percent, size)
    fig, axes = _figure(5, 2, (15, 17), title, "stabilization summary")
    _draw_motion(axes[0, 0], trace, "x")
    _draw_motion(axes[0, 1], trace, "y")
    _draw_path(axes[1, 0], trace, "x")
    _draw_path(axes[1, 1], trace, "y")
    for ax, key, b in zip(axes[2], ("x", "y"), budget_px or (None, None)):
        _draw_correction(ax, trace, key, b)
    _draw_motion(axes[3, 0], trace, "angle")
    _draw_path(axes[3, 1], trace, "angle")
    if has_gain(trace):
        _draw_gain(axes[4, 0], trace)
    else:  # a smoother without a Kalman filter: the share of the correction applied instead
        _draw_limit(axes[4, 0], trace)
    _draw_features(axes[4, 1], trace)
    _finish(axes)
    return fig
