"""The live view without a browser: addresses, tokens, clients that misbehave, the output untouched.

Network: 127.0.0.1 only. A guarded view (what any non-loopback bind gets) is
tested by giving a loopback view a token: the token check is the same code.
"""

from __future__ import annotations

import http.client
import json
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from fractions import Fraction

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import main as stabilize_main
from stabcli.diagnostics import TraceWriter
from stabcli.errors import StabError
from stabcli.io.sinks import SinkOptions
from stabcli.io.sources import StreamInfo
from stabcli.job import stabilize_file
from stabcli.synth import write_clip
from stabcli.view import ViewAddress, ViewTap, parse_address
from stabcli.view.address import token_for, view_url
from stabcli.view.server import page_bytes

from .conftest import FPS, REPO, read_frames
from .test_diagnostics import _record


@pytest.fixture(scope="module")
def clip(tmp_path_factory, handheld):
    path = tmp_path_factory.mktemp("view") / "shaky.mp4"
    write_clip(str(path), handheld[0], FPS)  # 90 frames, 320x180
    return path


def _info(w=320, h=180):
    return StreamInfo(width=w, height=h, fps=FPS, time_base=Fraction(1, 30), frame_count=None, codec="h264",
                      pix_fmt="yuv420p")


def _get(url, timeout=10, headers=None):
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def _events(url, timeout=30):
    """Every server-sent event of ``url`` until ``end``: [(name, data)]."""
    out, name = [], None
    with urllib.request.urlopen(url, timeout=timeout) as r:
        for raw in r:
            line = raw.decode().rstrip("\n")
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                out.append((name, json.loads(line[6:])))
                if name == "end":
                    return out
    return out


