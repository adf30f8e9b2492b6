"""Diagnostic videos: tracked features over the source, and source beside output.

Both are taps for :func:`stabcli.job.stabilize_file`. Like the main output,
each video is a :class:`~stabcli.io.target.Target`: written to a hidden
partial file beside it and put in place when the tap is closed (end of input
or interrupt), so the target is either absent or a playable video. Audio is
never copied.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..io.sinks import STDOUT_FORMAT, FileSink, SinkOptions, open_sink
from ..io.sources import is_url
from ..io.target import Target

OUTLIER_BGR = (0, 0, 255)
#: Cells found fixed to the camera (--auto-ignore), left out of the fit.
FIXED_BGR = (255, 160, 0)
TEXT_BGR = (255, 255, 255)


def _palette(n: int = 48) -> list[tuple[int, int, int]]:
    """Distinct saturated BGR colours with no red in them (red marks outliers)."""
    # OpenCV hue runs 0..180 with red at both ends; keep 20..160, stepping by a
    # large prime so neighbouring track ids get far-apart hues.
    hues = [20 + (i * 53) % 141 for i in range(n)]
    hsv = np.array([[[h, 230, 255] for h in hues]], np.uint8)
    return [tuple(int(c) for c in bgr) for bgr in cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0]]


PALETTE = _palette()


def put_label(img: np.ndarray, text: str, org: tuple[int, int], scale: float, color=TEXT_BGR) -> None:
    """Text with a dark outline, readable on any picture (drawn in place).

    The outline is the same text, same stroke, drawn around the letters at
    one or two pixels' offset. A wider stroke would not do: OpenCV spaces the
    letters of a thicker stroke further apart, so its outline drifted away
    from the letters along the line and showed as ghost letters beside them.
    """
    thick = max(1, round(scale * 2))
    r = 1 if thick <= 2 else 2
    x, y = org
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            if (dx or dy) and dx * dx + dy * dy <= r * r + 1:
                cv2.putText(img, text, (x + dx, y + dy), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick,
                            cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)


class _VideoTap:
    """Shared plumbing: one FileSink opened on ``start``, finalised and renamed on ``close``."""

    needs_tracks = False
    needs_pictures = True  # draws on BGR frames: the run hands it BGR copies (stabcli.diagnostics.taps)

    def __init__(self, path: str | Target, sink_options: SinkOptions | None = None):
        # A bare path is checked on its own (library use); the CLI plans it with the run's other outputs.
        self.target = path if isinstance(path, Target) else Target.single(os.fspath(path), "overlay")
        self.path = self.target.path
        self.opts = sink_options or SinkOptions(copy_audio=False)
        if self.opts.copy_audio:
            self.opts = replace(self.opts, copy_audio=False)
        self._sink: FileSink | None = None
        self.frames_written = 0

    def _open(self, info) -> None:
        self._tb = info.time_base
        info = replace(info, copy_streams=())
        if is_url(self.target.path):  # streamed as -o streams one (mpegts over udp/srt/tcp)
            self._sink = open_sink(self.target.path, info, self.opts)
        elif self.target.in_place:
            # A FIFO, a device, stdout: a stream, written as -o writes one (NUT unless a format is given),
            # through a file Python opened (a FIFO's once its reader is there; FFmpeg's own open waits for ever).
            stream = self.target.open_file("wb", buffering=0)
            self._sink = FileSink(stream, info, replace(self.opts, format=self.opts.format or STDOUT_FORMAT))
        else:
            self._sink = FileSink(self.target.write_path, info, self.opts)

    def _write(self, image: np.ndarray, time_s: float) -> None:
        pts = int(round(time_s / float(self._tb))) if self._tb else None
        self._sink.write(image, pts)
        self.frames_written += 1

    def close(self) -> None:
        """Finalise the container and move it onto the target; safe to call twice."""
        if self._sink is None:
            return
        sink, self._sink = self._sink, None
        sink.close()
        if self.frames_written:
            self.target.commit()
        else:
            self.target.discard()

    def abort(self) -> None:
        """Drop the partial file (the run failed); the target is left as it was."""
        sink, self._sink = self._sink, None
        if sink is not None:
            try:
                sink.close()
            except Exception:
                pass
        self.target.discard()


class TrackOverlayTap(_VideoTap):
    """Video of the *source* frames with the tracked features drawn on them.

    Each current point is a filled circle (inlier of the motion fit) or a
    red x (outlier), at the end of a trail through its last ``trail_frames``
    positions, one colour per track. Tracks carry no ids across frames, so
    a trail is continued when a point's previous position lies within
    ``match_px`` of a point of the previous frame; anything else starts a
    new trail (re-seeded corners). A status line gives the frame number,
    method, counts and fallback reason.

    Parameters
    ----------
    path : str
        Output video (container from the extension).
    trail_frames : int
        Positions kept per trail.
    match_px : float
        Largest distance, in full-resolution pixels, at which a point continues a trail.
    sink_options : SinkOptions, optional
        Encoder settings; audio is never copied.
    """

    needs_tracks = True

    def __init__(self, path, trail_frames: int = 10, match_px: float = 1.0, sink_options: SinkOptions | None = None):
        super().__init__(path, sink_options)
        self.trail_frames = max(2, int(trail_frames))
        self.match_px = float(match_px)
        self._heads = np.empty((0, 2))  # previous frame's current points
        self._trails: list[tuple[int, deque]] = []  # (track id, positions) aligned with _heads
        self._next_id = 0

    def start(self, info) -> None:
        self._open(info)

    def _update_trails(self, prev_pts: np.ndarray, curr_pts: np.ndarray) -> None:
        trails = []
        taken = set()
        if len(self._heads) and len(prev_pts):
            d2 = ((prev_pts[:, None, :] - self._heads[None, :, :]) ** 2).sum(axis=2)
            nearest = d2.argmin(axis=1)
            near_ok = d2[np.arange(len(prev_pts)), nearest] <= self.match_px**2
        else:
            nearest = near_ok = None
        for i, (p, c) in enumerate(zip(prev_pts, curr_pts)):
            j = int(nearest[i]) if near_ok is not None and near_ok[i] else -1
            if j >= 0 and j not in taken:
                taken.add(j)
                tid, old = self._trails[j]
                pts = deque(old, maxlen=self.trail_frames)
            else:
                tid, self._next_id = self._next_id, self._next_id + 1
                pts = deque([tuple(p)], maxlen=self.trail_frames)
            pts.append(tuple(c))
            trails.append((tid, pts))
        self._trails = trails
        self._heads = np.asarray(curr_pts, np.float64).reshape(-1, 2)

    @property
    def trails(self) -> list[tuple[int, np.ndarray]]:
        """Current trails as (track id, positions (K, 2), oldest first), one per current point."""
        return [(tid, np.array(pts)) for tid, pts in self._trails]

    def frame(self, record, source_image, output_image=None) -> None:
        self._write(self.render(record, source_image), record.time_s)

    def render(self, record, source_image: np.ndarray) -> np.ndarray:
        """The overlay picture for one frame (also advances the trails); usable without a file."""
        img = np.array(source_image, copy=True)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if record.tracks is None:
            self._update_trails(np.empty((0, 2)), np.empty((0, 2)))
            inliers = np.zeros(0, bool)
        else:
            prev_pts, curr_pts, inliers = record.tracks
            self._update_trails(np.asarray(prev_pts, float).reshape(-1, 2), np.asarray(curr_pts, float).reshape(-1, 2))
            inliers = np.asarray(inliers, bool).ravel()
        # Marks scale with the picture, so they read the same at 360p and 4K.
        h, w = img.shape[:2]
        _draw_fixed(img, record.fixed_rects, thick=max(1, round(h / 360)))
        self._draw(img, inliers, radius=max(2, round(h / 180)), thick=max(1, round(h / 360)))
        self._draw_status(img, record, font=max(0.3, min(h / 720 * 0.7, w / 1100)))
        return img

    def _draw(self, img: np.ndarray, inliers: np.ndarray, radius: int, thick: int) -> None:
        r, t = radius, thick
        for (tid, pts), inl in zip(self._trails, inliers):
            color = PALETTE[tid % len(PALETTE)]
            line = np.round(np.array(pts)).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [line], False, color, t, cv2.LINE_AA)
            x, y = (int(round(v)) for v in pts[-1])
            if inl:
                cv2.circle(img, (x, y), r, color, -1, cv2.LINE_AA)
            else:
                cv2.drawMarker(img, (x, y), OUTLIER_BGR, cv2.MARKER_TILTED_CROSS, 3 * r, t + 1, cv2.LINE_AA)

    def _draw_status(self, img: np.ndarray, record, font: float) -> None:
        s = font
        line_px = int(32 * s) + 4
        text = (f"frame {record.index}  {record.method}  features {record.features}  "
                f"tracked {record.tracked}  inliers {record.inliers}")
        put_label(img, text, (8, line_px), s)
        if record.failure:
            put_label(img, f"fallback: {record.failure}", (8, 2 * line_px), s, OUTLIER_BGR)
        if record.scene_cut:
            put_label(img, "scene cut", (8, 3 * line_px), s, (0, 255, 255))
        legend = "o inlier   x outlier" + ("   [] fixed to the camera" if record.fixed_share > 0 else "")
        put_label(img, legend, (8, img.shape[0] - 10), s * 0.8)


def _draw_fixed(img: np.ndarray, rects, thick: int) -> None:
    """Outline the cells found fixed to the camera, and tint them (the picture stays readable)."""
    if rects is None or not len(rects):
        return
    tint = img.copy()
    for x, y, w, h in np.round(rects).astype(int):
        cv2.rectangle(tint, (x, y), (x + w - 1, y + h - 1), FIXED_BGR, -1)
    cv2.addWeighted(tint, 0.25, img, 0.75, 0, dst=img)
    for x, y, w, h in np.round(rects).astype(int):
        cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), FIXED_BGR, thick)


def stack_vertically(width: int, height: int) -> bool:
    """Original above stabilized only for frames more than twice as wide as tall.

    On a 16:9 screen the two halves show largest side by side up to 16:9
    frames and stacked beyond; 2:1 keeps the usual landscape sizes side by
    side (16:9, 1.85:1 shown as they always were) and stacks panoramas and
    2.39:1 cinema, which side by side would make a strip. Portrait frames
    always go side by side: stacked, a phone's 1080x1920 made 1080x3840.
    """
    return width > 2 * height


@dataclass(frozen=True)
class SideBySide:
    """Layout of an original and a stabilized picture in one: side by side, or stacked for portrait.

    Side by side for landscape and portrait frames alike; stacked (original
    on top) only for frames more than twice as wide as tall
    (:func:`stack_vertically`), or as ``layout`` forces. Both halves
    are scaled down (never up) to ``panel``, with even sides so 4:2:0 keeps
    the whole of both. Used by :class:`CompareTap` (a video) and the live
    view (:mod:`stabcli.view`, JPEG pictures).
    """

    vertical: bool
    panel: tuple[int, int]  # (width, height) of each half
    font: float

    @classmethod
    def fit(cls, width: int, height: int, max_width_px: int, layout: str = "auto",
            max_panel_height_px: int | None = None) -> SideBySide:
        """The layout of ``width x height`` frames in a picture at most ``max_width_px`` wide."""
        if layout not in ("auto", "horizontal", "vertical"):
            raise ValueError(f"layout must be auto, horizontal or vertical, not {layout!r}")
        vertical = stack_vertically(width, height) if layout == "auto" else layout == "vertical"
        across = width if vertical else 2 * width
        s = min(1.0, max_width_px / across)
        if max_panel_height_px:
            s = min(s, max_panel_height_px / height)
        panel = (width, height) if s == 1.0 else (max(2, 2 * round(width * s / 2)), max(2, 2 * round(height * s / 2)))
        return cls(vertical, panel, max(0.45, panel[1] / 720 * 0.9))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the whole picture."""
        pw, ph = self.panel
        return (pw, 2 * ph) if self.vertical else (2 * pw, ph)

    def render(self, source_image: np.ndarray, output_image: np.ndarray,
               labels: tuple[str, str] = ("original", "stabilized")) -> np.ndarray:
        """Both BGR (or gray) pictures, scaled to the panel and labelled, in one BGR picture."""
        halves = []
        for img, label in zip((source_image, output_image), labels):
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            if (img.shape[1], img.shape[0]) != self.panel:
                img = cv2.resize(img, self.panel, interpolation=cv2.INTER_AREA)
            else:
                img = img.copy()
            put_label(img, label, (10, int(34 * self.font) + 6), self.font)
            halves.append(img)
        both = np.vstack(halves) if self.vertical else np.hstack(halves)
        # A thin divider drawn over the seam, so the picture size stays exactly 2x.
        pw, ph = self.panel
        if self.vertical:
            both[ph - 1:ph + 1] = 255
        else:
            both[:, pw - 1:pw + 1] = 255
        return both


