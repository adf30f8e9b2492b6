"""The command a user types: files in, files out, exit codes and one-line errors."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import main
from stabcli.metrics import jitter_px
from stabcli.synth import shaky_clip, write_clip

from .conftest import FPS, default_sigint, probe, read_frames


def run_cli(*args):
    res = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return res.exit_code, res.output


def one_line_error(out: str) -> str:
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, out
    assert "Traceback" not in out
    return lines[0]


@pytest.fixture(scope="module")
def stabilized(tmp_path_factory, clip_with_audio):
    out = tmp_path_factory.mktemp("out") / "steady.mp4"
    code, text = run_cli(clip_with_audio, "-o", out)
    assert code == 0, text
    return out, text


def test_keeps_frames_fps_duration_and_audio(clip_with_audio, stabilized):
    out, _ = stabilized
    a, b = probe(clip_with_audio), probe(out)
    assert b["frames"] == a["frames"] == 90
    assert b["fps"] == pytest.approx(a["fps"])
    assert (b["width"], b["height"]) == (a["width"], a["height"])
    assert b["duration_s"] == pytest.approx(a["duration_s"], abs=1.5 / FPS)
    assert b["audio"] == ["aac"]


def test_encoded_output_is_steadier(clip_with_audio, stabilized):
    out, _ = stabilized
    before, after = jitter_px(read_frames(clip_with_audio), FPS), jitter_px(read_frames(out), FPS)
    assert after * 4 <= before, (before, after)


def test_encoded_output_has_no_black_border(stabilized):
    for f in read_frames(stabilized[0]):
        ring = np.concatenate([f[0], f[-1], f[:, 0], f[:, -1]])
        assert ring.max(axis=1).min() >= 15  # scene >= 40, H.264 rounding aside


def test_summary_line(stabilized):
    text = stabilized[1].strip().splitlines()[-1]
    assert text.startswith("stabilize: 90 frames in") and "fps" in text and "correction mean" in text


def test_no_audio_drops_audio(tmp_path, clip_with_audio):
    out = tmp_path / "silent.mp4"
    assert run_cli(clip_with_audio, "-o", out, "--no-audio", "-q")[0] == 0
    assert probe(out)["audio"] == []


def test_mkv_output_and_quiet(tmp_path, clip_with_audio):
    out = tmp_path / "steady.mkv"
    code, text = run_cli(clip_with_audio, "-o", out, "-q")
    assert code == 0 and text == ""
    assert probe(out)["frames"] == 90


def test_existing_output_needs_y(tmp_path, clip_with_audio):
    out = tmp_path / "exists.mp4"
    out.write_bytes(b"keep me")
    code, text = run_cli(clip_with_audio, "-o", out, "-q")
    assert code == 1 and "already exists (use -y" in one_line_error(text)
    assert out.read_bytes() == b"keep me"
    assert run_cli(clip_with_audio, "-o", out, "-q", "-y")[0] == 0
    assert probe(out)["frames"] == 90


def test_refuses_to_overwrite_the_input_even_through_a_link(tmp_path, clip_with_audio):
    link = tmp_path / "link.mp4"
    os.symlink(clip_with_audio, link)
    before = os.path.getsize(clip_with_audio)
    for target in (clip_with_audio, link):
        code, text = run_cli(clip_with_audio, "-o", target, "-y", "-q")
        assert code == 1 and "output is the input" in one_line_error(text)
    assert os.path.getsize(clip_with_audio) == before


def _file(d, name, data: bytes):
    (d / name).write_bytes(data)
    return d / name


@pytest.mark.parametrize("make,needle", [
    (lambda d: d / "missing.mp4", "no such file"),
    (lambda d: d, "is a directory"),
    (lambda d: _file(d, "empty.mp4", b""), "empty file"),
    (lambda d: _file(d, "notes.txt", b"hello\n" * 50), "cannot open as video"),
])
def test_bad_input_is_one_line_and_exit_1(tmp_path, make, needle):
    code, text = run_cli(make(tmp_path), "-o", tmp_path / "out.mp4")
    assert code == 1
    line = one_line_error(text)
    assert line.startswith("stabilize: error:") and needle in line
    assert not (tmp_path / "out.mp4").exists()


@pytest.mark.parametrize("args,needle", [
    (["--crop", "-5"], "--crop"),
    (["--codec", "nosuchcodec"], "--codec"),
    (["--smoother", "wobble"], "--smoother"),
    (["--motion", "perspective"], "--motion"),
    (["--max-zoom", "1.05"], "--max-zoom"),  # below the default crop's own zoom
])
def test_usage_errors_exit_2(tmp_path, clip_with_audio, args, needle):
    code, text = run_cli(clip_with_audio, "-o", tmp_path / "o.mp4", *args)
    assert code == 2 and needle in text


def test_missing_output_option_is_a_usage_error(clip_with_audio):
    code, text = run_cli(clip_with_audio)
    assert code == 2 and "-o" in text


def test_help_has_examples():
    code, text = run_cli("--help")
    assert code == 0 and "Examples:" in text and "stabilize shaky.mp4 -o steady.mp4" in text


def test_python_dash_m_works(tmp_path, clip_with_audio):
    out = tmp_path / "m.mp4"
    res = subprocess.run([sys.executable, "-m", "stabcli", str(clip_with_audio), "-o", str(out), "-q"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert probe(out)["frames"] == 90


def test_sigint_mid_run_leaves_a_playable_file(tmp_path):
    # A longer 640x360 clip, so the run is still going when the signal lands.
    src = tmp_path / "long.mp4"
    frames, _ = shaky_clip(600, (640, 360), FPS, shake_px=4.0, seed=21)
    write_clip(str(src), frames, FPS)
    out = tmp_path / "partial.mp4"
    proc = subprocess.Popen([sys.executable, "-m", "stabcli", str(src), "-o", str(out), "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    partial = tmp_path / f".partial.partial.{proc.pid}.mp4"  # the run's own hidden file (pid: one per run)
    deadline = time.time() + 60
    while time.time() < deadline and not (partial.exists() and partial.stat().st_size > 50_000):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    n = probe(out)["frames"]
    assert 0 < n < 600
    # Every frame that was written decodes.
    assert len(read_frames(out)) == n


def test_an_error_never_ends_up_glued_to_a_bar_a_signal_cut_short(capsys):
    """A stop arriving while tqdm draws a pass's first bar leaves half a line; the error starts a new one."""
    from stabcli.cli.common import QuietStderr
    from stabcli.cli.display import RunProgress

    class CutShort(KeyboardInterrupt):
        pass

    out = QuietStderr()
    bars = RunProgress("in.mp4", quiet=False, two_pass=True, file=out)
    bars.total = 100

    def draw_half(text):  # the bar's line is cut mid-write
        QuietStderr.write(out, text[:15])
        raise CutShort

    out.write = draw_half
    try:
        bars.analysed(1)
    except CutShort:
        pass
    del out.write
    assert bars.bar is None and out.open_line
    bars.end_line()
    out.write("stabilize: error: stopped by SIGTERM; nothing written\n")
    assert capsys.readouterr().err.splitlines()[-1] == "stabilize: error: stopped by SIGTERM; nothing written"