def _wait_for_event_streams(view, n: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while view.server._httpd.event_streams < n:
        assert time.monotonic() < deadline, "the event stream did not open"
        time.sleep(0.02)


class _Pace:
    """Slows the run (observes only), so clients can act while it lasts."""

    needs_tracks = False
    needs_pictures = False

    def __init__(self, fps=60):
        self.period = 1 / fps

    def start(self, info):
        pass

    def frame(self, record, source, output):
        time.sleep(self.period)

    def close(self):
        pass


# ------------------------------------------------------------------ addresses and tokens

@pytest.mark.parametrize("text, host, port", [
    (None, "127.0.0.1", 8765), ("127.0.0.1:9000", "127.0.0.1", 9000), (":9001", "127.0.0.1", 9001),
    ("0.0.0.0", "0.0.0.0", 8765), ("robot.local:80", "robot.local", 80), ("[::1]:8000", "::1", 8000),
    ("::", "::", 8765),
])
def test_view_addresses(text, host, port):
    a = parse_address(text)
    assert (a.host, a.port) == (host, port)


@pytest.mark.parametrize("text", ["8765", "host:port", "1.2.3.4:70000", "[::1", "[::1]x"])
def test_bad_view_addresses_are_refused(text):
    with pytest.raises(StabError):
        parse_address(text)


def test_only_the_loopback_goes_without_a_token():
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert token_for(ViewAddress(host)) is None
    tokens = {token_for(ViewAddress(h)) for h in ("0.0.0.0", "192.168.1.20", "robot.local", "::")}
    assert None not in tokens and len(tokens) == 4 and all(len(t) >= 20 for t in tokens)
    # The printed URL carries it, so opening that URL just works.
    assert view_url("192.168.1.20", 8765, "abc") == "http://192.168.1.20:8765/?token=abc"
    assert view_url("0.0.0.0", 8765, "abc").endswith(":8765/?token=abc")
    assert view_url("::1", 8000) == "http://[::1]:8000/"


def test_guarded_view_refuses_pictures_and_data_without_its_token():
    view = ViewTap("127.0.0.1:0", token="right-token")
    try:
        view.start(_info())
        img = np.full((180, 320, 3), 90, np.uint8)
        view.frame(_record(0), img, img)
        base = view.url.split("?")[0]
        assert view.url == base + "?token=right-token"
        for path in ("status.json", "events", "frame.jpg?after=0"):
            for suffix in ("", "?token=wrong" if "?" not in path else "&token=wrong"):
                code, _, body = _get(base + path + suffix)
                assert code == 403, (path, suffix)
                assert b"token" in body and b"right-token" not in body
        code, _, page = _get(base)  # the page itself holds no data, and not the token
        assert code == 200 and b"right-token" not in page
        code, _, body = _get(base + "status.json?token=right-token")
        assert code == 200 and json.loads(body)["info"]["width"] == 320
        code, headers, jpeg = _get(base + "frame.jpg?after=0&token=right-token")
        assert code == 200 and headers["Content-Type"] == "image/jpeg" and jpeg[:2] == b"\xff\xd8"
    finally:
        view.close()


def test_idle_and_trickling_sockets_never_lock_the_operator_out():
    """40 connections that send nothing, or a byte now and then, took all 32 places: every real request
    failed. A newcomer now takes the place of one only waiting (the address holding most first); a
    connection being answered (an event stream) is never dropped."""
    from stabcli.view.server import MAX_CLIENTS

    view = ViewTap("0.0.0.0:0", token="t0ken")  # a LAN bind: the idle sockets need no token
    held = []
    try:
        view.start(_info())
        img = np.full((180, 320, 3), 90, np.uint8)
        view.frame(_record(0), img, img)
        port = int(view.url.split(":")[2].split("/")[0])
        events = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        events.request("GET", "/events?token=t0ken")
        stream = events.getresponse()
        assert stream.status == 200
        for i in range(MAX_CLIENTS + 8):  # from another address than the operator's: 127.0.0.2
            sock = socket.create_connection(("127.0.0.1", port), source_address=("127.0.0.2", 0))
            if i % 2:
                sock.sendall(b"GET /status")  # a request line that never ends
            held.append(sock)
        time.sleep(1.2)  # a connection younger than 1 s is about to be answered, not idle
        for _ in range(5):
            code, _, body = _get(f"http://127.0.0.1:{port}/status.json?token=t0ken")
            assert code == 200 and json.loads(body)["info"]["width"] == 320
        view.frame(_record(1), img, img)
        assert b"event:" in stream.read1(65536)  # the stream open before the flood is still served
        assert view.server._httpd.clients <= MAX_CLIENTS
    finally:
        for sock in held:
            sock.close()
        view.close()


def test_loopback_view_answers_only_to_loopback_host_names():
    """A web page elsewhere cannot reach the view through a DNS name rebound to 127.0.0.1."""
    view = ViewTap("127.0.0.1:0")
    try:
        assert _get(view.url + "status.json")[0] == 200
        assert _get(view.url + "status.json", headers={"Host": f"localhost:{view.server.port}"})[0] == 200
        assert _get(view.url + "status.json", headers={"Host": f"evil.example:{view.server.port}"})[0] == 403
    finally:
        view.close()


def test_a_port_in_use_is_refused_before_any_work(tmp_path, clip):
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen(1)
    port = holder.getsockname()[1]
    try:
        res = CliRunner().invoke(stabilize_main, [str(clip), "-o", str(tmp_path / "o.mp4"), "--view",
                                                  f"127.0.0.1:{port}", "--transforms", str(tmp_path / "t.csv")])
    finally:
        holder.close()
    assert res.exit_code == 2, res.output
    assert "address already in use" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o.mp4").exists() and not (tmp_path / "t.csv").exists()


def test_view_is_refused_in_batch_mode(tmp_path, clip):
    res = CliRunner().invoke(stabilize_main, [str(clip), str(clip), "-o", str(tmp_path) + "/", "--view"])
    assert res.exit_code == 2 and "--view" in res.stderr


def test_page_is_self_contained_and_small():
    page = page_bytes().decode()
    assert len(page) < 40_000
    assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:)?//", page)  # nothing fetched from elsewhere
    assert "http://" not in page and "https://" not in page
    for endpoint in ("/events", "/frame.jpg", "/status.json"):
        assert endpoint in page


# ------------------------------------------------------------------ the run

