"""Diagnostics of a run: the trace file, the figures drawn from it and the overlay videos."""

import json
import os
import sys
from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest
from click.testing import CliRunner
from matplotlib.colors import to_rgb

from stabcli import SmoothingConfig, StabilizerConfig
from stabcli.diagnostics import (
    CompareTap,
    PlotTap,
    TraceRecorder,
    TraceWriter,
    TrackOverlayTap,
    plot_all,
    plot_features,
    plot_gain,
    plot_motion,
    plot_path,
    read_trace,
)
from stabcli.diagnostics.overlay import PALETTE
from stabcli.diagnostics.plots import RAW_COLOR, SMOOTH_COLOR
from stabcli.errors import StabError
from stabcli.io import StreamInfo
from stabcli.job import stabilize_file
from stabcli.synth import shaky_clip, write_clip
from stabcli.trace import FrameRecord

from .conftest import FPS, probe, read_frames
from .test_cli import run_cli

BLANK = (30, 31)  # frames of the clip made black


@pytest.fixture(scope="module")
def run(tmp_path_factory, handheld):
    """One stabilization of a shaky clip with two black frames, every tap attached."""
    d = tmp_path_factory.mktemp("diag")
    frames = [f.copy() for f in handheld[0]]
    for i in BLANK:
        frames[i][:] = 0
    src = d / "shaky clip.mp4"
    write_clip(str(src), frames, FPS)
    recorder = TraceRecorder()
    taps = [TraceWriter(d / "trace.csv"), TraceWriter(d / "trace.json"), recorder,
            PlotTap(d / "plots", title="shaky clip.mp4"), TrackOverlayTap(d / "tracks.mp4"),
            CompareTap(d / "compare.mp4")]
    result = stabilize_file(str(src), str(d / "out.mp4"), taps=taps)
    return {"dir": d, "src": src, "result": result, "records": recorder.records, "plots": taps[3].paths}


# ---------------------------------------------------------------- the trace file


@pytest.mark.parametrize("name", ["trace.csv", "trace.json"])
def test_trace_has_one_row_per_frame_matching_the_run(run, name):
    t = read_trace(run["dir"] / name)
    recs = run["records"]
    assert len(t["frame"]) == run["result"].frames_out == len(recs) == 90
    assert list(t["frame"]) == list(range(90))
    corr = np.array([r.correction for r in recs])
    # Exactly what was applied, not a rounded copy.
    for i, col in enumerate(("corr_x_px", "corr_y_px", "corr_angle_rad", "corr_log_scale")):
        assert np.array_equal(t[col], corr[:, i]), col
    assert np.array_equal(t["raw_x_px"], [r.raw_path[0] for r in recs])
    assert np.array_equal(t["dx_px"], [r.motion[0] for r in recs])
    assert np.array_equal(t["inliers"], [r.inliers for r in recs])
    assert np.array_equal(t["gain_y"], [r.gain[1] for r in recs])
    assert list(t["method"]) == [r.method for r in recs]


def test_csv_and_json_traces_agree(run):
    c, j = read_trace(run["dir"] / "trace.csv"), read_trace(run["dir"] / "trace.json")
    assert c.keys() == j.keys()
    for k in c:
        assert np.array_equal(c[k], j[k]), k


def test_json_trace_is_a_list_of_objects_with_units_in_names(run):
    doc = json.loads((run["dir"] / "trace.json").read_text())
    assert doc["format"] == "stabcli-trace" and doc["version"] == 1
    rows = doc["frames"]
    assert isinstance(rows, list) and len(rows) == 90
    assert {"frame", "time_s", "dx_px", "corr_x_px", "corr_angle_rad", "limit_factor", "gain_x",
            "innov_x_px", "features", "inliers", "method", "fallback", "scene_cut"} <= rows[0].keys()
    assert rows[10]["time_s"] == pytest.approx(10 / FPS, abs=1e-3)


def test_fallback_reasons_are_in_the_trace(run):
    t = read_trace(run["dir"] / "trace.csv")
    failed = {int(f): str(r) for f, r in zip(t["frame"], t["fallback"]) if r}
    assert failed.get(BLANK[0]) == "blank or featureless frame"
    assert failed.get(BLANK[1]) == "blank or featureless frame"
    assert failed.get(BLANK[1] + 1) == "previous frame blank"
    # The rest of the clip tracks fine: a fallback column that was always set would say nothing.
    assert len(failed) <= 4
    assert t["method"][BLANK[0]] == "hold"


