"""`stabcli detect` and `stabilize --motion-file`: the first pass kept as a file (vid.stab's .trf)."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli.tools import main as app
from stabcli.synth import shaky_clip, write_clip

from .conftest import FPS, read_frames
from .test_cli import one_line_error, run_cli


def detect(*args):
    res = CliRunner().invoke(app, ["detect", *map(str, args)], catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    d = tmp_path_factory.mktemp("motionfile")
    frames, _ = shaky_clip(90, (320, 180), FPS, shake_px=3.0, shake_deg=0.3, seed=12)
    path = d / "in.mkv"
    write_clip(str(path), frames, FPS)
    return path


@pytest.fixture(scope="module")
def motion(clip):
    path = clip.parent / "motion.json"
    code, _, err = detect(clip, "-o", path, "-q")
    assert code == 0, err
    return path


def test_the_file_is_versioned_json_with_one_row_per_frame(motion):
    doc = json.loads(motion.read_text())
    assert doc["format"] == "stabcli-motion" and doc["version"] == 1
    assert (doc["width"], doc["height"], doc["fps"], doc["frames"]) == (320, 180, FPS, 90)
    assert len(doc["rows"]) == 90 and doc["columns"][:4] == ["dx_px", "dy_px", "da_rad", "ds_log"]
    assert doc["rows"][0][doc["columns"].index("method")] == "first"


@pytest.mark.parametrize("extra", [["--smoother", "l1"], ["--crop", "auto"],
                                   ["--smoother", "kalman", "--crop", "auto"],
                                   [], ["--crop", "3"], ["--smoother", "kalman", "--crop", "3", "--max-zoom", "1.1"]])
def test_detect_then_motion_file_renders_what_one_command_renders(clip, motion, tmp_path, extra):
    # FFV1 (lossless): the frames compared are the stabilizer's own (x264 now and then encodes the
    # same pictures differently within one process). A live smoother given the motion runs its own
    # one-pass pipeline, crop limiter and feedback included (a small crop makes the limiter act).
    one, two = tmp_path / "one.mkv", tmp_path / "two.mkv"
    assert run_cli(clip, "-o", one, "-q", "--codec", "ffv1", *extra)[0] == 0
    code, text = run_cli(clip, "-o", two, "-q", "--codec", "ffv1", "--motion-file", motion, *extra)
    assert code == 0, text
    a, b = read_frames(one), read_frames(two)
    assert len(a) == len(b) == 90 and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_detect_takes_the_fixed_layer_options_of_stabilize(clip, motion, tmp_path):
    path = tmp_path / "fixed.json"
    opts = ["--ignore", "0,0,80,20", "--no-auto-ignore"]
    assert detect(clip, "-o", path, "-q", *opts)[0] == 0
    one, two = tmp_path / "one.mkv", tmp_path / "two.mkv"
    assert run_cli(clip, "-o", one, "-q", "--codec", "ffv1", "--crop", "auto", *opts)[0] == 0
    code, text = run_cli(clip, "-o", two, "-q", "--codec", "ffv1", "--crop", "auto", "--motion-file", path, *opts)
    assert code == 0, text
    assert all(np.array_equal(x, y) for x, y in zip(read_frames(one), read_frames(two)))
    # The default file was measured with the detection on: refused for a run that turns it off.
    code, text = run_cli(clip, "-o", tmp_path / "x.mp4", "-q", "--motion-file", motion, "--no-auto-ignore")
    assert code == 1 and "other motion settings (auto_ignore)" in one_line_error(text)


def test_a_motion_file_lets_a_pipe_take_an_offline_smoother(clip, motion, tmp_path):
    out = tmp_path / "piped.mp4"
    with open(clip, "rb") as f:
        res = subprocess.run([sys.executable, "-m", "stabcli", "-", "-o", str(out), "-q", "--smoother", "l1",
                              "--motion-file", str(motion)], stdin=f, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert len(read_frames(out)) == 90


def test_gzip_motion_files(clip, tmp_path):
    path = tmp_path / "m.json.gz"
    assert detect(clip, "-o", path, "-q")[0] == 0
    assert json.loads(gzip.decompress(path.read_bytes()))["frames"] == 90
    assert run_cli(clip, "-o", tmp_path / "o.mp4", "-q", "--motion-file", path, "--smoother", "l1")[0] == 0


def test_mismatched_or_damaged_motion_files_are_refused(clip, motion, tmp_path):
    other = tmp_path / "other.mkv"
    write_clip(str(other), shaky_clip(30, (160, 90), FPS, seed=1)[0], FPS)
    code, text = run_cli(other, "-o", tmp_path / "a.mp4", "--motion-file", motion, "--smoother", "l1", "-q")
    assert code == 1 and "measured on 320x180 pictures" in one_line_error(text)
    code, text = run_cli(clip, "-o", tmp_path / "b.mp4", "--motion-file", motion, "--analysis-width", "320", "-q")
    assert code == 1 and "other motion settings (analysis_width)" in one_line_error(text)
    doc = json.loads(motion.read_text())
    for name, change in (("newer.json", {"version": 99}), ("foreign.json", {"format": "trf"})):
        (tmp_path / name).write_text(json.dumps({**doc, **change}))
        code, text = run_cli(clip, "-o", tmp_path / "c.mp4", "--motion-file", tmp_path / name, "-q")
        assert code == 1 and ("newer than this stabcli" in text or "not a stabcli motion file" in text)
        assert not (tmp_path / "c.mp4").exists()
    (tmp_path / "cut.json").write_text(motion.read_text()[:500])
    code, text = run_cli(clip, "-o", tmp_path / "d.mp4", "--motion-file", tmp_path / "cut.json", "-q")
    assert code == 1 and "not a stabcli motion file" in one_line_error(text)


def test_detect_obeys_the_output_rule(clip, motion):
    code, _, err = detect(clip, "-o", motion, "-q")
    assert code == 1 and "already exists (use -y" in err
    code, _, err = detect(clip, "-o", clip.parent / "m.txt", "-q")
    assert code == 2 and "ends in .json" in err


@pytest.mark.parametrize("column, value", [(0, float("nan")), (1, 1e300), (2, float("inf")), (3, -5.0), (4, -1.0)])
@pytest.mark.parametrize("smoother", ["planner-hp", "l1"])
def test_a_motion_file_with_a_value_no_frame_pair_can_give_is_damaged(clip, motion, tmp_path, column, value,
                                                                      smoother):
    # JSON has no NaN: a stabcli never writes one. A row of NaN or 1e300 made every frame flat grey
    # (exit 0) and l1's linprog an internal error.
    doc = json.loads(motion.read_text())
    doc["rows"][5][column] = value
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    out = tmp_path / "o.mkv"
    code, text = run_cli(clip, "-o", out, "-q", "--motion-file", bad, "--smoother", smoother)
    assert code == 1 and f"{bad}: damaged motion file (row 5: {doc['columns'][column]}" in one_line_error(text)
    assert not out.exists()


def _scene_cut_yes(doc):
    doc["rows"][5][doc["columns"].index("scene_cut")] = "yes"


def _failure_dict(doc):
    doc["rows"][5][doc["columns"].index("failure")] = {"a": 1}


def _huge_count(doc):
    doc["rows"][5][doc["columns"].index("features")] = 99999999999999999999


@pytest.mark.parametrize("damage", [
    _scene_cut_yes, _failure_dict, _huge_count,  # "yes" was taken as a cut and changed the frames
    lambda doc: doc.update(analysis="x"), lambda doc: doc.update(version="1"),
    lambda doc: doc.update(fps=1e308), lambda doc: doc.update(fps="30"),
], ids=["scene_cut_yes", "failure_dict", "huge_count", "analysis_str", "version_str", "fps_1e308", "fps_str"])
def test_a_motion_file_with_a_field_of_the_wrong_kind_is_damaged(clip, motion, tmp_path, damage):
    """Each of these was an internal error ("please report it"), a false message, or taken."""
    doc = json.loads(motion.read_text())
    damage(doc)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    code, text = run_cli(clip, "-o", tmp_path / "o.mkv", "-q", "--motion-file", bad)
    assert code == 1 and f"{bad}: damaged motion file" in one_line_error(text)
    assert not (tmp_path / "o.mkv").exists()


def test_a_motion_file_or_trace_nested_a_thousand_deep_is_one_line(tmp_path, clip):
    from stabcli.cli.tools import main as tools

    deep = "[" * 100_000 + "]" * 100_000
    (tmp_path / "deep.json").write_text(deep)
    code, text = run_cli(clip, "-o", tmp_path / "o.mkv", "-q", "--motion-file", tmp_path / "deep.json")
    assert code == 1 and "not a stabcli motion file" in one_line_error(text)
    res = CliRunner().invoke(tools, ["plot", str(tmp_path / "deep.json"), "-o", str(tmp_path / "figs")])
    assert res.exit_code == 1 and "not a stabcli trace" in res.stderr and "internal error" not in res.stderr


def test_a_motion_file_with_fewer_rows_than_its_header_says_is_damaged(clip, motion, tmp_path):
    doc = json.loads(motion.read_text())
    doc["rows"] = doc["rows"][:10]
    bad = tmp_path / "short.json"
    bad.write_text(json.dumps(doc))
    code, text = run_cli(clip, "-o", tmp_path / "o.mkv", "-q", "--motion-file", bad)
    assert code == 1 and "damaged motion file (its header says 90 frames, it holds 10)" in one_line_error(text)


def test_a_motion_file_of_the_first_frames_is_refused_for_a_run_past_them(clip, tmp_path):
    part = tmp_path / "m5.json"
    assert detect(clip, "-o", part, "-q", "--max-frames", "5")[0] == 0
    for extra in ([], ["--max-frames", "6"], ["--smoother", "l1"]):
        out = tmp_path / "o.mkv"
        code, text = run_cli(clip, "-o", out, "-q", "--motion-file", part, *extra)
        assert code == 2 and "covers only the first 5 frames" in one_line_error(text) and "--max-frames 5" in text
        assert not out.exists()
    code, text = run_cli(clip, "-o", tmp_path / "ok.mkv", "-q", "--motion-file", part, "--max-frames", "5")
    assert code == 0, text
    assert len(read_frames(tmp_path / "ok.mkv")) == 5
    # detect --max-frames past the input's end measured all of it: nothing to refuse.
    whole = tmp_path / "all.json"
    assert detect(clip, "-o", whole, "-q", "--max-frames", "500")[0] == 0
    assert run_cli(clip, "-o", tmp_path / "all.mkv", "-q", "--motion-file", whole)[0] == 0


@pytest.mark.parametrize("smoother", ["planner-hp", "l1"])
def test_motion_that_runs_out_before_the_input_is_an_error_and_keeps_the_frames(clip, tmp_path, smoother):
    # A file that does not say it was cut (another stabcli, another input): known only when it runs out.
    part = tmp_path / "m5.json"
    assert detect(clip, "-o", part, "-q", "--max-frames", "5")[0] == 0
    doc = json.loads(part.read_text())
    del doc["max_frames"]
    part.write_text(json.dumps(doc))
    out = tmp_path / "o.mkv"
    code, text = run_cli(clip, "-o", out, "-q", "--motion-file", part, "--smoother", smoother)
    line = one_line_error(text)
    assert code == 1 and f"{part} covers only 5 frames and the input goes on" in line
    assert "did not decode" not in line and "holds the 5 frames done" in line
    assert len(read_frames(out)) == 5


@pytest.mark.parametrize("data", [b"", b"garbage garbage"], ids=["cut", "not-gzip"])
def test_a_damaged_gzip_motion_file_is_one_line_naming_it(clip, motion, tmp_path, data):
    bad = tmp_path / "m.json.gz"
    bad.write_bytes(gzip.compress(motion.read_bytes())[:100] if not data else b"\x1f\x8b" + data)
    out = tmp_path / "g.mp4"
    code, text = run_cli(clip, "-o", out, "-q", "--motion-file", bad)
    assert code == 1 and one_line_error(text) == (f"stabilize: error: {bad}: damaged motion file (its gzip data "
                                                  f"is cut off or corrupt)")


def test_a_motion_file_of_another_clip_is_an_error_where_it_parts_from_the_input(clip, motion, tmp_path):
    # Exit 0 with "did not decode as in the first pass" blamed the input for the motion file's frames.
    doc = json.loads(motion.read_text())
    doc["rows"][7][doc["columns"].index("time_s")] += 0.5
    other = tmp_path / "other.json"
    other.write_text(json.dumps(doc))
    out = tmp_path / "o.mkv"
    code, text = run_cli(clip, "-o", out, "-q", "--motion-file", other)
    line = one_line_error(text)
    assert code == 1 and f"frame 7 is not at the time {other} has for it" in line and "did not decode" not in line
    assert len(read_frames(out)) == 7


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_stopped_detect_keeps_the_motion_it_measured(tmp_path, sig):
    """A stop used to throw the whole pass away ("interrupted", nothing written): the frames measured
    are kept, marked as measured on that many, and a run of that many frames takes the file."""
    import os
    import signal

    from .conftest import StderrWatch, default_sigint

    long = tmp_path / "long.mp4"
    write_clip(str(long), shaky_clip(900, (320, 180), FPS, shake_px=3.0, seed=4)[0], FPS)
    out = tmp_path / "m.json"
    proc = subprocess.Popen([sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()", "detect", str(long),
                             "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=default_sigint)
    watch = StderrWatch(proc)
    assert watch.frames_done("long.mp4 motion"), watch.finish()
    os.kill(proc.pid, getattr(signal, sig))
    err = watch.finish()
    assert proc.returncode == 130, err
    line = [ln for ln in err.replace("\r", "\n").splitlines() if "error" in ln]
    assert len(line) == 1 and "Traceback" not in err, err
    n = json.loads(out.read_text())["max_frames"]
    assert 0 < n < 900 and f"the {n} frames measured are in {out}" in line[0], line
    code, text = run_cli(long, "-o", tmp_path / "o.mkv", "--motion-file", out, "--max-frames", n, "-q")
    assert code == 0, text
