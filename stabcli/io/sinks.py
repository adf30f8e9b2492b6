"""Video sinks: encode stabilized frames with PyAV to a file, stdout or a network URL.

A sink receives BGR frames with their source timestamps, so variable frame
rate and audio sync survive; packets of copied streams arrive through
:meth:`AVSink.copy_packet` as the source demuxes them.
"""

from __future__ import annotations

import errno
import os
import time
from dataclasses import dataclass, field
from typing import Protocol

import av
import numpy as np

from ..errors import StabError
from ..picture import YUV420
from .encoding import (  # noqa: F401 (resolve_codec, the tick sets: used from here)
    FRAME_RATE_CODECS, FRAME_TICK_MUXERS, RAW_FORMATS, SHORT_TICK_CODECS, check_frame_rate, codec_time_base,
    output_rate, plan_output, resolve_codec,
)
from .sources import StreamInfo
from .target import is_fifo, open_fifo_writer

#: errno of a failed write that is the disk's doing, not the codec's (said by the run as they are)
_DISK_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EIO, errno.EROFS, errno.EACCES, errno.EPIPE, errno.ECONNRESET,
                getattr(errno, "EDQUOT", -1)}
#: --format names -> FFmpeg muxers, for stdout and URLs (files go by extension).
FORMATS = {"nut": "nut", "y4m": "yuv4mpegpipe", "mpegts": "mpegts", "matroska": "matroska",
           "rawvideo": "rawvideo", "mp4": "mp4", "flv": "flv", "rtp": "rtp", "rtsp": "rtsp"}
#: What ``-o -`` writes when no --format is given: NUT is self-describing (size,
#: rate, timestamps), carries the copied audio, and ffplay/ffmpeg read it from
#: a pipe; raw pictures inside cost no encoding time and lose nothing.
STDOUT_FORMAT = "nut"
#: A jump between two frames' timestamps beyond this is damage or a discontinuity,
#: not variable frame rate: phones and webcams vary their period by milliseconds,
#: a stalled camera by a second or two.
MAX_PTS_JUMP_S = 10.0


@dataclass(frozen=True)
class SinkOptions:
    codec: str | None = "libx264"  # None: rawvideo for raw/stdout formats, libx264 otherwise
    # CRF 20 / veryfast: visually clean at a fraction of x264 "medium"'s time;
    # 1080p encodes in real time on two cores (benchmarks/speed.py).
    crf: int | None = 20
    preset: str | None = "veryfast"
    pix_fmt: str | None = None  # None: yuv420p, or bgr24 for --format rawvideo
    copy_audio: bool = True
    format: str | None = None  # muxer (FORMATS value); None: from the file extension
    # Live: x264 zerolatency tuning (no B-frames, no look-ahead), a 1 s GOP, and
    # every packet flushed to the output as soon as it is muxed.
    live: bool = False
    extra: dict = field(default_factory=dict)  # further encoder options
    # x264 preset of a live run: "auto" picks the best-compressing one whose measured cost fits
    # the machine (live_preset()); a name is used as given (--preset on the command line).
    live_preset: str | None = "auto"


#: CPU time x264 (zerolatency, crf 20) spends per pixel, ns, by preset, measured on this
#: project's 2-core machine at 640x360, 1280x720 and 1920x1080 (the larger figure of the
#: sizes above 640x360; see the note on issue 14). Faster presets cost bitrate: +38 % superfast
#: at 720p, +61 % ultrafast at 1080p in benchmarks/latency.py's live runs.
X264_NS_PER_PIXEL = {"veryfast": 19.0, "superfast": 14.0, "ultrafast": 7.5}
#: Share of the machine's CPU a live encoder may take: decoding, the stabilization and the
#: frame hand-overs need the rest, with head room so a slow frame does not start a queue.
LIVE_ENCODER_SHARE = 0.25


