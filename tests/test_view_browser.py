"""The live view in a real browser: Debian's chromium, headless, driven over the DevTools protocol.

Skipped when chromium (or the websocket-client the DevTools protocol needs)
is missing; ``.ci/run`` installs chromium. The page's main checks also run
in Firefox (WebDriver BiDi) when ``firefox-esr`` is installed, which CI does
not do. Network: 127.0.0.1 only.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from stabcli.job import stabilize_file
from stabcli.synth import shaky_clip, write_clip
from stabcli.view import ViewTap

from .bidi import Firefox, firefox_path
from .cdp import Chromium, chromium_path
from .conftest import FPS, REPO, read_frames

pytest.importorskip("websocket", reason="websocket-client drives the browsers (pip install .[test])")

BROWSERS = {"chromium": (Chromium, chromium_path, "apt-get install chromium"),
            "firefox": (Firefox, firefox_path, "apt-get install firefox-esr")}


def open_browser(kind: str, profile, width: int, height: int):
    cls, path, install = BROWSERS[kind]
    if path() is None:
        pytest.skip(f"{kind} not installed ({install})")
    return cls(profile, width, height)

#: Set to a path (e.g. docs/view.png) to keep the mid-run screenshot there (the README's picture).
SCREENSHOT_ENV = "STABCLI_VIEW_SCREENSHOT"


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """8 s of hand-held shake at 640x360, long enough to watch while it plays at its own rate."""
    frames, _ = shaky_clip(240, (640, 360), FPS, shake_px=6.0, shake_deg=0.5, seed=11)
    path = tmp_path_factory.mktemp("view") / "shaky.mp4"
    write_clip(str(path), frames, FPS)
    return path


def _start_cli(clip, out, *extra):
    """``stabilize CLIP -o OUT --realtime --view 127.0.0.1:0``; (process, URL read from its stderr)."""
    cmd = [sys.executable, "-m", "stabcli", str(clip), "-o", str(out), "--realtime", "--view", "127.0.0.1:0", *extra]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=str(REPO))
    line = proc.stderr.readline()
    m = re.search(r"^view: (http://127\.0\.0\.1:\d+/\S*)", line)
    if not m:
        proc.kill()
        pytest.fail(f"no view URL on stderr: {line!r}")
    rest: list[str] = []
    threading.Thread(target=lambda: rest.extend(proc.stderr), daemon=True).start()  # never let stderr fill
    return proc, m.group(1), rest


def _picture_rect(browser) -> dict:
    r = browser.eval("(() => { const b = document.getElementById('pic').getBoundingClientRect();"
                     " return {x: b.x, y: b.y, width: b.width, height: b.height}; })()")
    assert r and r["width"] > 100 and r["height"] > 50, r
    return r


def _halves(png: bytes) -> tuple[np.ndarray, np.ndarray]:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
    w = img.shape[1]
    return img[:, : w // 2 - 4], img[:, w // 2 + 4:]


@pytest.mark.parametrize("kind", ["chromium", "firefox"])
def test_page_shows_both_pictures_live_charts_and_the_end(tmp_path, clip, kind):
    browser = open_browser(kind, tmp_path / "profile", 1280, 1260)
    out = tmp_path / "steady.mp4"
    proc = None
    try:
        proc, url, stderr = _start_cli(clip, out)
        browser.navigate(url)
        assert browser.wait_for("window.stabview && stabview.shown >= 3", 30), "no picture reached the page"
        assert browser.eval("document.getElementById('state').textContent") == "live"
        rect = _picture_rect(browser)
        first_frame = browser.eval("stabview.frame")
        a = browser.screenshot(tmp_path / "picture_a.png", rect)
        assert browser.wait_for(f"stabview.frame >= {first_frame + 15}", 15), "the picture stopped updating"
        b = browser.screenshot(tmp_path / "picture_b.png", rect)
        (a_raw, a_steady), (b_raw, b_steady) = _halves(a), _halves(b)
        # Both pictures update: the original and the stabilized half each differ between the two shots.
        assert np.abs(a_raw - b_raw).mean() > 1.0
        assert np.abs(a_steady - b_steady).mean() > 0.5
        # Every chart has received points (latency included: a live run measures it).
        points = browser.wait_for("(() => { const p = stabview.points; return"
                                  " ['dx','dy','da','corr','gain','model','lat'].every(k => p[k] > 10) && p; })()",
                                  10)
        assert points, browser.eval("stabview.points")
        status = browser.eval("document.getElementById('status').textContent")
        assert "frames" in status and "fps" in status and "fallbacks" in status and "skipped" in status
        browser.wait_for("stabview.frame >= 180 || stabview.state !== 'live'", 20)  # charts with ~6 s in them
        page = browser.screenshot(tmp_path / "view_live.png")
        if os.environ.get(SCREENSHOT_ENV) and kind == "chromium":
            shutil.copyfile(tmp_path / "view_live.png", os.environ[SCREENSHOT_ENV])
        assert proc.wait(timeout=60) == 0, "".join(stderr)
        assert browser.wait_for("stabview.state === 'ended'", 10), browser.eval("stabview.state")
        assert browser.eval("document.getElementById('state').textContent") == "stream ended"
        browser.screenshot(tmp_path / "view_ended.png")  # kept under pytest's tmp dir as the artifact
        assert len(page) > 10_000
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        browser.kill()
    assert len(read_frames(out)) == 240 - int(re.search(r"(\d+) stale", "".join(stderr) + " 0 stale").group(1))


@pytest.mark.parametrize("kind", ["chromium", "firefox"])
def test_page_without_the_token_shows_nothing(tmp_path, kind):
    """A guarded view (as any bind but the loopback is) opened without its token: no picture, no data."""
    view = ViewTap("127.0.0.1:0", token="s3cret-token")
    from fractions import Fraction

    from stabcli.io.sources import StreamInfo

    view.start(StreamInfo(width=320, height=180, fps=30.0, time_base=Fraction(1, 30), frame_count=None,
                          codec="h264", pix_fmt="yuv420p"))
    browser = open_browser(kind, tmp_path / "profile", 800, 600)
    try:
        base = view.url.split("?")[0]
        browser.navigate(base)
        assert browser.wait_for("window.stabview && stabview.state === 'refused'", 20), browser.eval("stabview.state")
        assert browser.eval("stabview.shown") == 0 and browser.eval("stabview.rows.length") == 0
        assert "token" in browser.eval("document.getElementById('notice').textContent")
        browser.navigate(base + "?token=wrong")
        assert browser.wait_for("window.stabview && stabview.state === 'refused'", 20)
        browser.navigate(view.url)  # the printed URL carries the right one
        assert browser.wait_for("window.stabview && stabview.state === 'live'", 20), browser.eval("stabview.state")
    finally:
        browser.kill()
        view.close()


class _Pace:
    """A tap that only slows the run to ~60 fps (observes, changes nothing)."""

    needs_tracks = False
    needs_pictures = False

    def start(self, info):
        pass

    def frame(self, record, source, output):
        time.sleep(1 / 60)

    def close(self):
        pass


def test_closing_the_browser_mid_run_changes_nothing_in_the_output(tmp_path, clip):
    from .test_view import LOSSLESS

    browser = open_browser("chromium", tmp_path / "profile", 1024, 768)
    plain = tmp_path / "plain.mkv"
    stabilize_file(str(clip), str(plain), sink_opts=LOSSLESS)
    view = ViewTap("127.0.0.1:0")
    watched = tmp_path / "watched.mkv"
    done: dict = {}
    run = threading.Thread(target=lambda: done.update(r=stabilize_file(str(clip), str(watched), sink_opts=LOSSLESS,
                                                                       taps=[view, _Pace()])))
    try:
        run.start()
        browser.navigate(view.url)
        assert browser.wait_for("window.stabview && stabview.shown >= 3", 30), "no picture reached the page"
        assert run.is_alive(), "the run ended before the browser could be closed"
        browser.kill()  # the browser goes away in the middle of the run
    finally:
        browser.kill()
        run.join(timeout=120)
    assert not run.is_alive()
    assert done["r"].frames_out == 240
    a, b = read_frames(plain), read_frames(watched)
    assert len(a) == len(b) == 240
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_stabcli_view_charts_a_finished_run_in_the_browser(tmp_path, clip):
    from stabcli.diagnostics import TraceWriter

    trace = tmp_path / "run.csv"
    stabilize_file(str(clip), str(tmp_path / "o.mp4"), taps=[TraceWriter(trace)], max_frames=90)
    browser = open_browser("chromium", tmp_path / "profile", 1280, 900)
    proc = subprocess.Popen([sys.executable, "-m", "stabcli.cli.tools", "view", str(trace), "--listen", "127.0.0.1:0",
                             "--no-browser", "--size", "640x360"], stderr=subprocess.PIPE, text=True, cwd=str(REPO))
    try:
        url = re.match(r"view: (\S+)", proc.stderr.readline()).group(1)
        browser.navigate(url)
        assert browser.wait_for("window.stabview && stabview.rows.length === 90", 20), browser.eval("stabview.rows")
        points = browser.wait_for("(() => { const p = stabview.points;"
                                  " return ['dx','dy','da','corr','gain'].every(k => p[k] >= 90) && p; })()", 10)
        assert points and points.get("lat", 0) == 0, browser.eval("stabview.points")  # a trace holds no latency
        assert browser.eval("document.getElementById('state').textContent") == "finished run (trace)"
        assert browser.eval("getComputedStyle(document.getElementById('pictures')).display") == "none"
        browser.screenshot(tmp_path / "trace_view.png")
    finally:
        browser.kill()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