def test_cli_view_serves_the_run_and_says_where(tmp_path, clip):
    """``stabilize CLIP -o OUT --view`` with a file input and --realtime, as on a camera-less machine."""
    out = tmp_path / "steady.mp4"
    proc = subprocess.Popen([sys.executable, "-m", "stabcli", str(clip), "-o", str(out), "--realtime", "-q",
                             "--view", "127.0.0.1:0"], stderr=subprocess.PIPE, text=True, cwd=str(REPO))
    try:
        line = proc.stderr.readline()
        m = re.fullmatch(r"view: (http://127\.0\.0\.1:(\d+)/)\n", line)
        assert m, line
        # The picture is asked for while the run lasts: once the stream has ended the process
        # closes its socket and exits, and a request then may meet a reset, not an answer.
        picture: list = []
        def ask():
            for _ in range(10):  # 204: no picture within the server's 2 s wait (a slow start), ask again
                picture[:] = [_get(m.group(1) + "frame.jpg?after=0", timeout=5)]
                if picture[0][0] != 204:
                    return

        asker = threading.Thread(target=ask)
        asker.start()
        events = _events(m.group(1) + "events")
        asker.join(timeout=30)
        code, _, jpeg = picture[0]
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    names = [n for n, _ in events]
    assert names[0] == "info" and names[-1] == "end" and "status" in names
    info = events[0][1]
    assert (info["width"], info["height"], info["fps"], info["budget"]) == (320, 180, 30.0, [16.0, 9.0])
    rows = [r for n, d in events if n == "rows" for r in d]
    assert [r["f"] for r in rows] == list(range(len(rows))) and len(rows) > 45  # every frame, in order
    assert any("wk" in r for r in rows) and any("wr" in r for r in rows)  # latency as it was measured
    assert all(r["dx"] is not None and r["gx"] is not None for r in rows)
    final = [d for n, d in events if n == "status"][-1]
    # --realtime is live: on a loaded machine a stale frame may be skipped, and is counted.
    assert final["ended"] and final["frames"] + final["dropped"] == 90 and final["frames"] == len(rows)
    assert code == 200 and jpeg[:2] == b"\xff\xd8"  # a JPEG picture of the run
    assert len(read_frames(out)) == final["frames"]


def test_rows_match_the_trace_of_the_same_run(tmp_path, clip):
    view = ViewTap("127.0.0.1:0")
    trace = tmp_path / "t.csv"
    got: list = []
    reader = threading.Thread(target=lambda: got.extend(_events(view.url + "events")))
    reader.start()
    _wait_for_event_streams(view, 1)
    stabilize_file(str(clip), str(tmp_path / "o.mp4"), taps=[view, TraceWriter(trace)])
    reader.join(timeout=30)
    rows = [r for n, d in got if n == "rows" for r in d]
    from stabcli.diagnostics import read_trace

    t = read_trace(trace)
    assert len(rows) == len(t["frame"]) == 90
    assert np.allclose([r["dx"] for r in rows], t["dx_px"], atol=1e-3)
    assert np.allclose([r["cy"] for r in rows], t["corr_y_px"], atol=0.01)
    assert np.allclose([r["sx"] for r in rows][1:], np.diff(t["smooth_x_px"]), atol=1e-3)


def _differ(a: list, b: list) -> list[tuple[int, int]]:
    """(frame, largest pixel difference) of the frames that are not identical."""
    return [(i, int(np.abs(x.astype(int) - y).max())) for i, (x, y) in enumerate(zip(a, b)) if not np.array_equal(x, y)]


#: Lossless output for the comparisons below: the frames written are exactly the pictures the
#: stabilizer made. (x264's own output can differ in a few early frames between two runs of one
#: process whatever the taps: the first run after some other tests did, with or without the view.)
LOSSLESS = SinkOptions(codec="ffv1", copy_audio=False)


def test_view_changes_nothing_in_the_output_and_keeps_the_planar_path(tmp_path, clip):
    from stabcli.diagnostics import TraceRecorder

    rec_plain, rec_watched = TraceRecorder(), TraceRecorder()
    plain = stabilize_file(str(clip), str(tmp_path / "plain.mkv"), sink_opts=LOSSLESS, taps=[rec_plain])
    view = ViewTap("127.0.0.1:0")
    seen: list = []

    def watch():  # a page that takes a few pictures, then goes away abruptly (RST) mid-run
        after = 0
        while len(seen) < 3:
            code, headers, body = _get(f"{view.url}frame.jpg?after={after}")
            if code == 200:
                after = int(headers["X-Seq"])
                seen.append(body)
            elif code == 410:
                return
        s = socket.create_connection(("127.0.0.1", view.server.port))
        s.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()

    t = threading.Thread(target=watch)
    t.start()
    watched = stabilize_file(str(clip), str(tmp_path / "watched.mkv"), sink_opts=LOSSLESS,
                             taps=[view, _Pace(30), rec_watched])
    t.join(timeout=30)
    assert len(seen) == 3, "the page got no pictures while the run lasted"
    assert watched.planar and plain.planar and watched.frames_out == plain.frames_out == 90
    ca, cb = rec_plain.columns(), rec_watched.columns()  # the same stabilization, number for number
    assert [k for k in ca if not np.array_equal(ca[k], cb[k], equal_nan=ca[k].dtype.kind == "f")] == []
    a, b = read_frames(tmp_path / "plain.mkv"), read_frames(tmp_path / "watched.mkv")
    assert len(a) == len(b) == 90
    assert _differ(a, b) == []  # and the same pictures, pixel for pixel