def _record(i: int, gain=np.nan, failure=None) -> FrameRecord:
    v = np.array([0.5 * i, -1.0, 1e-3, 0.0])
    return FrameRecord(i, i / FPS, v, v, v, v, 1.0, 200, 190, 180, "lk", failure, False, gain=np.full(4, gain),
                       innovation=v)


def test_json_trace_is_valid_after_every_frame_even_unclosed(tmp_path):
    w = TraceWriter(tmp_path / "t.json")
    partial = w.target.write_path  # rows go to the hidden partial file until close() puts it in place
    w.start(None)
    doc = json.loads(open(partial).read())
    assert doc["format"] == "stabcli-trace" and doc["frames"] == [] and "stabcli" in doc["meta"]
    for i in range(3):
        w.add(_record(i, failure="only 7 inliers" if i == 1 else None))
        rows = json.loads(open(partial).read())["frames"]  # a crash now would leave this file
        assert [r["frame"] for r in rows] == list(range(i + 1))
    assert not (tmp_path / "t.json").exists()
    w.close()
    assert not os.path.exists(partial)
    t = read_trace(tmp_path / "t.json")
    assert list(t["fallback"]) == ["", "only 7 inliers", ""]
    # No Kalman gain (another smoother): null in JSON, NaN when read back, never the text "NaN".
    assert "NaN" not in (tmp_path / "t.json").read_text()
    assert np.isnan(t["gain_x"]).all()


def test_interrupted_run_leaves_a_complete_trace_and_playable_overlay(tmp_path, handheld):
    src = tmp_path / "in.mp4"
    write_clip(str(src), handheld[0][:40], FPS)

    class CtrlC:
        needs_tracks = False

        def start(self, info):
            pass

        def frame(self, rec, source, out):
            if rec.index == 19:
                raise KeyboardInterrupt

        def close(self):
            pass

    taps = [TraceWriter(tmp_path / "t.json"), TrackOverlayTap(tmp_path / "tracks.mp4"), CtrlC()]
    result = stabilize_file(str(src), str(tmp_path / "out.mp4"), taps=taps)
    assert result.interrupted
    assert len(read_trace(tmp_path / "t.json")["frame"]) == 20
    assert probe(tmp_path / "tracks.mp4")["frames"] == 20


def test_bad_trace_paths_fail_with_a_reason(tmp_path):
    with pytest.raises(StabError, match="must end in .csv or .json"):
        TraceWriter(tmp_path / "t.txt")
    with pytest.raises(StabError, match="no such file"):
        read_trace(tmp_path / "missing.csv")
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(StabError, match="not a stabcli trace"):
        read_trace(tmp_path / "other.csv")
    (tmp_path / "broken.json").write_text("[{")
    with pytest.raises(StabError, match="not a JSON trace"):
        read_trace(tmp_path / "broken.json")


# ---------------------------------------------------------------- figures


def _lines(ax):
    return {ln.get_label(): ln for ln in ax.get_lines()}


def _is_red(c):
    r, g, b = to_rgb(c)
    return r > 0.6 and g < 0.4 and b < 0.4


def _is_green(c):
    r, g, b = to_rgb(c)
    return g > 0.5 and r < 0.4 and b < 0.4


def test_motion_plot_raw_red_smoothed_green_with_units(run):
    t = read_trace(run["dir"] / "trace.csv")
    fig = plot_motion(t, "shaky clip.mp4")
    assert "shaky clip.mp4" in fig.get_suptitle()
    axes = fig.get_axes()
    assert [ax.get_ylabel() for ax in axes] == ["dx (px)", "dy (px)", "d angle (deg)"]
    assert axes[-1].get_xlabel() == "frame"
    raw, smooth = _lines(axes[0])["raw (measured)"], _lines(axes[0])["smoothed"]
    assert _is_red(raw.get_color()) and raw.get_color() == RAW_COLOR
    assert _is_green(smooth.get_color()) and smooth.get_color() == SMOOTH_COLOR
    assert np.allclose(raw.get_ydata(), t["dx_px"])
    # Smoothed motion is the frame-to-frame difference of the smoothed path.
    assert np.allclose(smooth.get_ydata()[1:], np.diff(t["smooth_x_px"]))
    # Angles are shown in degrees.
    assert np.allclose(_lines(axes[2])["raw (measured)"].get_ydata(), np.degrees(t["da_rad"]))
    # Stabilizing means the green line moves far less than the red one.
    assert np.std(smooth.get_ydata()) < 0.5 * np.std(raw.get_ydata())