def live_preset(width: int, height: int, fps: float, cores: int | None = None) -> str:
    """The x264 preset of a live run: the best-compressing one whose cost fits :data:`LIVE_ENCODER_SHARE`.

    >>> live_preset(1920, 1080, 30, cores=2), live_preset(640, 360, 60, cores=2)
    ('ultrafast', 'veryfast')
    """
    if cores is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cores = os.cpu_count() or 1
    pixel_rate = width * height * (fps or 30.0)
    for preset, ns in X264_NS_PER_PIXEL.items():  # slowest (smallest files) first
        if ns * pixel_rate / (cores * 1e9) <= LIVE_ENCODER_SHARE:
            return preset
    return "ultrafast"


class Sink(Protocol):
    def write(self, image: np.ndarray, pts: int | None) -> int | None:
        """Encode one frame; the number of frames whose bytes went out (None: this one, at once)."""

    def copy_packet(self, packet: av.Packet) -> None: ...

    def close(self) -> None: ...


def check_codec(name: str) -> None:
    """Raise StabError unless ``name`` is an encoder this FFmpeg build has."""
    try:
        codec = av.codec.Codec(name, "w")
    except Exception:
        raise StabError(f"unknown or unavailable video encoder {name!r} (try libx264, mpeg4, ffv1)") from None
    if codec.type != "video":
        raise StabError(f"{name!r} encodes {codec.type}, not video (try libx264, mpeg4, ffv1)")


def even_size(width: int, height: int, pix_fmt: str) -> tuple[int, int]:
    """Largest size <= (width, height) the pixel format can hold (4:2:0 needs even sides)."""
    if pix_fmt in ("yuv420p", "yuvj420p", "nv12", "yuv422p", "yuv420p10le"):
        return width - width % 2, height - height % 2
    return width, height


