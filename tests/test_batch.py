"""Batch mode as a user sees it: many files in, one folder out, one table at the end."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from click.testing import CliRunner

from stabcli.cli import main
from stabcli.synth import shaky_clip, write_clip

from .conftest import FPS, StderrWatch, default_sigint, probe, stop_reading

N = 30  # frames per clip: 1 s, enough for the smoother, quick to encode


def run_cli(*args):
    res = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return res.exit_code, res.output


@pytest.fixture(scope="module")
def frames():
    return shaky_clip(N, (160, 90), FPS, shake_px=2.0, shake_deg=0.3, seed=8)[0]


@pytest.fixture
def clips(tmp_path, frames):
    """A folder with a.mp4, b.mov, c.mkv, plus things a folder scan must pass over."""
    d = tmp_path / "in"
    d.mkdir()
    for name in ("a.mp4", "b.mov", "c.mkv"):
        write_clip(str(d / name), frames, FPS)
    (d / "notes.txt").write_text("not a video\n")
    (d / ".a.partial.mp4").write_bytes(b"leftover of a killed run")
    return d


def row(text: str, name: str) -> str:
    """The summary-table line of ``name``."""
    lines = [ln for ln in text.splitlines() if ln.startswith(name + " ")]
    assert len(lines) == 1, text
    return lines[0]


def test_several_files_in_parallel_into_a_new_folder(tmp_path, clips):
    out = tmp_path / "steady"
    code, text = run_cli(clips / "a.mp4", clips / "c.mkv", "-o", f"{out}/", "--jobs", "2")
    assert code == 0, text
    assert sorted(os.listdir(out)) == ["a_stab.mp4", "c_stab.mkv"]
    for name in os.listdir(out):
        assert probe(out / name)["frames"] == N
    assert "ok" in row(text, str(clips / "a.mp4")) and "ok" in row(text, str(clips / "c.mkv"))
    assert "2 files: 2 done" in text.splitlines()[-1]


def test_folder_input_takes_its_videos_only(tmp_path, clips):
    out = tmp_path / "out"
    code, text = run_cli(clips, "-o", out, "--jobs", "1", "--suffix", "-steady", "--ext", "mkv", "-q")
    assert code == 0 and text == ""
    assert sorted(os.listdir(out)) == ["a-steady.mkv", "b-steady.mkv", "c-steady.mkv"]


def test_a_folder_scan_passes_over_fifos_and_folders_named_like_videos(tmp_path, clips):
    """A FIFO named d.mp4 in the folder blocked the whole batch on its open, for ever."""
    os.mkfifo(clips / "d.mp4")
    (clips / "e.mov").mkdir()
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "stabcli", str(clips), "-o", f"{out}/", "--jobs", "1", "-q"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert sorted(os.listdir(out)) == ["a_stab.mp4", "b_stab.mov", "c_stab.mkv"]


@pytest.mark.parametrize("option", [("--suffix", "/../../escaped"), ("--ext", "../x")])
def test_a_suffix_or_ext_is_a_name_part_never_a_path(tmp_path, clips, option):
    """--suffix "/../../escaped" wrote outside the -o folder, where -y could replace any file."""
    code, text = run_cli(clips / "a.mp4", "-o", f"{tmp_path}/out/", *option)
    assert code == 2 and "a name part, not a path" in text and len(text.strip().splitlines()) == 1, text
    assert not (tmp_path / "out").exists() and not (tmp_path / "escaped.mp4").exists()


def test_pattern_is_expanded_when_the_shell_did_not(tmp_path, clips):
    out = tmp_path / "out"
    code, text = run_cli(str(clips / "*.m[pk][4v]"), "-o", f"{out}/", "--jobs", "1", "-q")
    assert code == 0, text
    assert sorted(os.listdir(out)) == ["a_stab.mp4", "c_stab.mkv"]


def test_a_second_run_into_the_input_folder_does_not_take_its_outputs_as_inputs(clips):
    assert run_cli(clips / "a.mp4", "-o", f"{clips}/", "-q")[0] == 0
    code, text = run_cli(clips, "-o", clips, "--skip-existing", "--jobs", "1")
    assert code == 0, text
    assert "a_stab_stab" not in " ".join(os.listdir(clips))
    assert "3 files: 2 done, 1 skipped" in text


def test_a_bad_file_fails_alone_and_is_named(tmp_path, clips):
    shutil.copy(clips / "notes.txt", clips / "broken.mp4")
    out = tmp_path / "out"
    code, text = run_cli(clips, "-o", f"{out}/", "--jobs", "2")
    assert code == 1, text
    assert sorted(os.listdir(out)) == ["a_stab.mp4", "b_stab.mov", "c_stab.mkv"]
    line = row(text, str(clips / "broken.mp4"))
    assert "FAILED" in line and "cannot open as video" in line
    assert "Traceback" not in text and "3 done, 1 failed" in text


def test_quiet_batch_still_names_the_failure(tmp_path, clips):
    code, text = run_cli(clips / "a.mp4", tmp_path / "missing.mp4", "-o", f"{tmp_path}/out/", "-q")
    assert code == 1
    assert text.strip().splitlines() == [f"stabilize: error: {tmp_path / 'missing.mp4'}: no such file"]


def test_skip_existing_skips_complete_and_redoes_partial_outputs(tmp_path, clips, frames):
    out = tmp_path / "out"
    assert run_cli(clips, "-o", out, "-q")[0] == 0
    # b: cut short as by a crash (an MP4 without its index); c: the shorter, playable
    # file an interrupted run leaves under the target name.
    b = out / "b_stab.mov"
    b.write_bytes(b.read_bytes()[: b.stat().st_size // 2])
    write_clip(str(out / "c_stab.mkv"), frames[:10], FPS)
    a_mtime = (out / "a_stab.mp4").stat().st_mtime_ns

    code, text = run_cli(clips, "-o", out)
    assert code == 1 and "already exists" in row(text, str(clips / "a.mp4"))

    code, text = run_cli(clips, "-o", out, "--skip-existing", "--jobs", "1")
    assert code == 0, text
    assert "skipped" in row(text, str(clips / "a.mp4"))
    assert (out / "a_stab.mp4").stat().st_mtime_ns == a_mtime
    for name in ("b_stab.mov", "c_stab.mkv"):
        assert probe(out / name)["frames"] == N
    assert "ok" in row(text, str(clips / "b.mov")) and "ok" in row(text, str(clips / "c.mkv"))


def test_skip_existing_replaces_only_what_an_earlier_run_left(tmp_path, clips):
    """Under an output's name a file that is no video (notes) was replaced without -y, and a link
    to the input itself was "skipped (already complete)"."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "a_stab.mp4").write_text("my notes, not a video\n")
    os.symlink(clips / "b.mov", out / "b_stab.mov")
    code, text = run_cli(clips / "a.mp4", clips / "b.mov", clips / "c.mkv", "-o", out, "--skip-existing",
                         "--jobs", "1")
    assert code == 1, text
    assert "already exists" in row(text, str(clips / "a.mp4"))
    assert (out / "a_stab.mp4").read_text() == "my notes, not a video\n"
    assert "output is the input" in row(text, str(clips / "b.mov"))
    assert probe(clips / "b.mov")["frames"] == N
    assert "ok" in row(text, str(clips / "c.mkv"))
    code, text = run_cli(clips / "a.mp4", "-o", out, "--skip-existing", "-y", "--jobs", "1", "-q")
    assert code == 0 and probe(out / "a_stab.mp4")["frames"] == N


