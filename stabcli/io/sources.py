"""Video sources: files, URLs and stdin through PyAV; camera devices through OpenCV.

A source yields :class:`Frame` objects (BGR image + timestamp) in
presentation order and describes its stream once in :class:`StreamInfo`.
Audio (and other) packets it demuxes on the way are handed, untouched, to
``on_packet`` so a sink can copy them without decoding.

Cameras go through ``cv2.VideoCapture``: PyAV's wheels are built without
libavdevice's v4l2 input, while OpenCV's V4L2 backend ships in the
opencv-python-headless wheel and handles the usual MJPEG/YUYV webcams.
"""

from __future__ import annotations

import os
import re
import sys
import time
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Callable, Iterator, Protocol

import av
import numpy as np

from ..errors import StabError


@dataclass(frozen=True)
class StreamInfo:
    width: int
    height: int
    fps: float  # nominal (average) rate; frames carry their own timestamps
    time_base: Fraction
    frame_count: int | None  # as the container declares it (None if unknown)
    codec: str
    pix_fmt: str
    rotation_deg: int = 0  # display rotation to keep on the output (counter-clockwise)
    # Input streams a sink may copy (audio), as PyAV stream objects.
    copy_streams: tuple = field(default=(), compare=False)
    name: str = ""
    live: bool = False  # a camera, network stream or pipe: frames arrive in real time


@dataclass
class Frame:
    image: np.ndarray  # H x W x 3 uint8 BGR
    pts: int | None  # in ``StreamInfo.time_base``
    time_s: float
    rotation_deg: int = 0


class Source(Protocol):
    info: StreamInfo
    on_packet: Callable[[av.Packet], None] | None
    #: packets or frames that could not be decoded (reported at the end)
    decode_errors: int

    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None: ...


def _open_container(spec, **kw):
    try:
        return av.open(spec, mode="r", **kw)
    except FileNotFoundError:
        raise StabError(f"{spec}: no such file") from None
    except IsADirectoryError:
        raise StabError(f"{spec}: is a directory, not a video") from None
    except PermissionError:
        raise StabError(f"{spec}: permission denied") from None
    except av.error.FFmpegError as e:
        raise StabError(f"{spec}: cannot open as video ({_ff_reason(e)})") from None


def _ff_reason(e: Exception) -> str:
    msg = getattr(e, "strerror", None) or str(e)
    return msg.split(":")[0].strip() if msg else type(e).__name__


class AVSource:
    """Frames decoded by PyAV from a file, URL or file-like object."""

    def __init__(self, spec, name: str | None = None, copy_audio: bool = True, **open_kw):
        self.name = name or str(spec)
        if isinstance(spec, (str, os.PathLike)) and not str(spec).startswith(("-", "pipe:")) and "://" not in str(spec):
            path = os.fspath(spec)
            if os.path.isdir(path):
                raise StabError(f"{path}: is a directory, not a video")
            if os.path.exists(path) and os.path.getsize(path) == 0:
                raise StabError(f"{path}: empty file (0 bytes)")
        self._c = _open_container(spec, **open_kw)
        if not self._c.streams.video:
            kinds = sorted({s.type for s in self._c.streams}) or ["no streams"]
            self._c.close()
            raise StabError(f"{self.name}: no video stream (found: {', '.join(kinds)})")
        self._v = self._c.streams.video[0]
        self._v.thread_type = "AUTO"
        cc = self._v.codec_context
        if not cc.width or not cc.height:
            self._c.close()
            raise StabError(f"{self.name}: video stream has no picture size (not a video?)")
        rate = self._v.average_rate or self._v.guessed_rate or self._v.base_rate
        fps = float(rate) if rate else 0.0
        if not (0 < fps < 1000):
            fps = 30.0
        tb = self._v.time_base or (Fraction(1, round(fps)) if fps else Fraction(1, 30))
        self._copy = tuple(s for s in self._c.streams.audio) if copy_audio else ()
        self._frames: Iterator[Frame] | None = None
        self._first: Frame | None = None
        self.on_packet = None
        self.decode_errors = 0
        self.packets_read = 0
        # Read the first frame now: it tells the rotation, and a file that
        # opens but has no decodable picture fails here, before any output.
        self._frames = self._decode()
        self._first = next(self._frames, None)
        if self._first is None:
            self._c.close()
            raise StabError(f"{self.name}: no decodable video frame")
        rotation = self._first.rotation_deg
        self.info = StreamInfo(
            width=self._first.image.shape[1], height=self._first.image.shape[0], fps=fps, time_base=tb,
            frame_count=self._v.frames or None, codec=cc.name, pix_fmt=str(cc.pix_fmt), rotation_deg=rotation,
            copy_streams=self._copy, name=self.name,
        )

    def _decode(self) -> Iterator[Frame]:
        streams = (self._v, *self._copy)
        start = self._v.start_time or 0
        tb = self._v.time_base or Fraction(1, 30)
        pending: list[av.Packet] = []  # copy packets seen before the sink was attached
        demux = self._c.demux(*streams)
        while True:
            try:
                packet = next(demux)
            except StopIteration:
                break
            except av.error.EOFError:
                break
            except av.error.FFmpegError:
                # A damaged container: keep what decoded so far.
                self.decode_errors += 1
                break
            if packet.stream.index != self._v.index:
                if packet.dts is None:
                    continue
                if self.on_packet is None:
                    pending.append(packet)
                else:
                    for p in pending:
                        self.on_packet(p)
                    pending.clear()
                    self.on_packet(packet)
                continue
            self.packets_read += 1
            try:
                frames = packet.decode()
            except av.error.FFmpegError:
                self.decode_errors += 1
                continue
            for f in frames:
                yield self._to_frame(f, start, tb)
        try:
            for f in self._v.decode(None):
                yield self._to_frame(f, start, tb)
        except av.error.EOFError:
            pass  # the demuxer's own empty packet already flushed the decoder
        except av.error.FFmpegError:
            self.decode_errors += 1

    def _to_frame(self, f: av.VideoFrame, start: int, tb: Fraction) -> Frame:
        img = f.to_ndarray(format="bgr24")
        pts = f.pts
        t = float((pts - start) * tb) if pts is not None else float("nan")
        return Frame(img, pts, t, int(getattr(f, "rotation", 0) or 0))

    def __iter__(self) -> Iterator[Frame]:
        if self._first is not None:
            first, self._first = self._first, None
            yield first
        yield from self._frames

    def close(self) -> None:
        self._c.close()


