"""The live view as a tap of the run: pictures and numbers handed to a server, never waited for.

:meth:`ViewTap.frame` runs on the stabilizer's thread and only keeps
references: the frame's record, and the newest (source, stabilized) pair in
a slot of one, replaced by every frame. A worker thread of its own turns the
records into rows, scales and JPEG-encodes the newest pair when a page
wants a picture (at most at the run's frame rate), and publishes both in a
:class:`~stabcli.view.hub.Hub` that the server's threads read. A picture the
worker had no time for is skipped and counted, never queued, so the view
costs the run the same whether pages are fast, slow or gone.

Pictures may be BGR arrays or planar :class:`~stabcli.picture.YUV420`
frames (``needs_pictures = False``: the run stays on the planar path and
gives the same output with or without the view). Pictures are only read,
never written: the encoder and the view may look at the same frame.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from ..diagnostics.dump import record_row
from ..diagnostics.overlay import SideBySide
from ..diagnostics.plots import crop_budget_px
from ..picture import YUV420
from .address import ViewAddress, parse_address, token_for
from .hub import Hub
from .rows import smooth_of, view_row
from .server import ViewServer


@dataclass(frozen=True)
class ViewOptions:
    """How much picture the view sends, and how much history it keeps."""

    # Both pictures in one JPEG at most 1280 px wide (640 px a half, landscape) and
    # 480 px a half tall: enough to judge the shake on a laptop or a tablet, and
    # scaling 720p by exactly 1/2 keeps the JPEG work to a few ms a picture.
    max_width_px: int = 1280
    max_panel_height_px: int = 480
    jpeg_quality: int = 75
    # Pictures a second at most, whatever the run's rate (a 120 fps camera).
    max_fps: float = 60.0
    # Stream time a page that connects mid-run is sent at once (it charts ~10 s).
    window_s: float = 12.0

    def __post_init__(self) -> None:
        if not 16 <= self.max_width_px <= 8192 or not 16 <= self.max_panel_height_px <= 8192:
            raise ValueError("view picture size must be between 16 and 8192 px")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("JPEG quality must be between 1 and 100")
        if self.max_fps <= 0 or self.window_s <= 0:
            raise ValueError("view rate and window must be > 0")


def small_bgr(img, panel: tuple[int, int]) -> np.ndarray:
    """``img`` (BGR, gray or YUV420) as BGR, scaled to ``panel``; YUV420 is scaled before its conversion."""
    if isinstance(img, YUV420):
        pw, ph = panel
        if (img.width, img.height) == panel:
            return img.to_bgr()
        y = cv2.resize(img.y, (pw, ph), interpolation=cv2.INTER_AREA)
        u = cv2.resize(img.u, (pw // 2, ph // 2), interpolation=cv2.INTER_AREA)
        v = cv2.resize(img.v, (pw // 2, ph // 2), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(np.concatenate([y.ravel(), u.ravel(), v.ravel()]).reshape(-1, pw),
                            cv2.COLOR_YUV2BGR_I420)
    if (img.shape[1], img.shape[0]) != panel:
        img = cv2.resize(img, panel, interpolation=cv2.INTER_AREA)
    return img


class ViewTap:
    """Serve the run live to browsers: raw beside stabilized, and its numbers charted.

    The server listens from construction (a port in use fails before the
    run) until :meth:`close`, which marks the stream ended, gives open pages
    a moment to hear it, and stops.

    Parameters
    ----------
    address : ViewAddress or str, optional
        Where to listen (``HOST:PORT``); the default is 127.0.0.1:8765.
    crop_percent : float
        The run's crop, for the correction chart's budget lines.
    title : str
        Name shown on the page (the input's).
    token : str, optional
        Required of every request for pictures and numbers. None: a random
        one for any host but the loopback, none on the loopback.
    options : ViewOptions, optional

    Examples
    --------
    >>> view = ViewTap("127.0.0.1:8765", title="cam")                 # doctest: +SKIP
    >>> print(view.url)                                                # doctest: +SKIP
    >>> stabilize_file("0", "cam.mp4", taps=[view], live=True)         # doctest: +SKIP
    """

    needs_tracks = False
    needs_pictures = False  # takes YUV420 planes as they are: the run keeps its planar path

    def __init__(self, address: ViewAddress | str | None = None, crop_percent: float = 10.0, title: str = "",
                 token: str | None = None, options: ViewOptions | None = None):
        self.address = address if isinstance(address, ViewAddress) else parse_address(address)
        self.options = options or ViewOptions()
        self.crop_percent = float(crop_percent)
        self.title = title
        token = token_for(self.address, token)
        self.hub = Hub(window_s=self.options.window_s)
        self.server = ViewServer(self.hub, self.address, token)
        self.url = self.server.url
        self._cv = threading.Condition()
        self._records: deque = deque(maxlen=4096)
        self._picture = None  # (frame index, source, stabilized): the newest only
        self._encoded = 0  # pictures made
        self._skipped = 0  # frames no picture was made of while a page was watching (newest only)
        self._watching = False
        self._encode_failed = False
        self.rows_lost = 0  # records the worker could not keep up with (counted, never waited for)
        self._stop = False
        self._worker: threading.Thread | None = None
        self._latency = None
        self._reader = None
        self._closed = False

    # ------------------------------------------------------------------ tap protocol

    def start(self, info) -> None:
        """The stream begins: ``info`` has its ``width``, ``height`` and ``fps`` (a StreamInfo, or any object)."""
        w, h = info.width, info.height
        o = self.options
        self._layout = SideBySide.fit(w, h, o.max_width_px, max_panel_height_px=o.max_panel_height_px)
        self._period_s = 1.0 / min(o.max_fps, info.fps if info.fps and info.fps > 0 else 30.0)
        bx, by = crop_budget_px(self.crop_percent, (w, h))
        name = self.title or getattr(info, "name", "") or ""
        self.hub.set_info({"mode": "live", "name": name, "width": w, "height": h, "fps": info.fps,
                           "live": bool(getattr(info, "live", False)), "pictures": True,
                           "budget": [round(bx, 2), round(by, 2)], "crop": self.crop_percent,
                           "picture": list(self._layout.size), "vertical": self._layout.vertical})
        self._t0 = time.monotonic()
        self._worker = threading.Thread(target=self._run, name="stabcli-view", daemon=True)
        self._worker.start()

    def watch(self, latency=None, reader=None) -> None:
        """Called by the run with its :class:`~stabcli.latency.LatencyStats` and reader (drop count)."""
        self._latency, self._reader = latency, reader

    def frame(self, record, source_image, output_image) -> None:
        # The stabilizer's thread: keep references and return (no copy, no encode, no wait).
        with self._cv:
            if len(self._records) == self._records.maxlen:
                self.rows_lost += 1
            self._records.append(record)
            if self._picture is not None and self._watching:
                self._skipped += 1  # replaced before the worker took it
            self._picture = (record.index, source_image, output_image)
            self._cv.notify()

    def close(self) -> None:
        """End of the stream: last rows and picture out, pages told, server stopped. Safe twice."""
        if self._closed:
            return
        self._closed = True
        if self._worker is not None:
            with self._cv:
                self._stop = True
                self._cv.notify()
            self._worker.join(timeout=5.0)
        self.hub.end()
        self.server.wait_for_pages(1.5)
        self.server.close()

    # ------------------------------------------------------------------ worker

    def _run(self) -> None:
        prev_smooth = None
        next_picture = next_status = 0.0
        fps_marks: deque = deque()  # (monotonic time, frames) over the last second, for the rate
        lat_mark = (0, 0.0, 0, 0.0)
        frames = fallbacks = limited = 0
        while True:
            with self._cv:
                now = time.monotonic()
                self._watching = self.hub.wanted()
                due = now >= next_picture and self._watching
                if not (self._records or self._stop or (due and self._picture is not None)):
                    # Until the next frame comes, or the newest picture falls due for a page.
                    self._cv.wait(max(0.005, min(0.25, next_picture - now)) if self._watching else 0.25)
                records = list(self._records)
                self._records.clear()
                picture = self._picture
                stop = self._stop
            rows = []
            for rec in records:
                tr = record_row(rec)
                rows.append(view_row(tr, prev_smooth))
                prev_smooth = smooth_of(tr)
                fallbacks += bool(rec.failure)
                limited += rec.limit_factor < 1.0
            frames += len(rows)
            if rows and self._latency is not None:
                lat_mark = self._latency_means(rows[-1], lat_mark)
            self.hub.add_rows(rows)
            now = time.monotonic()
            if picture is not None and (stop or (now >= next_picture and self.hub.wanted())):
                with self._cv:
                    fresh = self._picture is picture
                    if fresh:
                        self._picture = None  # taken: the next frame fills the slot again
                if fresh:
                    self._encode(picture)
                    next_picture = now + self._period_s
            if stop or now >= next_status:
                fps_marks.append((now, frames))
                while len(fps_marks) > 2 and fps_marks[1][0] < now - 1.0:
                    fps_marks.popleft()
                self.hub.set_status(self._status(frames, fallbacks, limited, fps_marks, now, stop))
                next_status = now + 0.25
            if stop:
                return

    def _latency_means(self, row: dict, mark: tuple) -> tuple:
        """Mean work and read->written time of the frames since the last mark, put on ``row``."""
        lat = self._latency
        n_w, s_w, n_r, s_r = lat.work.n, lat.work.sum_ms, lat.to_written.n, lat.to_written.sum_ms
        if n_w > mark[0]:
            row["wk"] = round((s_w - mark[1]) / (n_w - mark[0]), 2)
        if n_r > mark[2]:
            row["wr"] = round((s_r - mark[3]) / (n_r - mark[2]), 2)
        return n_w, s_w, n_r, s_r

    def _encode(self, picture) -> None:
        index, source, output = picture
        try:
            panel = self._layout.panel
            both = self._layout.render(small_bgr(source, panel), small_bgr(output, panel))
            ok, buf = cv2.imencode(".jpg", both, [cv2.IMWRITE_JPEG_QUALITY, self.options.jpeg_quality])
        except Exception as e:  # the view must never end the run: say it once, show no more pictures
            if not self._encode_failed:
                print(f"stabilize: warning: view: cannot make a picture ({type(e).__name__}: {e})", file=sys.stderr)
            self._encode_failed = True
            return
        if ok and not self._encode_failed:
            self._encoded += 1
            self.hub.put_jpeg(buf.tobytes(), index)

    def _status(self, frames, fallbacks, limited, marks, now, ended) -> dict:
        (t_a, f_a), (t_b, f_b) = marks[0], marks[-1]
        fps = (f_b - f_a) / (t_b - t_a) if t_b > t_a else 0.0
        with self._cv:
            encoded, skipped = self._encoded, self._skipped
        return {"frames": frames, "fps": round(fps, 1), "elapsed_s": round(now - self._t0, 1),
                "dropped": getattr(self._reader, "dropped", 0), "fallbacks": fallbacks, "limited": limited,
                "pictures": encoded, "skipped": skipped, "rows_lost": self.rows_lost,
                "ended": bool(ended)}