def test_skip_existing_never_waits_on_a_fifo_under_an_outputs_name(tmp_path, clips):
    """Asked whether a FIFO there was a video, the batch opened it and waited for a writer for ever."""
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / "a_stab.mp4")
    res = subprocess.run([sys.executable, "-m", "stabcli", str(clips / "a.mp4"), str(clips / "c.mkv"), "-o",
                          str(out), "--skip-existing", "--jobs", "1"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    assert "no program opened this FIFO" in row(res.stdout + res.stderr, str(clips / "a.mp4"))
    assert probe(out / "c_stab.mkv")["frames"] == N


def test_a_batch_obeys_stall_timeout_on_every_fifo(tmp_path, clips, frames):
    """The batch's taps waited the default 10 s for a FIFO's reader, whatever --stall-timeout said, and
    its videos took the default limit for a reader that stopped reading: each file fails within the
    limit given, with its own line, and the others are done."""
    write_clip(str(clips / "d.mkv"), frames, FPS)
    out, tr = tmp_path / "out", tmp_path / "traces"
    out.mkdir()
    tr.mkdir()
    os.mkfifo(out / "c_stab.mkv")  # a video FIFO nobody opens to read
    os.mkfifo(tr / "a.csv")  # a trace FIFO nobody opens to read
    os.mkfifo(out / "d_stab.mkv")
    held = stop_reading(out / "d_stab.mkv")  # a video FIFO whose reader stopped reading
    try:
        t0 = time.monotonic()
        res = subprocess.run([sys.executable, "-m", "stabcli", str(clips / "a.mp4"), str(clips / "c.mkv"),
                              str(clips / "d.mkv"), str(clips / "b.mov"), "-o", str(out), "--transforms", str(tr),
                              "--stall-timeout", "1", "--jobs", "1"], capture_output=True, text=True, timeout=120)
        took = time.monotonic() - t0
    finally:
        os.close(held)
    text = res.stdout + res.stderr
    assert res.returncode == 1 and "Traceback" not in text, text
    assert "no program opened this FIFO to read within 1 s" in row(text, str(clips / "a.mp4"))
    assert "no program opened this FIFO to read within 1 s" in row(text, str(clips / "c.mkv"))
    assert "the reader took no data for 1 s" in row(text, str(clips / "d.mkv"))
    assert "ok" in row(text, str(clips / "b.mov")) and probe(out / "b_stab.mov")["frames"] == N
    assert took < 25, took  # three waits of 1 s, not of 10 s


@pytest.mark.parametrize("value", ["-1", "nan", "1e9", "soon"])
def test_a_batch_refuses_a_stall_timeout_a_single_run_refuses(tmp_path, clips, value):
    code, text = run_cli(clips, "-o", f"{tmp_path}/out/", "--stall-timeout", value)
    assert code == 2 and "--stall-timeout" in text and not (tmp_path / "out").exists()


def test_a_file_that_fails_to_open_leaves_no_partial_trace(tmp_path, clips):
    """Its trace, opened with the run's outputs, stayed as .bad.partial.PID.csv."""
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(os.urandom(4096))
    tr = tmp_path / "traces"
    code, text = run_cli(bad, clips / "a.mp4", "-o", f"{tmp_path}/out/", "--transforms", tr, "--jobs", "1")
    assert code == 1 and "FAILED" in row(text, str(bad))
    assert sorted(os.listdir(tr)) == ["a.csv"]


def test_transforms_and_plots_per_file(tmp_path, clips):
    tr, pl = tmp_path / "traces", tmp_path / "plots"
    code, text = run_cli(clips / "a.mp4", clips / "b.mov", "-o", f"{tmp_path}/out/", "--transforms", tr,
                         "--plot", pl, "--jobs", "2", "-q")
    assert code == 0, text
    assert sorted(os.listdir(tr)) == ["a.csv", "b.csv"]
    for stem in ("a", "b"):
        lines = (tr / f"{stem}.csv").read_text().strip().splitlines()
        assert lines[0].startswith("# stabcli-trace 1 ") and f"{stem}." in lines[0]  # what made it
        assert len(lines) == N + 2  # that line, the column names, a row per frame
        assert "summary.png" in os.listdir(pl / stem)


def test_batch_refuses_single_run_options_and_vice_versa(tmp_path, clips):
    code, text = run_cli(clips, "-o", f"{tmp_path}/out/", "--compare", tmp_path / "c.mp4")
    assert code == 2 and "--compare" in text
    code, text = run_cli(clips / "a.mp4", "-o", tmp_path / "one.mp4", "--jobs", "2")
    assert code == 2 and "--jobs" in text


def test_two_inputs_with_one_output_name_are_refused(tmp_path, clips, frames):
    other = tmp_path / "other"
    other.mkdir()
    write_clip(str(other / "a.mp4"), frames, FPS)
    code, text = run_cli(clips / "a.mp4", other / "a.mp4", "-o", f"{tmp_path}/out/", "-q")
    assert code == 1 and "would both write" in text
    assert not (tmp_path / "out").exists()


def test_no_file_of_the_batch_writes_over_another_of_its_inputs(tmp_path, clips, frames):
    """``a.mp4 a_stab.mp4 -o ./ -y``: a's output is the second input; each run alone would not see it."""
    other = clips / "a_stab.mp4"
    write_clip(str(other), frames[::-1], FPS)
    before = other.read_bytes()
    code, text = run_cli(clips / "a.mp4", other, "-o", f"{clips}/", "-y", "-q", "--jobs", "1")
    assert code == 1 and "is an input of this batch and would be written as the output of" in text
    assert other.read_bytes() == before and not (clips / "a_stab_stab.mp4").exists()


def test_a_batch_run_again_into_its_folder_with_skip_existing_leaves_its_outputs_out(tmp_path, clips):
    """``stabilize *.mkv -o ./ --skip-existing`` a second time: the shell named the outputs too."""
    names = [clips / n for n in ("a.mp4", "b.mov")]
    assert run_cli(*names, "-o", f"{clips}/", "-q")[0] == 0
    made = {n: (clips / n).read_bytes() for n in ("a_stab.mp4", "b_stab.mov")}
    code, text = run_cli(*names, *(clips / n for n in made), "-o", f"{clips}/", "--skip-existing")
    assert code == 0, text
    assert {n: (clips / n).read_bytes() for n in made} == made
    assert not [n for n in os.listdir(clips) if "_stab_stab" in n]


def test_planning_a_batch_looks_at_each_file_a_few_times_not_once_per_pair(tmp_path, monkeypatch):
    """Checking every output against every input must not cost a file-system call per pair: at 10k
    files that was 40 minutes before the first job."""
    from stabcli.batch import plan_jobs

    d = tmp_path / "many"
    d.mkdir()
    n = 300
    for i in range(n):
        (d / f"c{i}.mp4").write_bytes(b"")
    calls = 0
    real_stat = os.stat

    def counted(*a, **k):
        nonlocal calls
        calls += 1
        return real_stat(*a, **k)

    monkeypatch.setattr(os, "stat", counted)
    jobs = plan_jobs([str(d)], f"{tmp_path}/out/", transforms_dir=str(tmp_path / "tr"))
    assert len(jobs) == n and calls < 20 * n, calls


def test_ctrl_c_stops_the_batch_and_keeps_what_was_written(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    long, _ = shaky_clip(900, (320, 180), FPS, shake_px=3.0, seed=9)
    write_clip(str(src / "x.mp4"), long, FPS)
    for name in ("y.mp4", "z.mp4"):  # the same clip, encoded once
        shutil.copyfile(src / "x.mp4", src / name)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "stabcli", str(src), "-o", f"{out}/", "--jobs", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=default_sigint)
    watch = StderrWatch(proc)
    # As soon as x is inside its frame loop: y runs beside it and must not have finished yet.
    assert watch.frames_done("x.mp4"), watch.finish()
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    err = watch.finish()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "interrupted" in row(err, str(src / "x.mp4"))
    assert "not started" in row(err, str(src / "z.mp4"))
    assert 0 < probe(out / "x_stab.mp4")["frames"] < 900
    assert not (out / "z_stab.mp4").exists()


def test_cluster_without_the_extra_says_what_to_install(tmp_path, clips, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails as if not installed
    code, text = run_cli(clips, "-o", f"{tmp_path}/out/", "--cluster", "tcp://127.0.0.1:1", "-q")
    assert code == 1 and "pip install stabcli[cluster]" in text


def test_local_dask_cluster_writes_every_output(tmp_path, clips):
    distributed = pytest.importorskip("distributed")
    shutil.copy(clips / "notes.txt", clips / "broken.mp4")
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        code, text = run_cli(clips, "-o", f"{out}/", "--cluster", cluster.scheduler_address)
    assert code == 1, text
    assert sorted(os.listdir(out)) == ["a_stab.mp4", "b_stab.mov", "c_stab.mkv"]
    for name in os.listdir(out):
        assert probe(out / name)["frames"] == N
    assert "cannot open as video" in row(text, str(clips / "broken.mp4"))


@pytest.mark.parametrize("address", ["foo", "http://127.0.0.1:1", "inproc://x", "tcp://[::1", "tls://127.0.0.1:8786",
                                     "ucx://127.0.0.1:8786", "", "tcp://127.0.0.1:99999", "tcp://127.0.0.1:0",
                                     "tcp://host:port", "tcp://a b:1", "tcp://1.2.3.4:1/path"])
def test_cluster_refuses_a_malformed_address_before_any_work(tmp_path, clips, address):
    """Dask answered these with a traceback (exit 1) after the output folder was made; '' ran the batch
    here instead; a port out of range waited the connect timeout and then said "cannot reach"."""
    pytest.importorskip("distributed")
    t0 = time.monotonic()
    code, text = run_cli(clips, "-o", f"{tmp_path}/out/", "--cluster", address, "-q")
    assert code == 2 and "--cluster" in text and len(text.strip().splitlines()) == 1, text
    assert "Traceback" not in text and not (tmp_path / "out").exists()
    assert time.monotonic() - t0 < 3


def test_cluster_address_is_refused_in_a_single_run_even_empty(tmp_path, clips):
    code, text = run_cli(clips / "a.mp4", "-o", tmp_path / "one.mp4", "--cluster", "")
    assert code == 2 and "--cluster" in text and not (tmp_path / "one.mp4").exists()


def test_cluster_nobody_listens_on_leaves_no_output_folder(tmp_path, clips):
    pytest.importorskip("distributed")
    code, text = run_cli(clips, "-o", f"{tmp_path}/out/", "--cluster", "tcp://127.0.0.1:1", "-q")
    assert code == 1 and "cannot reach the Dask scheduler" in text and len(text.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT", "SIGHUP"])
def test_cluster_without_workers_says_so_and_a_signal_ends_the_batch(tmp_path, clips, sig):
    """With no worker the tasks never start: SIGTERM, SIGINT and SIGHUP were ignored (the batch waited for
    them for ever after setting the stop flag); only SIGKILL ended it."""
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=0, host="127.0.0.1", dashboard_address=None) as cluster:
        proc = subprocess.Popen([sys.executable, "-m", "stabcli", str(clips), "-o", f"{out}/", "--cluster",
                                 cluster.scheduler_address], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                start_new_session=True, preexec_fn=default_sigint)
        with StderrWatch(proc) as watch:
            assert watch.wait_for("has no workers yet; waiting", timeout=30), watch.finish()
            assert watch.wait_for(r"batch: +0%", timeout=30)
            time.sleep(1.0)  # the bar is drawn just before the tasks are submitted: past that, into the wait
            t0 = time.monotonic()
            proc.send_signal(getattr(signal, sig))
            err = watch.finish(timeout=15)
    assert proc.returncode == 130, err
    assert time.monotonic() - t0 < 10
    assert "Traceback" not in err
    for name in ("a.mp4", "b.mov", "c.mkv"):
        assert "not started" in row(err, str(clips / name))
    assert os.listdir(out) == []


def test_cluster_stop_finalises_the_running_file_and_cancels_the_rest(tmp_path):
    """A stop on a cluster batch: the file a worker is on finalises (kept, exit 130), the rest never start."""
    distributed = pytest.importorskip("distributed")
    src = tmp_path / "in"
    src.mkdir()
    long, _ = shaky_clip(600, (320, 180), FPS, shake_px=3.0, seed=9)
    write_clip(str(src / "x.mp4"), long, FPS)
    for name in ("y.mp4", "z.mp4"):
        shutil.copyfile(src / "x.mp4", src / name)
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        proc = subprocess.Popen([sys.executable, "-m", "stabcli", str(src), "-o", f"{out}/", "--cluster",
                                 cluster.scheduler_address], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                start_new_session=True, preexec_fn=default_sigint)
        with StderrWatch(proc) as watch:
            deadline = time.monotonic() + 60
            def writing() -> bool:  # no progress comes back from a cluster: the partial file is the clock
                names = os.listdir(out) if out.is_dir() else []
                return any(".partial." in n and os.path.getsize(out / n) > 0 for n in names)
            while time.monotonic() < deadline and not writing():
                time.sleep(0.05)
            proc.send_signal(signal.SIGTERM)
            err = watch.finish(timeout=40)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "interrupted" in row(err, str(src / "x.mp4"))
    assert "not started" in row(err, str(src / "y.mp4")) and "not started" in row(err, str(src / "z.mp4"))
    assert sorted(os.listdir(out)) == ["x_stab.mp4"], os.listdir(out)
    assert 0 < probe(out / "x_stab.mp4")["frames"] < 600


def test_cluster_rerun_after_a_worker_died_leaves_no_partial_of_the_dead_one(tmp_path):
    """The scheduler ran the file again on a new worker and the rerun succeeded, but the killed worker's
    .x_stab.partial.PID.mp4 stayed in the output folder."""
    distributed = pytest.importorskip("distributed")
    src = tmp_path / "in"
    src.mkdir()
    clip, _ = shaky_clip(300, (320, 180), FPS, shake_px=3.0, seed=9)
    write_clip(str(src / "x.mp4"), clip, FPS)
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        proc = subprocess.Popen([sys.executable, "-m", "stabcli", str(src), "-o", f"{out}/", "--cluster",
                                 cluster.scheduler_address], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        watch = StderrWatch(proc)
        try:
            deadline, pid = time.monotonic() + 60, None
            while time.monotonic() < deadline and pid is None:
                names = os.listdir(out) if out.is_dir() else []
                pid = next((int(n.split(".")[-2]) for n in names if ".partial." in n), None)
                time.sleep(0.02)
            assert pid is not None, watch.finish()
            os.kill(pid, signal.SIGKILL)  # the worker process, mid-file; its nanny starts another
            err = watch.finish(timeout=90)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err
    assert sorted(os.listdir(out)) == ["x_stab.mp4"], os.listdir(out)
    assert probe(out / "x_stab.mp4")["frames"] == 300