class AVSink:
    """Encode to a container: a file, ``pipe:1`` (stdout) or a network URL."""

    def __init__(self, target, info: StreamInfo, opts: SinkOptions):
        self.opts = opts
        #: a Python file object given as ``target`` (stdout, a FIFO, a device): closed with the sink
        self._file = None if isinstance(target, str) else target
        self.dropped_streams: list[str] = []
        plan = plan_output(target, opts)
        codec, pix_fmt = plan.codec, plan.pix_fmt
        # Known only once the input is open (stabilize checks it before any pass; this is for library
        # use): refused (exit 2) before the file is created, not at the first frame.
        check_frame_rate(codec, pix_fmt, info.fps)
        try:
            self._c = av.open(target, mode="w", format=plan.muxer, options=dict(plan.container_options) or None)
        except av.error.FFmpegError as e:
            raise StabError(f"{target}: cannot create output ({e.strerror or e})") from None
        except OSError as e:
            raise StabError(f"{target}: cannot create output ({e.strerror or e})") from None
        rate = output_rate(info.fps)
        try:
            self._v = self._c.add_stream(codec, rate=rate)
        except Exception as e:
            self._c.close()
            raise StabError(f"encoder {codec!r} cannot write to this container ({e})") from None
        self.size = even_size(info.width, info.height, pix_fmt)
        self._v.width, self._v.height = self.size
        self._v.pix_fmt = pix_fmt
        self._in_tb = info.time_base
        self._tb = codec_time_base(codec, self._c.format.name, info.time_base, rate)
        self._v.time_base = self._tb
        self._v.codec_context.time_base = self._tb
        options = dict(plan.options)
        if opts.live and codec == "libx264":
            options.update(tune="zerolatency", bf="0", g=str(max(1, round(info.fps or 30))))
        options.update(opts.extra)
        if "x265-params" in plan.options:  # the plan's holds the user's, and x265's log level
            options["x265-params"] = plan.options["x265-params"]
        self._v.options = options
        if plan.qscale is not None:  # no crf: a fixed quantiser (FFmpeg's -q:v)
            self._v.codec_context.qscale = True
            self._v.codec_context.global_quality = plan.qscale
        # Live: slice threads, as x264's zerolatency tuning means them. PyAV's AUTO asks FFmpeg
        # for frame threads, and x264 then holds threads - 1 frames (2 on two cores: 67 ms at
        # 30 fps) before the first comes out, a delay the operator sees and no queue shows.
        self._v.thread_type = "SLICE" if opts.live else "AUTO"
        if info.rotation_deg:
            self._v.set_display_rotation(info.rotation_deg)
        self._copy = {}
        self._audio_enc = {}  # input stream index -> AudioEncoder, for audio the container cannot copy
        #: sentences about the output the user should read once (audio encoded instead of copied)
        self.notes: list[str] = []
        if opts.copy_audio and plan.muxer in RAW_FORMATS:
            # A raw picture stream has nowhere to put audio (rawvideo would interleave it).
            self.dropped_streams += [f"{s.type} {s.codec_context.name}" for s in info.copy_streams]
        elif opts.copy_audio and info.copy_streams:
            self._add_audio(info.copy_streams)
        self._codec = codec
        self._header_done = False
        self._last_pts: int | None = None
        self._pts_offset = 0  # added to input pts since the last discontinuity (see _rising)
        self.timestamps_repaired = 0
        self._rate = rate
        self.bytes_written_at = 0.0
        self._n = 0
        self.frames_written = 0
        self._closed = False

    def _add_audio(self, streams) -> None:
        """Copy each audio stream the container plays well, encode the others (see stabcli.io.audio)."""
        from .audio import AudioEncoder, container_label, plan_audio

        fmt = self._c.format.name.split(",")[0]
        for plan in plan_audio(fmt, container_label(fmt), streams):
            s = plan.stream
            try:
                if plan.action == "copy":
                    self._copy[s.index] = self._c.add_stream_from_template(s)
                elif plan.action == "encode":
                    self._audio_enc[s.index] = AudioEncoder(self._c, s, plan.encoder)
            except Exception:
                plan = type(plan)(s, "drop", note=f"audio {s.codec_context.name} left out (cannot be stored in "
                                                  f"{container_label(fmt)})")
            if plan.action == "drop":
                self.dropped_streams.append(f"{s.type} {s.codec_context.name}")
            elif plan.note:
                self.notes.append(plan.note)

    def write(self, image: np.ndarray, pts: int | None) -> int:
        """Encode and mux one frame; returns how many video packets (frames) came out of the encoder."""
        w, h = self.size
        if isinstance(image, YUV420):
            # Planes straight to a 4:2:0 encoder: no colour conversion, and no copy when the
            # warp wrote into a frame of its own (the sizes are even).
            frame = image.to_av()
            frame.pict_type = av.video.frame.PictureType.NONE  # a passed-through decoded frame keeps its I/P mark
        else:
            if image.shape[1] != w or image.shape[0] != h:
                image = image[:h, :w]
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="bgr24")
        if pts is None:
            pts = round(self._n / (self._rate * self._tb)) if self._rate else self._n
        elif self._tb != self._in_tb:
            pts = round(pts * self._in_tb / self._tb)
        pts = self._rising(pts)
        # The codec's time base, not the stream's: a muxer may change the stream's when
        # it writes its header (MPEG-TS and NUT move it to 1/90000), and mux() rescales.
        frame.pts, frame.time_base = pts, self._tb
        self._last_pts = pts
        self._n += 1
        out = self._encode(frame)
        self.frames_written += 1
        self.bytes_written_at = time.perf_counter()
        return out

    def _encode(self, frame) -> int:
        """Encode ``frame`` (None: flush) and mux what comes out.

        The encoder opens on the first frame and the muxer writes its header
        with the first packet; until then a codec, pixel format or container
        that do not go together fail with a bare EINVAL. FFmpeg's log says
        why, so it is listened to until the header is out, and said instead.
        """
        n = 0
        if self._header_done:
            for packet in self._v.encode(frame):
                self._c.mux(packet)
                n += 1
            return n
        from .fflog import listening

        try:
            with listening() as said:
                for packet in self._v.encode(frame):
                    self._c.mux(packet)
                    self._header_done = True
                    n += 1
        except av.error.FFmpegError as e:
            if said[0] and getattr(e, "errno", None) not in _DISK_ERRNOS:
                raise StabError(f"encoder {self._codec!r} cannot write {self._c.format.name.split(',')[0]} "
                                f"output: {said[0]} (choose another --codec or output container)") from None
            raise
        return n

    def _rising(self, pts: int) -> int:
        """``pts`` made safe to mux: rising, and without jumps a damaged input makes.

        A repeated or slightly backward pts (broken input) becomes the previous
        +1 tick. A jump of more than :data:`MAX_PTS_JUMP_S` either way is a
        damaged timestamp or a discontinuity (spliced recordings, a TS clock
        reset): the frame goes one frame period after the previous one, and the
        frames after it keep their own spacing from there. Left alone, one
        garbled pts hours ahead would drag every later frame after it, and the
        MP4 muxer refuses such gaps outright.
        """
        pts += self._pts_offset
        last = self._last_pts
        if last is not None:
            max_jump = round(MAX_PTS_JUMP_S / self._tb)
            if pts > last + max_jump or pts < last - max_jump:
                step = max(1, round(1 / (self._rate * self._tb))) if self._rate else 1
                self._pts_offset += last + step - pts
                pts = last + step
                self.timestamps_repaired += 1
            elif pts <= last:
                pts = last + 1
        return pts

    def copy_packet(self, packet: av.Packet) -> None:
        if self._closed:
            return
        enc = self._audio_enc.get(packet.stream.index)
        if enc is not None:
            enc.feed(packet)
            return
        out = self._copy.get(packet.stream.index)
        if out is None:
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
            self._encode(None)
            for enc in self._audio_enc.values():
                enc.flush()
        finally:
            try:
                self._c.close()
            finally:
                if self._file is not None:
                    self._file.close()


