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
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Protocol

import av
import numpy as np

from ..errors import SettingError, StabError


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
    # Video duration the container's header declares (None if unknown): it tells
    # how much of a file that does not count its frames (Matroska, MPEG-TS) was
    # lost when the decoded frames end early.
    duration_s: float | None = None
    #: where the video's timestamps start (s): a header's duration may count from 0 or from here
    start_s: float = 0.0


@dataclass
class Frame:
    image: np.ndarray  # H x W x 3 uint8 BGR, or as SourceOptions.picture asks
    pts: int | None  # in ``StreamInfo.time_base``
    time_s: float | None  # None: the frame has no timestamp
    rotation_deg: int = 0
    #: H x W uint8 picture the motion analysis sees (:func:`luma_of`), whatever ``image`` is;
    #: None where the source has no decoded frame to take it from (then the analysis makes it from ``image``)
    luma: np.ndarray | None = None


#: Decoded formats whose first plane is an 8-bit luma, taken for the analysis as it is.
Y_PLANE_FORMATS = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "yuv440p",
                             "yuvj440p", "yuv411p", "yuv410p", "nv12", "nv21", "nv16", "gray"})


def luma_of(frame: av.VideoFrame) -> np.ndarray:
    """The picture the motion analysis sees: the decoded luma plane itself where there is one (a view).

    Every way of running a file (its YUV planes warped as they are, through
    BGR for an overlay, the first pass of a two-pass mode, the library fed
    those pictures) must analyse the *same* pixels, or switching on a
    diagnostic would change the stabilization. The decoded Y plane is what
    they all have; other formats (RGB, 10-bit) are converted to gray once here.
    """
    if frame.format.name in Y_PLANE_FORMATS:
        plane = frame.planes[0]
        return np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[:frame.height, :frame.width]
    return frame.to_ndarray(format="gray")


class Source(Protocol):
    info: StreamInfo
    on_packet: Callable[[av.Packet], None] | None
    #: packets or frames that could not be decoded (reported at the end)
    decode_errors: int

    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None: ...


def local_path(spec: str) -> str | None:
    """The local file ``spec`` names, or None when it names none (stdin, a camera index, an URL).

    Local paths are paths, whatever they look like: a file called ``pipe:0``
    or ``file:take1.mp4`` is that file (FFmpeg would read stdin, or strip the
    prefix and open another file).
    """
    return spec if spec != "-" and os.path.lexists(spec) else None


#: Smallest picture side stabilized: motion needs two pixels each way to be measured (the phase
#: correlation fallback and the 4:2:0 encoders' chroma both need 2), and --size asks for as much.
MIN_SIDE_PX = 2


def check_picture_size(name: str, width: int, height: int) -> None:
    """Refuse a picture too small to measure motion in (a 1x1 or 1xN video), before the first frame is worked on."""
    if width < MIN_SIDE_PX or height < MIN_SIDE_PX:
        raise StabError(f"{name}: the picture is {width}x{height} pixels, too small to stabilize "
                        f"(at least {MIN_SIDE_PX}x{MIN_SIDE_PX})")


@dataclass(frozen=True)
class SourceOptions:
    """How to open an input that does not describe itself (raw frames, cameras)."""

    input_format: str | None = None  # FFmpeg demuxer name, e.g. "rawvideo", "mpegts"
    size: tuple[int, int] | None = None  # (width, height) for raw input or a camera request
    pix_fmt: str | None = None  # raw input pixel format: bgr24, rgb24, gray, yuv420p
    fps: float | None = None  # raw input rate or a camera request
    copy_audio: bool = True
    stream: int | None = None  # the video stream to read (index as ffprobe lists it); None: FFmpeg's choice
    timeout_s: float = 10.0  # network inputs: give up when nothing arrives for this long
    # Pictures as "bgr24" (H x W x 3), "gray" (H x W: all a motion pass needs) or
    # "yuv420p" (stabcli.picture.YUV420: planes kept, for a YUV encoder).
    picture: str = "bgr24"


RAW_PIX_FMTS = ("bgr24", "rgb24", "gray", "yuv420p")


