"""Video sinks: encode stabilized frames with PyAV, copying audio through.

A sink receives BGR frames with their source timestamps, so variable frame
rate and audio sync survive; packets of copied streams arrive through
:meth:`FileSink.copy_packet` as the source demuxes them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Protocol

import av
import numpy as np

from ..errors import StabError
from .sources import StreamInfo

#: Containers picked by output file extension.
CONTAINERS = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".mkv": "matroska", ".webm": "webm",
              ".avi": "avi", ".ts": "mpegts", ".nut": "nut", ".y4m": "yuv4mpegpipe"}


@dataclass(frozen=True)
class SinkOptions:
    codec: str = "libx264"
    # CRF 20 / veryfast: visually clean at a fraction of x264 "medium"'s time;
    # 1080p encodes in real time on two cores (benchmarks/speed.py).
    crf: int | None = 20
    preset: str | None = "veryfast"
    pix_fmt: str = "yuv420p"
    copy_audio: bool = True
    extra: dict = field(default_factory=dict)  # further encoder options


class Sink(Protocol):
    def write(self, image: np.ndarray, pts: int | None) -> None: ...

    def copy_packet(self, packet: av.Packet) -> None: ...

    def close(self) -> None: ...


def check_codec(name: str) -> None:
    """Raise StabError unless ``name`` is an encoder this FFmpeg build has."""
    try:
        av.codec.Codec(name, "w")
    except Exception:
        raise StabError(f"unknown or unavailable video encoder {name!r} (try libx264, mpeg4, ffv1)") from None


def even_size(width: int, height: int, pix_fmt: str) -> tuple[int, int]:
    """Largest size <= (width, height) the pixel format can hold (4:2:0 needs even sides)."""
    if pix_fmt in ("yuv420p", "yuvj420p", "nv12", "yuv422p", "yuv420p10le"):
        return width - width % 2, height - height % 2
    return width, height


class FileSink:
    """Encode to a container file (or anything PyAV opens for writing)."""

    def __init__(self, target, info: StreamInfo, opts: SinkOptions, fmt: str | None = None):
        self.opts = opts
        self.dropped_streams: list[str] = []
        check_codec(opts.codec)
        try:
            self._c = av.open(target, mode="w", format=fmt)
        except av.error.FFmpegError as e:
            raise StabError(f"{target}: cannot create output ({e.strerror or e})") from None
        except OSError as e:
            raise StabError(f"{target}: cannot create output ({e.strerror or e})") from None
        rate = Fraction(info.fps).limit_denominator(1001) if info.fps else Fraction(30)
        try:
            self._v = self._c.add_stream(opts.codec, rate=rate)
        except Exception as e:
            self._c.close()
            raise StabError(f"encoder {opts.codec!r} cannot write to this container ({e})") from None
        self.size = even_size(info.width, info.height, opts.pix_fmt)
        self._v.width, self._v.height = self.size
        self._v.pix_fmt = opts.pix_fmt
        # Timestamps pass through at the input's own precision, so variable frame
        # rate stays in sync with audio. A coarse time base (MKV's 1 ms) is moved
        # to 1/90000 (exact for 1 ms): the MP4 muxer would rescale a coarse one
        # after the header, which breaks the encoder's flushed timestamps.
        self._in_tb = info.time_base
        self._tb = info.time_base if info.time_base.denominator >= 10000 else Fraction(1, 90000)
        self._v.time_base = self._tb
        self._v.codec_context.time_base = self._tb
        options = dict(opts.extra)
        if opts.crf is not None and opts.codec in ("libx264", "libx265", "libvpx-vp9", "libaom-av1", "libsvtav1"):
            options["crf"] = str(opts.crf)
        if opts.preset and opts.codec in ("libx264", "libx265"):
            options["preset"] = opts.preset
        self._v.options = options
        self._v.thread_type = "AUTO"
        if info.rotation_deg:
            self._v.set_display_rotation(info.rotation_deg)
        self._copy = {}
        if opts.copy_audio:
            for s in info.copy_streams:
                try:
                    self._copy[s.index] = self._c.add_stream_from_template(s)
                except Exception:
                    # The container cannot hold this codec (PCM in MP4, ...): left out, said once.
                    self.dropped_streams.append(f"{s.type} {s.codec_context.name}")
        self._last_pts: int | None = None
        self._rate = rate
        self._n = 0
        self.frames_written = 0
        self._closed = False

    def write(self, image: np.ndarray, pts: int | None) -> None:
        w, h = self.size
        if image.shape[1] != w or image.shape[0] != h:
            image = image[:h, :w]
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="bgr24")
        if pts is None:
            pts = round(self._n / (self._rate * self._tb)) if self._rate else self._n
        elif self._tb != self._in_tb:
            pts = round(pts * self._in_tb / self._tb)
        # Timestamps must rise: a repeated or backward pts (broken input) becomes +1.
        if self._last_pts is not None and pts <= self._last_pts:
            pts = self._last_pts + 1
        frame.pts, frame.time_base = pts, self._v.time_base
        self._last_pts = pts
        self._n += 1
        for packet in self._v.encode(frame):
            self._c.mux(packet)
        self.frames_written += 1

    def copy_packet(self, packet: av.Packet) -> None:
        out = self._copy.get(packet.stream.index)
        if out is None or self._closed:
            return
        packet.stream = out
        try:
            self._c.mux(packet)
        except av.error.FFmpegError:
            pass  # a damaged audio packet is not worth the video

    def close(self) -> None:
        """Flush the encoder and write the container's index: the file is then playable."""
        if self._closed:
            return
        self._closed = True
        try:
            for packet in self._v.encode(None):
                self._c.mux(packet)
        finally:
            self._c.close()


def partial_path(target: str) -> str:
    """Where a file output is written until it is complete (same folder, same extension)."""
    d, name = os.path.split(os.path.abspath(target))
    stem, ext = os.path.splitext(name)
    return os.path.join(d, f".{stem}.partial{ext}")