def _stream_file(where, open_timeout_s: float | None = None):
    """A pipe, FIFO or device opened by Python, for FFmpeg to write through.

    FFmpeg's own file protocol writes the container header with the GIL held
    (PyAV calls ``avformat_write_header`` without releasing it), so a reader
    that has stopped reading froze the whole process: no signal handler, no
    stall timeout could run. Python's writes release the GIL in the system
    call, so a blocked write blocks only the writer thread. Opening a FIFO
    waits for its reader in the same interruptible way, ``open_timeout_s`` at most.
    """
    if isinstance(where, int):
        return open(where, "wb", buffering=0, closefd=False)
    if is_fifo(where):  # None: waits for ever, but in steps a signal can end (a plain open cannot be)
        return open(open_fifo_writer(where, open_timeout_s or None), "wb", buffering=0)
    return open(where, "wb", buffering=0)


#: A file is one target among others; the name reads better where it is one.
FileSink = AVSink


def open_sink(target: str, info: StreamInfo, opts: SinkOptions, open_timeout_s: float | None = None,
              fd: int | None = None) -> AVSink:
    """``-`` writes to stdout (NUT by default), an URL streams, anything else is a file.

    ``open_timeout_s``: how long a FIFO may wait for its reader (None: for ever); ``fd``: the
    FIFO ``target`` already opened for writing (:func:`stabcli.io.target.open_fifos`), the sink's to close."""
    from dataclasses import replace

    from .sources import is_url
    from .target import written_in_place

    if target == "-":
        return AVSink(_stream_file(1), info, replace(opts, format=opts.format or STDOUT_FORMAT))
    if is_url(target):
        fmt = opts.format or ("mpegts" if target.startswith(("udp:", "srt:", "tcp:")) else None)
        return AVSink(target, info, replace(opts, format=fmt))
    if written_in_place(target):  # /dev/null, /dev/stdout, a FIFO: no extension to go by, a stream like stdout
        stream = open(fd, "wb", buffering=0) if fd is not None else _stream_file(target, open_timeout_s)
        return AVSink(stream, info, replace(opts, format=opts.format or STDOUT_FORMAT))
    return AVSink(target, info, opts)
