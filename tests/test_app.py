"""The `stabcli` tool box as a user types it: `stabcli score` and `stabcli plot`."""

import json
import os
import pathlib
import subprocess
import sys

import pytest
from click.testing import CliRunner

from stabcli.cli.tools import main
from stabcli.config import SmoothingConfig, StabilizerConfig
from stabcli.diagnostics import TraceWriter
from stabcli.job import stabilize_file
from stabcli.synth import write_clip

from .conftest import FPS


def run_app(*args):
    res = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


def one_line_error(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("stabcli: error: ")
    return lines[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory, handheld):
    d = tmp_path_factory.mktemp("app")
    shaky, steady, trace = d / "shaky.mp4", d / "steady.mp4", d / "run.csv"
    write_clip(str(shaky), handheld[0][:60], FPS)
    stabilize_file(str(shaky), str(steady), taps=[TraceWriter(trace)])
    (d / "notes.txt").write_text("hello\n")
    (d / "fake.mp4").write_text("this is text, not a video\n" * 10)
    (d / "other.csv").write_text("time,value\n0,1\n")
    return {"shaky": shaky, "steady": steady, "trace": trace, "dir": d}


def test_help_lists_the_tools():
    code, out, _ = run_app("--help")
    assert code == 0
    assert "score" in out and "plot" in out and "stabilize INPUT -o OUTPUT" in out


def test_score_prints_a_table(files):
    code, out, err = run_app("score", files["shaky"], files["steady"])
    assert code == 0, err
    lines = out.splitlines()
    assert "60 frames" in lines[0]
    rows = {ln[:38].strip(): ln[38:].split() for ln in lines[2:]}
    stab_in, stab_out = (float(v) for v in rows["stability (0-1: share of slow motion)"])
    jit_in, jit_out = (float(v) for v in rows["jitter (px RMS, lower = steadier)"])
    assert stab_out > stab_in and jit_out < jit_in
    assert rows["cropping ratio (1 = no zoom)"][0] == "-"
    assert float(rows["cropping ratio (1 = no zoom)"][1]) == pytest.approx(0.9, abs=0.01)


def test_score_json(files):
    code, out, err = run_app("score", files["shaky"], files["steady"], "--json", "--max-frames", "30")
    assert code == 0, err
    r = json.loads(out)
    assert r["frames"] == 30 and r["output"] == str(files["steady"])
    assert {"stability", "input_stability", "cropping_ratio", "distortion", "itf_psnr_db", "jitter_px",
            "jitter_deg", "black_border_share"} <= r.keys()
    assert r["jitter_px"] < r["input_jitter_px"]


@pytest.mark.parametrize("which, reason", [("missing.mp4", "no such file"), ("fake.mp4", "fake.mp4"),
                                           ("notes.txt", "notes.txt")])
def test_score_bad_file_is_one_line_and_exit_1(files, which, reason):
    code, out, err = run_app("score", files["shaky"], files["dir"] / which)
    assert code == 1 and out == ""
    assert reason in one_line_error(err)


def test_score_usage_errors_exit_2(files):
    assert run_app("score", files["shaky"])[0] == 2
    assert run_app("score", files["shaky"], files["steady"], "--max-frames", "0")[0] == 2


@pytest.mark.parametrize("args, says", [
    (["detect", "in.mp4", "-o", "x.txt"], "Invalid value for -o: x.txt: a motion file ends in .json or .json.gz "
                                          "(stabcli detect --help lists the options)"),
    (["detect"], "Missing argument 'INPUT'. (stabcli detect --help lists the options)"),
    (["score", "a.mp4"], "Missing argument 'OUTPUT'. (stabcli score --help lists the options)"),
    (["plot", "run.csv", "-o", "p", "--size", "3by4"], "Invalid value for '--size': '3by4' is not WIDTHxHEIGHT"),
    (["bogus"], "No such command 'bogus'. (stabcli --help lists the options)"),
    (["--bogus"], "No such option '--bogus'."),
])
def test_usage_errors_are_one_line_as_stabilizes(tmp_path, args, says):
    # Through the console script's entry point: Click's own block (Usage:, Try ..., Error:) was shown.
    res = subprocess.run([sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()", *args],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert res.returncode == 2 and res.stdout == ""
    assert says in one_line_error(res.stderr)


def test_the_tool_box_alone_still_shows_its_help():
    res = subprocess.run([sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()"],
                         capture_output=True, text=True, timeout=60)
    assert "Commands:" in res.stdout + res.stderr and "error" not in res.stderr


def test_a_misspelt_mplbackend_never_stops_the_figures(files, tmp_path):
    """The figures use no backend; MPLBACKEND=nonsense made matplotlib's import fail: an internal error
    in `stabcli plot`, and under `stabilize --plot` only after the whole run."""
    import os

    env = {**os.environ, "MPLBACKEND": "nonsense"}
    res = subprocess.run([sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()", "plot",
                          str(files["trace"]), "-o", str(tmp_path / "figs")], capture_output=True, text=True,
                         timeout=120, env=env)
    assert res.returncode == 0 and (tmp_path / "figs" / "path.png").read_bytes()[:4] == b"\x89PNG", res.stderr


def test_plot_from_a_saved_trace(files, tmp_path):
    out_dir = tmp_path / "figs"
    code, out, err = run_app("plot", files["trace"], "-o", out_dir, "--format", "svg", "--size", "320x180",
                             "--title", "my clip")
    assert code == 0, err
    paths = out.split()
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["motion.svg", "path.svg", "gain.svg", "features.svg",
                                                     "summary.svg"]
    for p in paths:
        text = pathlib.Path(p).read_text(encoding="utf-8")
        assert text.startswith("<?xml") and "<svg" in text
    assert "my clip" in pathlib.Path(paths[0]).read_text(encoding="utf-8")  # the title, kept as a comment


def test_plot_of_a_trace_without_a_gain_names_each_figure_by_what_it_shows(files, tmp_path):
    """A gaussian run has no Kalman gain: the gain figure was left out but its name was not, so the
    features figure went to gain.png, the summary to features.png, and summary.png was never made."""
    trace = tmp_path / "gauss.csv"
    stabilize_file(str(files["shaky"]), str(tmp_path / "g.mp4"), taps=[TraceWriter(trace)],
                   config=StabilizerConfig(smoothing=SmoothingConfig(method="gaussian")))
    out_dir = tmp_path / "figs"
    code, out, err = run_app("plot", trace, "-o", out_dir, "--format", "svg")
    assert code == 0, err
    names = [p.rsplit("/", 1)[-1] for p in out.split()]
    assert names == ["motion.svg", "path.svg", "features.svg", "summary.svg"] == sorted(os.listdir(out_dir),
                                                                                         key=names.index)
    assert "motion estimation" in (out_dir / "features.svg").read_text(encoding="utf-8")  # titles: comments
    assert "stabilization summary" in (out_dir / "summary.svg").read_text(encoding="utf-8")


@pytest.mark.parametrize("which, reason", [("missing.csv", "no such file"), ("other.csv", "not a stabcli trace"),
                                           ("notes.txt", "must end in .csv or .json")])
def test_plot_bad_trace_is_one_line_and_exit_1(files, tmp_path, which, reason):
    code, _, err = run_app("plot", files["dir"] / which, "-o", tmp_path / "figs")
    assert code == 1
    assert reason in one_line_error(err)
    assert not (tmp_path / "figs").exists()


@pytest.mark.parametrize("command", ["plot", "view"])
@pytest.mark.parametrize("header, reason", [
    ("# stabcli-trace 1 [1,2]", "expected a JSON object, found list"),
    ('# stabcli-trace 1 {"width": -5, "height": "x"}', "width must be a positive whole number, found -5"),
    ('# stabcli-trace 1 {"width": 320, "height": "x"}', "height must be a positive whole number, found 'x'"),
    ('# stabcli-trace 1 {"crop_percent": "ten"}', "crop_percent must be a number from 0 to 50"),
    ('{"format":"stabcli-trace","version":1,"meta":[1],"frames":[]}', "expected a JSON object"),
])
def test_a_damaged_trace_header_is_one_line_naming_the_file(files, tmp_path, command, header, reason):
    # The header is JSON anyone may edit: a tool must not trust its types (was an AttributeError, a ValueError).
    body = "" if header.startswith("{") else "".join(files["trace"].read_text().splitlines(True)[1:])
    bad = tmp_path / ("bad.json" if header.startswith("{") else "bad.csv")
    bad.write_text(header + "\n" + body)
    extra = ["-o", tmp_path / "figs"] if command == "plot" else ["--no-browser", "--listen", "127.0.0.1:0"]
    code, _, err = run_app(command, bad, *extra)
    assert code == 1
    line = one_line_error(err)
    assert f"{bad}: damaged trace header" in line and reason in line


@pytest.mark.parametrize("where", ["file", "/dev/null"])
def test_plot_into_something_not_a_folder_says_so(files, tmp_path, where):
    target = tmp_path / "notes.txt" if where == "file" else where
    if where == "file":
        target.write_text("mine")
    code, _, err = run_app("plot", files["trace"], "-o", target)
    assert code == 2 and f"{target}: not a folder" in one_line_error(err)  # was "File exists"
    if where == "file":
        assert target.read_text() == "mine"


@pytest.mark.parametrize("args", [["--size", "320by180"], ["--size", "0x180"], ["--format", "gif"],
                                  ["--crop", "80"], []])
def test_plot_usage_errors_exit_2(files, tmp_path, args):
    extra = [] if not args else ["-o", tmp_path / "figs"]
    code, _, err = run_app("plot", files["trace"], *extra, *args)
    assert code == 2, err
    assert "Traceback" not in err


def test_plot_keeps_existing_figures_unless_y(files, tmp_path):
    out_dir = tmp_path / "figs"
    assert run_app("plot", files["trace"], "-o", out_dir)[0] == 0
    (out_dir / "gain.png").write_bytes(b"edited by hand")
    code, _, err = run_app("plot", files["trace"], "-o", out_dir)
    assert code == 1 and "motion.png: already exists (use -y" in one_line_error(err)
    assert (out_dir / "gain.png").read_bytes() == b"edited by hand"
    assert run_app("plot", files["trace"], "-o", out_dir, "-y")[0] == 0
    assert (out_dir / "gain.png").read_bytes()[:4] == b"\x89PNG"
    assert [n for n in out_dir.iterdir() if ".partial." in n.name] == []


@pytest.mark.parametrize("size", [(2000, 8), (8, 2000)])
def test_score_takes_an_extreme_aspect_ratio(tmp_path, size):
    # Shrunk to 320 wide, a 2000x8 strip's centre was 1 pixel tall: the phase correlation's window refused it.
    from stabcli.synth import shaky_clip

    clip = tmp_path / "strip.mkv"
    write_clip(str(clip), shaky_clip(12, size, FPS, shake_px=1.0, seed=1)[0], FPS)
    code, out, err = run_app("score", clip, clip, "--json")
    assert code == 0, err
    assert json.loads(out)["frames"] == 12


# --- a standard output that fails: one line, or a quiet end when its reader left -----------------

TOOLBOX = [sys.executable, "-c", "from stabcli.entry import toolbox; toolbox()"]


def to_full_stdout(cmd):
    """Run ``cmd`` with its standard output on /dev/full (every write: ENOSPC)."""
    with open("/dev/full", "w") as full:
        return subprocess.run(cmd, stdout=full, stderr=subprocess.PIPE, text=True, timeout=120)


def to_closed_pipe(cmd):
    """Run ``cmd`` with its standard output a pipe whose reader has already left (every write: EPIPE)."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run(cmd, stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)


def _tool_args(files, tmp_path, which):
    return {"plot": ["plot", files["trace"], "-o", tmp_path / "figs", "-y"],
            "score": ["score", files["shaky"], files["steady"]],
            "score --json": ["score", files["shaky"], files["steady"], "--json"],
            "--version": ["--version"], "--help": ["--help"]}[which]


@pytest.mark.parametrize("which", ["plot", "score", "score --json", "--version", "--help"])
def test_a_full_stdout_is_one_line_and_exit_1(files, tmp_path, which):
    res = to_full_stdout(TOOLBOX + [str(a) for a in _tool_args(files, tmp_path, which)])
    assert res.returncode == 1, res.stderr
    assert one_line_error(res.stderr) == "stabcli: error: cannot write to standard output (No space left on device)"


@pytest.mark.parametrize("which", ["plot", "score --json", "--version", "--help"])
def test_a_closed_stdout_pipe_ends_quietly(files, tmp_path, which):
    """``stabcli score a b --json | head -c 1``: the reader left, nothing to report (as stabilize's video)."""
    res = to_closed_pipe(TOOLBOX + [str(a) for a in _tool_args(files, tmp_path, which)])
    assert (res.returncode, res.stderr) == (0, "")