class CompareTap(_VideoTap):
    """Video of the original and the stabilized frame together, labelled.

    Side by side for landscape and portrait frames alike (a phone's
    1080x1920 gives 2160x1920, scaled to 1920x1706, where stacking gave a
    1080x3840 strip no screen shows whole); stacked (original on top) only
    for frames more than twice as wide as tall (see :func:`stack_vertically` and :class:`SideBySide`),
    or as ``layout`` forces. Both halves are scaled down (never up) so the
    video is at most ``max_width_px`` wide.

    Parameters
    ----------
    path : str
        Output video (container from the extension).
    max_width_px : int
        Upper bound on the output width.
    labels : (str, str)
        Captions of the original and the stabilized half.
    layout : {"auto", "horizontal", "vertical"}
    sink_options : SinkOptions, optional
        Encoder settings; audio is never copied.
    """

    def __init__(self, path, max_width_px: int = 1920, labels: tuple[str, str] = ("original", "stabilized"),
                 layout: str = "auto", sink_options: SinkOptions | None = None):
        super().__init__(path, sink_options)
        SideBySide.fit(2, 2, 2, layout)  # a bad layout fails now, not at the first frame
        self.max_width_px = int(max_width_px)
        self.labels = labels
        self.layout = layout

    def start(self, info) -> None:
        self._layout = SideBySide.fit(info.width, info.height, self.max_width_px, self.layout)
        self.vertical, self.panel, self.size = self._layout.vertical, self._layout.panel, self._layout.size
        self._open(replace(info, width=self.size[0], height=self.size[1]))

    def frame(self, record, source_image, output_image) -> None:
        self._write(self.render(source_image, output_image), record.time_s)

    def render(self, source_image: np.ndarray, output_image: np.ndarray) -> np.ndarray:
        """The comparison picture for one frame pair (needs :meth:`start` for the layout)."""
        return self._layout.render(source_image, output_image, self.labels)