class _Timed:
    """The view as the run sees it, with the time each ``frame`` call took on the stabilizer's thread."""

    needs_tracks = False
    needs_pictures = False

    def __init__(self, view):
        self.view = view
        self.calls_s: list[float] = []

    def start(self, info):
        self.view.start(info)

    def watch(self, **kw):
        self.view.watch(**kw)

    def frame(self, record, source, output):
        t0 = time.perf_counter()
        self.view.frame(record, source, output)
        self.calls_s.append(time.perf_counter() - t0)

    def close(self):
        self.view.close()


@pytest.mark.realtime
def test_a_client_that_never_reads_does_not_stall_the_run(tmp_path, clip):
    view = ViewTap("127.0.0.1:0")
    port = view.server.port
    stuck = []
    for request in (b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
                    b"GET /frame.jpg?after=0 HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n" * 200,  # pipelined, never read
                    b""):  # connects and says nothing
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.connect(("127.0.0.1", port))
        s.sendall(request)
        stuck.append(s)
    good: list = []

    def well_behaved():
        after = 0
        while True:
            code, headers, _ = _get(f"{view.url}frame.jpg?after={after}")
            if code != 200:
                return
            after = int(headers["X-Seq"])
            good.append(after)

    g = threading.Thread(target=well_behaved)
    g.start()
    timed = _Timed(view)
    try:
        _wait_for_event_streams(view, 1)
        t0 = time.perf_counter()
        result = stabilize_file(str(clip), str(tmp_path / "o.mp4"), taps=[timed, _Pace(30)])
        run_s = time.perf_counter() - t0
    finally:
        for s in stuck:
            s.close()
        g.join(timeout=30)
    assert result.frames_out == 90 and len(timed.calls_s) == 90
    # The stabilizer's thread only hands references over: never held up by a client (a stuck write
    # would hold it for the 10 s socket timeout); 0.5 s leaves room for a loaded machine's scheduler.
    assert max(timed.calls_s) < 0.5, max(timed.calls_s)
    assert run_s < 90 / 30 + 20, run_s  # 3 s of pacing; close() waits for pages 1.5 s at most
    assert len(good) >= 10, "a well-behaved page was held up by the one that never reads"


# ------------------------------------------------------------------ a finished run: stabcli view

def test_stabcli_view_charts_a_saved_trace(tmp_path, clip):
    trace = tmp_path / "run.json"
    stabilize_file(str(clip), str(tmp_path / "o.mp4"), taps=[TraceWriter(trace)])
    proc = subprocess.Popen([sys.executable, "-m", "stabcli.cli.tools", "view", str(trace), "--listen", "127.0.0.1:0",
                             "--no-browser", "--size", "320x180"], stderr=subprocess.PIPE, text=True, cwd=str(REPO))
    try:
        line = proc.stderr.readline()
        m = re.match(r"view: (http://127\.0\.0\.1:\d+/) +\(90 frames", line)
        assert m, line
        events = _events(m.group(1) + "events")
        code, _, page = _get(m.group(1))
        assert code == 200 and b"stabview" in page
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    info = events[0][1]
    assert info["mode"] == "trace" and info["pictures"] is False and info["budget"] == [16.0, 9.0]
    rows = [r for n, d in events if n == "rows" for r in d]
    assert [r["f"] for r in rows] == list(range(90)) and events[-1][0] == "end"


def test_stabcli_view_of_a_missing_trace_is_one_line(tmp_path):
    from stabcli.cli.tools import main

    res = CliRunner().invoke(main, ["view", str(tmp_path / "nope.csv"), "--no-browser", "--listen", "127.0.0.1:0"])
    assert res.exit_code == 1
    assert res.stderr.strip().splitlines() == [f"stabcli: error: {tmp_path / 'nope.csv'}: no such file"]


def test_a_page_of_a_stream_that_has_not_started_waits(tmp_path):
    view = ViewTap("127.0.0.1:0")
    try:
        code, _, body = _get(view.url + "status.json")
        assert code == 200 and json.loads(body)["info"] is None
        conn = http.client.HTTPConnection("127.0.0.1", view.server.port, timeout=5)
        conn.request("GET", "/frame.jpg?after=0")
        t0 = time.monotonic()
        assert conn.getresponse().status == 204 and time.monotonic() - t0 > 1.5  # waited, then "nothing yet"
    finally:
        view.close()