LIVE_SCHEMES = ("udp", "rtp", "rtsp", "rtsps", "srt", "tcp", "rtmp", "rtmps")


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


def _is_device(spec: str) -> bool:
    """A camera: an index, or a device file (not a regular file, a pipe or an URL)."""
    if camera_index(spec) is not None and not os.path.exists(spec):
        return True
    try:
        import stat

        return spec.startswith("/dev/") and stat.S_ISCHR(os.stat(spec).st_mode)
    except OSError:
        return False


def open_source(spec: str, opts: SourceOptions | None = None):
    """Open ``spec`` as a :class:`Source`.

    ``spec`` is a file path, ``-`` for stdin, a camera (``0``, ``/dev/video0``)
    or an URL FFmpeg opens (rtsp://, udp://, srt://, http://, ...).
    """
    from .avsource import AVSource
    from .camera import CameraSource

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
    # Describing raw input (or asking a camera), they would be silently ignored by a file, a stream or
    # a pipe that says its own size and rate; refused instead, so a run never looks as asked and is not.
    raw_only = [n for n, v in (("--size", opts.size), ("--pix-fmt", opts.pix_fmt), ("--fps", opts.fps)) if v]
    if raw_only and opts.input_format != "rawvideo" and not _is_device(spec):
        raise SettingError(f"{'/'.join(raw_only)}: for raw input (--input-format rawvideo) or a camera; "
                           f"{spec} gives its own (leave {' '.join(raw_only)} out)")
    if spec == "-":
        if sys.stdin is None or not _fd_open(0):
            raise StabError("-: stdin is closed, nothing to read (pipe a video in: ... | stabilize - -o OUT)")
        if sys.stdin.isatty():
            raise StabError("-: stdin is a terminal, not a video stream (pipe one in)")
        # Not live by default: a pipe's writer waits for us, so nothing needs dropping
        # (`ffmpeg -i file -f nut - | stabilize -` must keep every frame).
        return AVSource("pipe:0", name="stdin", copy_audio=opts.copy_audio, picture=opts.picture, options=options,
                        stream=opts.stream, **open_kw)
    cam = camera_index(spec)
    if cam is not None and (not os.path.exists(spec) or _is_device(spec)):  # a file named "0" is a file
        return CameraSource(cam, opts)
    path = local_path(spec)
    if path is not None:
        if not os.path.exists(path):
            raise StabError(f"{spec}: no such file")
        if os.path.isfile(path) and not os.access(path, os.R_OK):
            raise StabError(f"{spec}: permission denied")
        # FFmpeg's file protocol, so that no name is read as another protocol (pipe:0, a colon in it).
        return AVSource("file:" + path, name=spec, path=path, copy_audio=opts.copy_audio, picture=opts.picture,
                        options=options or None, stream=opts.stream, **open_kw)
    if spec.startswith("file:"):
        # FFmpeg's spelling of a local file: given the path itself, the output checks know it is the input.
        raise StabError(f"{spec}: no such file (for a local file give its path itself, without file:)")
    if is_url(spec):
        # Network inputs: do not wait forever for a sender that never comes.
        us = str(int(opts.timeout_s * 1e6))
        options.setdefault("timeout", us)
        options.setdefault("rw_timeout", us)
        src = AVSource(spec, copy_audio=opts.copy_audio, picture=opts.picture, options=options,
                       timeout=opts.timeout_s, stream=opts.stream, **open_kw)
        # Streaming protocols deliver in real time: live. http(s) and ftp are
        # usually a file being downloaded, which must not lose frames for being
        # faster than us (a live HTTP stream can be marked with --live).
        scheme = spec.split(":", 1)[0].lower()
        src.info = _with(src.info, live=scheme in LIVE_SCHEMES)
        return src
    raise StabError(f"{spec}: no such file")


def _fd_open(fd: int) -> bool:
    try:
        os.fstat(fd)
        return True
    except OSError:
        return False


def _with(info: StreamInfo, **changes) -> StreamInfo:
    from dataclasses import replace

    return replace(info, **changes)