STABILIZE = [sys.executable, "-c", "from stabcli.entry import stabilize; stabilize()"]


@pytest.mark.parametrize("args", [["--help"], ["--version"]])
def test_a_full_stdout_is_one_line_and_exit_1(args):
    """``stabilize --help >/dev/full``: one line on stderr, exit 1, no traceback."""
    with open("/dev/full", "w") as full:
        res = subprocess.run(STABILIZE + args, stdout=full, stderr=subprocess.PIPE, text=True, timeout=60)
    assert res.returncode == 1, res.stderr
    assert one_line_error(res.stderr) == "stabilize: error: cannot write to standard output (No space left on device)"


@pytest.mark.parametrize("args", [["--help"], ["--version"]])
def test_a_closed_stdout_pipe_ends_quietly(args):
    """``stabilize --help | head -1`` with the reader gone before the first write: exit 0, nothing said."""
    r, w = os.pipe()
    os.close(r)
    try:
        res = subprocess.run(STABILIZE + args, stdout=w, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(w)
    assert (res.returncode, res.stderr) == (0, "")


def test_a_video_to_a_closed_stdout_pipe_still_ends_quietly(tmp_path):
    """The video's own writes to ``-`` go through FFmpeg, not sys.stdout: their reader leaving is still quiet."""
    src = tmp_path / "in.mp4"
    write_clip(str(src), shaky_clip(20, (160, 90), FPS, seed=2)[0], FPS)
    r, w = os.pipe()
    os.close(r)
    try:
        res = subprocess.run(STABILIZE + [str(src), "-o", "-", "-q"], stdout=w, stderr=subprocess.PIPE, text=True,
                             timeout=120)
    finally:
        os.close(w)
    assert (res.returncode, res.stderr) == (0, "")