def test_path_plot_draws_the_crop_budget(run):
    t = read_trace(run["dir"] / "trace.csv")
    fig = plot_path(t, "clip", crop_percent=10, size=(320, 180))
    axes = fig.get_axes()
    assert [ax.get_ylabel() for ax in axes[::2]] == ["x (px)", "y (px)", "angle (deg)"]
    assert all(_is_red(_lines(ax)["raw camera"].get_color()) for ax in axes[::2])
    assert all(_is_green(_lines(ax)["smoothed camera"].get_color()) for ax in axes[::2])
    corr_x, corr_y = axes[1], axes[3]
    assert corr_x.get_ylabel() == "correction x (px)"
    # 10 % crop of 320 x 180: 16 px of slack left and right, 9 px up and down.
    levels_x = sorted({round(float(ln.get_ydata()[0]), 6) for ln in corr_x.get_lines() if ln.get_linestyle() == "--"})
    levels_y = sorted({round(float(ln.get_ydata()[0]), 6) for ln in corr_y.get_lines() if ln.get_linestyle() == "--"})
    assert levels_x == [-16.0, 16.0] and levels_y == [-9.0, 9.0]
    assert np.array_equal(_lines(corr_x)["applied"].get_ydata(), t["corr_x_px"])
    # Without a frame size there is no budget to draw.
    no_size = plot_path(t, "clip", crop_percent=10, size=None).get_axes()[1]
    assert not [ln for ln in no_size.get_lines() if ln.get_linestyle() == "--"]


def test_gain_and_feature_plots(run):
    t = read_trace(run["dir"] / "trace.csv")
    gain_ax = plot_gain(t, "clip").get_axes()[0]
    assert gain_ax.get_ylabel().startswith("Kalman gain")
    # One time constant for every axis: their gains coincide, drawn as the one curve they are.
    assert [k for k in _lines(gain_ax) if not k.startswith("_")] == ["gain x, y, angle, scale (equal)"]
    g = _lines(gain_ax)["gain x, y, angle, scale (equal)"].get_ydata()
    assert 0 < g[-1] < g[1] <= 1  # the filter settles from trusting each frame to averaging
    ax = plot_features(t, "clip").get_axes()[0]
    assert {"features", "tracked", "inliers"} <= _lines(ax).keys()
    marks = [c for c in ax.collections if c.get_label().startswith("fallback")]
    failed = t["frame"][t["fallback"] != ""]
    assert len(marks) == 1 and marks[0].get_label() == f"fallback ({len(failed)} frames)"
    assert sorted(marks[0].get_offsets()[:, 0]) == list(failed)
    assert {*BLANK, BLANK[-1] + 1} <= set(failed)


def test_the_trace_and_the_gain_figure_say_how_far_the_plan_followed_its_motion_model(tmp_path, handheld):
    """planner-hp plans its predicted frames from a motion model as far as the model has lately
    earned it: the trace's trust columns say how far, and the gain figure draws them."""
    from stabcli.smoothing.planner import HIGHPASS

    src = tmp_path / "in.mp4"
    write_clip(str(src), handheld[0], FPS)
    traces = {}
    for smoother in ("planner-hp", "kalman"):
        cfg = StabilizerConfig().with_(smoothing=SmoothingConfig(method=smoother))
        csv_path = tmp_path / f"{smoother}.csv"
        stabilize_file(str(src), str(tmp_path / f"{smoother}.mp4"), cfg, taps=[TraceWriter(csv_path)])
        traces[smoother] = read_trace(csv_path)
    t = traces["planner-hp"]
    trust = np.stack([t[f"trust_{k}"] for k in ("x", "y", "angle")], 1)
    warm = round(HIGHPASS.ar_warmup_s * FPS)
    assert (trust[:warm] == 0).all()  # a shot's first seconds: no model yet, the pose is held
    assert ((trust >= 0) & (trust <= 1)).all()
    assert trust[warm:].mean() > 0.5  # on steady shake the model soon predicts better than the hold
    axes = plot_gain(t, "clip").get_axes()
    assert len(axes) == 4 and axes[3].get_ylabel().startswith("forecast followed")
    assert {"x", "y", "angle"} <= _lines(axes[3]).keys()
    # kalman has no motion model: empty columns, and no panel for it.
    assert all(np.isnan(traces["kalman"][f"trust_{k}"]).all() for k in ("x", "y", "angle"))
    assert len(plot_gain(traces["kalman"], "clip").get_axes()) == 3
    # A trace of a stabcli from before the columns reads back with them empty.
    lines = (tmp_path / "planner-hp.csv").read_text().splitlines()
    names = lines[1].split(",")
    keep = [i for i, n in enumerate(names) if not n.startswith("trust_")]
    old = tmp_path / "old.csv"
    old.write_text("\n".join([lines[0]] + [",".join(row.split(",")[i] for i in keep) for row in lines[1:]]) + "\n")
    assert np.isnan(read_trace(old)["trust_x"]).all() and len(plot_gain(read_trace(old), "clip").get_axes()) == 3