@dataclass(frozen=True)
class SourceOptions:
    """How to open an input that does not describe itself (raw frames, cameras)."""

    input_format: str | None = None  # FFmpeg demuxer name, e.g. "rawvideo", "mpegts"
    size: tuple[int, int] | None = None  # (width, height) for raw input or a camera request
    pix_fmt: str | None = None  # raw input pixel format: bgr24, rgb24, gray, yuv420p
    fps: float | None = None  # raw input rate or a camera request
    copy_audio: bool = True
    timeout_s: float = 10.0  # network inputs: give up when nothing arrives for this long


RAW_PIX_FMTS = ("bgr24", "rgb24", "gray", "yuv420p")
_URL = re.compile(r"^[a-z][a-z0-9+.-]*://", re.I)


def is_url(spec: str) -> bool:
    return bool(_URL.match(spec))


def camera_index(spec: str) -> int | str | None:
    """``0`` -> 0, ``/dev/video2`` -> "/dev/video2", anything else -> None."""
    if re.fullmatch(r"\d{1,3}", spec):
        return int(spec)
    if re.fullmatch(r"/dev/video\d+", spec):
        return spec
    return None


class CameraSource:
    """Frames from a camera device through OpenCV's VideoCapture."""

    def __init__(self, device: int | str, opts: SourceOptions):
        import cv2

        # OpenCV logs its own warnings for a missing device; the CLI says it in one line.
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        self.name = f"camera {device}"
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise StabError(f"{self.name}: cannot open (no such device, or busy)")
        if opts.size:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, opts.size[0])
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, opts.size[1])
        if opts.fps:
            self._cap.set(cv2.CAP_PROP_FPS, opts.fps)
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise StabError(f"{self.name}: opened but delivers no frames")
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0) or (opts.fps or 30.0)
        self._t0 = time.monotonic()
        self._first = Frame(first, 0, 0.0)
        self.on_packet = None
        self.decode_errors = 0
        # Timestamps in microseconds of the host clock: cameras drift from nominal fps.
        self.info = StreamInfo(first.shape[1], first.shape[0], fps, Fraction(1, 1_000_000), None,
                               "camera", "bgr24", name=self.name, live=True)

    def __iter__(self) -> Iterator[Frame]:
        if self._first is not None:
            first, self._first = self._first, None
            yield first
        while True:
            ok, img = self._cap.read()
            if not ok:
                return
            t = time.monotonic() - self._t0
            yield Frame(img if img.ndim == 3 else np.dstack([img] * 3), int(t * 1e6), t)

    def close(self) -> None:
        self._cap.release()


def open_source(spec: str, opts: SourceOptions | None = None):
    """Open ``spec`` as a :class:`Source`.

    ``spec`` is a file path, ``-`` for stdin, a camera (``0``, ``/dev/video0``)
    or an URL FFmpeg opens (rtsp://, udp://, srt://, http://, ...).
    """
    opts = opts or SourceOptions()
    open_kw: dict = {}
    options: dict = {}
    if opts.input_format:
        open_kw["format"] = opts.input_format
    if opts.input_format == "rawvideo":
        if not (opts.size and opts.pix_fmt and opts.fps):
            raise StabError("raw input needs --size WxH, --pix-fmt and --fps")
        options.update(video_size=f"{opts.size[0]}x{opts.size[1]}", pixel_format=opts.pix_fmt,
                       framerate=f"{opts.fps:g}")
    if spec == "-":
        if sys.stdin is None or sys.stdin.isatty():
            raise StabError("-: stdin is a terminal, not a video stream (pipe one in)")
        # Not live by default: a pipe's writer waits for us, so nothing needs dropping
        # (`ffmpeg -i file -f nut - | stabilize -` must keep every frame).
        return AVSource("pipe:0", name="stdin", copy_audio=opts.copy_audio, options=options, **open_kw)
    cam = camera_index(spec)
    if cam is not None and not os.path.exists(spec):
        return CameraSource(cam, opts)
    if is_url(spec) and not spec.startswith("file:"):
        # Network inputs: do not wait forever for a sender that never comes.
        us = str(int(opts.timeout_s * 1e6))
        options.setdefault("timeout", us)
        options.setdefault("rw_timeout", us)
        src = AVSource(spec, copy_audio=opts.copy_audio, options=options, timeout=opts.timeout_s, **open_kw)
        src.info = _with(src.info, live=True)
        return src
    if not os.path.exists(spec):
        raise StabError(f"{spec}: no such file")
    if os.path.isfile(spec) and not os.access(spec, os.R_OK):
        raise StabError(f"{spec}: permission denied")
    return AVSource(spec, copy_audio=opts.copy_audio, options=options or None, **open_kw)


def _with(info: StreamInfo, **changes) -> StreamInfo:
    from dataclasses import replace

    return replace(info, **changes)
