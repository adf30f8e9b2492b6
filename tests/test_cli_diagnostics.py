"""`stabilize` with its diagnostics options: every figure and dump a report needs, from one run."""

import pytest

from stabcli.diagnostics import read_trace

from .conftest import probe
from .test_cli import one_line_error, run_cli


@pytest.fixture(scope="module")
def diag_run(tmp_path_factory, clip_with_audio):
    d = tmp_path_factory.mktemp("diag")
    code, text = run_cli(clip_with_audio, "-o", d / "out.mp4", "-q", "--transforms", d / "t.json",
                         "--plot", d / "plots", "--plot-format", "svg", "--show-tracks", d / "tracks.mp4",
                         "--compare", d / "cmp.mp4")
    assert code == 0, text
    return d


def test_dump_has_a_row_per_frame(diag_run):
    t = read_trace(diag_run / "t.json")
    assert len(t["frame"]) == 90 and list(t["frame"][:3]) == [0, 1, 2]
    assert {"dx_px", "corr_x_px", "gain_x", "inliers", "fallback"} <= set(t)


def test_plots_are_written(diag_run):
    names = sorted(p.name for p in (diag_run / "plots").iterdir())
    assert names == ["features.svg", "gain.svg", "motion.svg", "path.svg", "summary.svg"]
    assert (diag_run / "plots" / "motion.svg").read_text().lstrip().startswith("<?xml")


def test_overlay_videos_have_every_frame(diag_run):
    tracks, cmp = probe(diag_run / "tracks.mp4"), probe(diag_run / "cmp.mp4")
    assert tracks["frames"] == cmp["frames"] == 90
    assert (cmp["width"], cmp["height"]) == (640, 180)  # side by side


def test_diagnostic_files_obey_the_overwrite_rule(tmp_path, clip_with_audio):
    (tmp_path / "t.csv").write_text("keep")
    code, text = run_cli(clip_with_audio, "-o", tmp_path / "o.mp4", "--transforms", tmp_path / "t.csv")
    assert code == 1 and "already exists" in one_line_error(text)
    assert (tmp_path / "t.csv").read_text() == "keep"


def test_bad_trace_extension_is_a_usage_error(tmp_path, clip_with_audio):
    code, text = run_cli(clip_with_audio, "-o", tmp_path / "o.mp4", "--transforms", tmp_path / "t.txt")
    assert code == 2 and "--transforms" in text