def test_gain_plot_says_so_without_a_kalman_filter(tmp_path, handheld):
    src = tmp_path / "in.mp4"
    write_clip(str(src), handheld[0][:20], FPS)
    rec = TraceRecorder()
    cfg = StabilizerConfig().with_(smoothing=SmoothingConfig(method="none"))
    stabilize_file(str(src), str(tmp_path / "out.mp4"), cfg, taps=[rec])
    ax = plot_gain(rec.columns(), "clip").get_axes()[0]
    assert not ax.get_lines()
    assert any("no Kalman gain" in txt.get_text() for txt in ax.texts)


def test_plot_tap_writes_png_figures(run):
    names = [p.rsplit("/", 1)[-1] for p in run["plots"]]
    assert names == ["motion.png", "path.png", "gain.png", "features.png", "summary.png"]
    for p in run["plots"]:
        with open(p, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    # The tap knew the frame size from the stream: its path figure has budget lines (checked above
    # for plot_path itself); no global pyplot figure was left behind.
    if "matplotlib.pyplot" in sys.modules:
        assert not sys.modules["matplotlib.pyplot"].get_fignums()


def test_plot_all_writes_pdf(run, tmp_path):
    t = read_trace(run["dir"] / "trace.json")
    paths = plot_all(t, tmp_path / "pdf", "clip", ext="pdf", size=(320, 180), stem="clip")
    assert paths[0].endswith("/clip_motion.pdf")
    for p in paths:
        with open(p, "rb") as f:
            assert f.read(5) == b"%PDF-"


def test_empty_trace_is_refused(tmp_path):
    TraceWriter(tmp_path / "empty.csv").close()
    with pytest.raises(StabError, match="no frames"):
        plot_all(read_trace(tmp_path / "empty.csv"), tmp_path / "p")


# ---------------------------------------------------------------- overlay videos


def test_track_overlay_has_every_source_frame_with_marks(run):
    p, src = probe(run["dir"] / "tracks.mp4"), probe(run["src"])
    assert p["frames"] == src["frames"] == 90
    assert (p["width"], p["height"]) == (src["width"], src["height"])
    assert p["audio"] == []
    over, orig = read_frames(run["dir"] / "tracks.mp4"), read_frames(run["src"])
    # The source picture (not the stabilized one) under the marks: most pixels unchanged.
    diff = np.abs(over[50].astype(int) - orig[50].astype(int)).max(axis=2)
    assert 0.02 < (diff > 40).mean() < 0.5


def test_compare_video_is_twice_as_wide(run):
    p = probe(run["dir"] / "compare.mp4")
    assert (p["width"], p["height"], p["frames"]) == (640, 180, 90)
    frames = read_frames(run["dir"] / "compare.mp4")
    out = read_frames(run["dir"] / "out.mp4")
    # Right half is the stabilized output, label aside.
    right = frames[60][40:, 330:].astype(int)
    assert np.abs(right - out[60][40:, 10:].astype(int)).mean() < 6


def test_compare_video_of_portrait_clip_is_side_by_side(tmp_path):
    # Stacked, a portrait clip made a strip twice its height (1080x3840 for a phone's 1080x1920).
    frames, _ = shaky_clip(12, (180, 320), FPS, shake_px=2.0, seed=5)
    src = tmp_path / "portrait.mp4"
    write_clip(str(src), frames, FPS)
    stabilize_file(str(src), str(tmp_path / "out.mp4"), taps=[CompareTap(tmp_path / "cmp.mp4")])
    p = probe(tmp_path / "cmp.mp4")
    assert (p["width"], p["height"], p["frames"]) == (360, 320, 12)


def _compare_of_flat_frames(tmp_path, width: int, height: int, n: int) -> dict:
    """Probe of a CompareTap video made from ``n`` flat frames of ``width`` x ``height``."""
    info = StreamInfo(width=width, height=height, fps=FPS, time_base=Fraction(1, 30), frame_count=None,
                      codec="h264", pix_fmt="yuv420p")
    tap = CompareTap(tmp_path / "c.mp4")
    tap.start(info)
    img = np.full((height, width, 3), 100, np.uint8)
    for i in range(n):
        tap.frame(_record(i), img, img)
    tap.close()
    return probe(tmp_path / "c.mp4")


def test_compare_video_of_a_panorama_is_stacked(tmp_path):
    p = _compare_of_flat_frames(tmp_path, 960, 320, 1)
    assert (p["width"], p["height"]) == (960, 640)


def test_compare_video_is_scaled_to_1920_wide(tmp_path):
    p = _compare_of_flat_frames(tmp_path, 1280, 720, 3)
    assert (p["width"], p["height"], p["frames"]) == (1920, 540, 3)


def _tracked(i, prev, curr, inl):
    return replace(_record(i), tracks=(np.array(prev, float), np.array(curr, float), np.array(inl)))


def test_trails_follow_points_and_mark_outliers(tmp_path):
    tap = TrackOverlayTap(tmp_path / "t.mp4", trail_frames=10)
    img = np.full((180, 320, 3), 128, np.uint8)
    # Two points move right by 2 px a frame; the second is an outlier of the fit.
    for i in range(15):
        prev = [(50 + 2 * i, 60), (200 + 2 * i, 100)]
        curr = [(52 + 2 * i, 60.3), (202 + 2 * i, 100)]
        out = tap.render(_tracked(i, prev, curr, [True, False]), img)
    trails = tap.trails
    assert [tid for tid, _ in trails] == [0, 1]  # the same two tracks all along, one colour each
    assert all(len(pts) == 10 for _, pts in trails)  # the last 10 positions
    assert np.allclose(trails[0][1][-1], (80, 60.3)) and np.allclose(trails[0][1][0], (62, 60.3))
    # Inlier: a filled dot in its track colour (never red); outlier: a red x.
    assert tuple(int(v) for v in out[60, 80]) == PALETTE[0]
    assert not _is_red(np.array(PALETTE[0][::-1]) / 255)
    b, g, r = (int(v) for v in out[100, 230])
    assert r > 200 and g < 80 and b < 80
    # A point that does not continue a trail (re-seeded elsewhere) starts a new one.
    tap.render(_tracked(15, [(10, 10)], [(11, 10)], [True]), img)
    assert [tid for tid, _ in tap.trails] == [2] and len(tap.trails[0][1]) == 2
    # A frame without tracks (fallback) clears the trails.
    tap.render(_record(16), img)
    assert tap.trails == []


def test_the_overlay_outlines_what_was_found_fixed_to_the_camera(tmp_path):
    from stabcli.diagnostics.overlay import FIXED_BGR

    tap = TrackOverlayTap(tmp_path / "t.mp4")
    img = np.full((180, 320, 3), 128, np.uint8)
    rec = replace(_tracked(0, [(150, 90)], [(151, 90)], [True]), fixed_share=0.05,
                  fixed_rects=np.array([[260.0, 60.0, 40.0, 20.0]]))
    out = tap.render(rec, img)
    assert tuple(int(v) for v in out[60, 280]) == FIXED_BGR  # the outline
    inside = out[70, 280].astype(int)
    assert inside[0] > 128 + 20 and not np.array_equal(inside, FIXED_BGR)  # tinted, still see-through
    assert tuple(int(v) for v in tap.render(_tracked(1, [(150, 90)], [(151, 90)], [True]), img)[60, 280]) \
        == (128, 128, 128)  # nothing found, nothing drawn


def _gain_trace(gains: dict) -> dict:
    """A trace whose per-axis gains are ``gains`` (axis -> value per frame)."""
    rec = TraceRecorder()
    for i in range(10):
        rec.add(_record(i))
    t = rec.columns()
    for key, g in gains.items():
        t[f"gain_{key}"] = np.asarray(g, float)
    return t


def test_gains_are_drawn_once_each_distinct_curve():
    same = np.linspace(1, 0.2, 10)
    ax = plot_gain(_gain_trace({k: same for k in ("x", "y", "angle", "scale")})).get_axes()[0]
    assert [ln.get_label() for ln in ax.get_lines()] == ["gain x, y, angle, scale (equal)"]
    ax = plot_gain(_gain_trace({"x": same, "y": same, "angle": same / 2, "scale": same / 3})).get_axes()[0]
    assert [ln.get_label() for ln in ax.get_lines()] == ["gain x, y (equal)", "gain angle", "gain scale"]


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_legends_sit_beside_the_data_not_on_it(run):
    from stabcli.diagnostics.plots import plot_summary

    t = read_trace(run["dir"] / "trace.csv")
    figures = [plot_motion(t), plot_path(t, size=(320, 180)), plot_gain(t), plot_features(t),
               plot_summary(t, size=(320, 180))]
    for fig in figures:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        panels = [ax.get_window_extent(renderer) for ax in fig.get_axes()]
        legends = [ax.get_legend() for ax in fig.get_axes() if ax.get_legend() is not None]
        assert legends, fig.get_suptitle()
        for legend in legends:
            box = legend.get_window_extent(renderer)
            assert not any(_overlaps(box, p) for p in panels), fig.get_suptitle()
            assert 0 <= box.x0 and box.x1 <= fig.bbox.x1 + 1  # and inside the page


@pytest.mark.parametrize("smoother,gain",
                         [("planner-hp", True), ("kalman", True), ("lag", True), ("l1", False), ("none", False)])
def test_gain_figure_only_where_there_is_a_gain(tmp_path, handheld, smoother, gain):
    from stabcli.diagnostics.report import figure_paths

    src = tmp_path / "in.mp4"
    write_clip(str(src), handheld[0][:30], FPS)
    planned = figure_paths(tmp_path / "plots", smoother=smoother)
    tap = PlotTap(tmp_path / "plots", smoother=smoother)
    cfg = StabilizerConfig().with_(smoothing=SmoothingConfig(method=smoother))
    if smoother == "l1":
        from stabcli.settings import build_config

        cfg = build_config("l1", 0.4, 15, "similarity", None, "replicate", 640)
    stabilize_file(str(src), str(tmp_path / "out.mp4"), cfg, taps=[tap])
    assert tap.paths == planned
    assert any(p.endswith("gain.png") for p in tap.paths) == gain
    assert sorted(os.listdir(tmp_path / "plots")) == sorted(os.path.basename(p) for p in planned)


def test_traces_say_what_made_them_and_the_zoom_of_every_frame(tmp_path, handheld):
    from stabcli.diagnostics.dump import read_trace_meta
    from stabcli.diagnostics.plots import budget_from_trace

    src = tmp_path / "in.mp4"
    write_clip(str(src), handheld[0][:45], FPS)
    for name in ("t.csv", "t.json"):
        code, text = run_cli(src, "-o", tmp_path / f"o_{name}.mp4", "--transforms", tmp_path / name,
                             "--crop", "auto", "--max-zoom", "1.2", "-q")
        assert code == 0, text
        meta = read_trace_meta(tmp_path / name)
        assert (meta["width"], meta["height"], meta["fps"], meta["frames"]) == (320, 180, FPS, 45)
        assert meta["smoother"] == SmoothingConfig().method and meta["auto_crop"] and meta["input"].endswith("in.mp4")
        t = read_trace(tmp_path / name)
        zoom = t["zoom"]
        # --crop auto chose one zoom for the clip, recorded on every frame; the budget lines follow it.
        assert np.isfinite(zoom).all() and np.ptp(zoom) == 0 and 1.0 <= zoom[0] <= 1.2
        bx, by = budget_from_trace(t, 10.0, (320, 180))
        assert bx == pytest.approx((1 - 1 / zoom[0]) * 160)
    assert (tmp_path / "t.csv").read_text().startswith("# stabcli-trace 1 {")


def test_plot_needs_no_retyped_size_or_crop(tmp_path, handheld):
    from stabcli.cli.tools import main as app

    src = tmp_path / "in.mp4"
    write_clip(str(src), handheld[0][:30], FPS)
    assert run_cli(src, "-o", tmp_path / "o.mp4", "--transforms", tmp_path / "t.csv", "-q")[0] == 0
    res = CliRunner().invoke(app, ["plot", str(tmp_path / "t.csv"), "-o", str(tmp_path / "figs")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "figs" / "path.png").stat().st_size > 10_000
