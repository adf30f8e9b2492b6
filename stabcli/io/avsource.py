"""Files, URLs and stdin through PyAV: open a container, pick its video stream, decode it frame by frame.

What a damaged or unusual container needs (MP4 without an index, a display
rotation, a stream that is really a still image, audio to copy) is handled
here, so that :class:`AVSource` yields plain :class:`~stabcli.io.sources.Frame` objects.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from fractions import Fraction

import av
import numpy as np

from ..errors import SettingError, StabError
from ..picture import YUV420
from .sources import Frame, StreamInfo, check_picture_size, luma_of


def _open_container(spec, name=None, path=None, **kw):
    """Open ``spec`` for reading; errors name the input as ``name`` (default: ``spec``).

    ``path`` is the local file behind ``spec`` when there is one (for the MP4 check).
    """
    name = name or spec
    path = path if path is not None else spec
    # metadata_errors="replace": a damaged or foreign-encoded tag (title, handler
    # name) must not stop a video from opening; PyAV raises UnicodeDecodeError otherwise.
    from .fflog import listening

    said = [""]
    try:
        with listening() as said:
            return av.open(spec, mode="r", metadata_errors="replace", **kw)
    except FileNotFoundError:
        raise StabError(f"{name}: no such file") from None
    except IsADirectoryError:
        raise StabError(f"{name}: is a directory, not a video") from None
    except PermissionError:
        raise StabError(f"{name}: permission denied") from None
    except av.error.ExitError:
        # PyAV's own timeout interrupted FFmpeg: nothing came at all.
        raise StabError(f"{name}: nothing received for {kw.get('timeout') or 10:g} s (is the sender running, "
                        f"and sending to this address and port?)") from None
    except av.error.FFmpegError as e:
        if _mp4_without_index(path):
            raise StabError(f"{name}: MP4 index (moov box) not found: the recording was cut off before it "
                            f"was finished, or the file is damaged; its frames cannot be located") from None
        # FFmpeg's log has the reason its error code does not (a y4m picture size it refuses is "EBUSY").
        raise StabError(f"{name}: cannot open as video ({said[0] or _ff_reason(e)})") from None
    except (UnicodeError, ValueError) as e:
        raise StabError(f"{name}: cannot open as video (damaged header: {e})") from None


def _mp4_without_index(spec) -> bool:
    """True for an MP4/MOV file whose top-level boxes end before any ``moov`` box.

    That is what a camera or encoder leaves when it stops before finalising
    (power cut, full card, killed process): the frames are there, but the
    table that says where each one starts is not, so FFmpeg cannot open it.
    """
    if not isinstance(spec, (str, os.PathLike)) or not os.path.isfile(spec):
        return False
    size, seen, pos = os.path.getsize(spec), [], 0
    with open(spec, "rb") as f:
        while pos + 8 <= size and len(seen) < 64:
            f.seek(pos)
            head = f.read(16)
            box_len, kind = int.from_bytes(head[:4], "big"), head[4:8]
            if box_len == 1 and len(head) == 16:  # 64-bit size follows the type
                box_len = int.from_bytes(head[8:16], "big")
            seen.append(kind)
            if box_len < 8:
                break
            pos += box_len
    return bool(seen) and seen[0] == b"ftyp" and b"moov" not in seen


def _ff_reason(e: Exception) -> str:
    msg = getattr(e, "strerror", None) or str(e)
    return msg.split(":")[0].strip() if msg else type(e).__name__


#: Demuxers that read pictures, not videos: one file is one frame (image2), or
#: a stream of pictures (jpeg_pipe, png_pipe, ...); GIF, APNG and WebP may be
#: animated. Such an input with a single frame is a still image.
_IMAGE_FORMATS = ("image2", "gif", "apng", "webp")


def _is_image_format(name: str) -> bool:
    return any(n in _IMAGE_FORMATS or n.endswith("_pipe") for n in name.split(","))


def _copyable(stream) -> bool:
    """An audio stream whose parameters are known (a damaged file can leave them blank).

    A muxer refuses to write a header for an audio stream without a sample
    rate or channel count, which would fail the whole output for a sound
    track that is lost anyway.
    """
    cc = stream.codec_context
    return cc is not None and bool(cc.sample_rate) and bool(cc.channels)


def _declared_duration_s(c, v) -> float | None:
    """Duration the header declares for video stream ``v`` of container ``c``, in seconds."""
    if v.duration and v.time_base:
        return float(v.duration * v.time_base)
    tag = (v.metadata or {}).get("DURATION")  # Matroska writes it per stream
    if tag:
        try:
            h, m, sec = tag.split(":")
            return int(h) * 3600 + int(m) * 60 + float(sec)
        except ValueError:
            pass
    return c.duration / 1e6 if c.duration else None


def _stream_score(v) -> int:
    """How much FFmpeg wants video stream ``v`` when none is named (its ``-map`` default).

    The largest picture wins, a stream marked default gets a bonus, and cover
    art or a thumbnail (an attached picture) comes last, as in ffmpeg's own
    automatic stream selection; ties go to the lowest index.
    """
    from av.stream import Disposition

    disp = v.disposition or Disposition(0)
    if disp & Disposition.attached_pic:
        return 1
    cc = v.codec_context
    area = (cc.width * cc.height) if cc is not None else 0
    return area + 5_000_000 * bool(disp & Disposition.default)


def describe_stream(v) -> str:
    cc = v.codec_context
    return f"#{v.index} ({cc.width}x{cc.height} {cc.name})" if cc is not None else f"#{v.index}"


def pick_video_stream(container, wanted: int | None = None, name: str = "input"):
    """The video stream to stabilize: ``wanted`` (an index as ffprobe lists it) or FFmpeg's pick.

    Returns ``(stream, note)``; ``note`` says which stream was taken when the
    input has several (None otherwise).
    """
    videos = list(container.streams.video)
    if wanted is not None:
        match = [v for v in videos if v.index == wanted]
        if not match:
            have = ", ".join(describe_stream(v) for v in videos) or "none"
            raise SettingError(f"--stream {wanted}: {name} has no such video stream (video streams: {have})")
        return match[0], None
    best = max(videos, key=lambda v: (_stream_score(v), -v.index))
    if len(videos) == 1:
        return best, None
    others = ", ".join(describe_stream(v) for v in videos if v is not best)
    return best, (f"{name}: {len(videos)} video streams; stabilized stream {describe_stream(best)}, the one FFmpeg "
                  f"picks (largest picture), not {others}; --stream N takes another")


class AVSource:
    """Frames decoded by PyAV from a file, URL or file-like object."""

    def __init__(self, spec, name: str | None = None, copy_audio: bool = True, picture: str = "bgr24",
                 path: str | None = None, stream: int | None = None, **open_kw):
        """``path``: the local file ``spec`` opens, when it is one (``spec`` is then FFmpeg's spelling of it);
        ``stream``: the video stream to take (its index as ffprobe lists it), else FFmpeg's pick."""
        self.name = name or str(spec)
        self._wanted = stream
        #: what the user should know about the choices made reading this input, one sentence each
        self.notes: list[str] = []
        #: "bgr24" (H x W x 3), "gray" (H x W, the luma) or "yuv420p" (a YUV420, planes kept);
        #: may be changed after opening, before the first frame is taken.
        self.picture = picture
        if path is None and isinstance(spec, (str, os.PathLike)) and not str(spec).startswith(("-", "pipe:")) \
                and "://" not in str(spec):
            path = os.fspath(spec)
        if path is not None:
            if os.path.isdir(path):
                raise StabError(f"{self.name}: is a directory, not a video")
            # A FIFO, /dev/stdin or <(...) has no size to go by: only a regular file is "empty".
            if os.path.isfile(path) and os.path.getsize(path) == 0:
                raise StabError(f"{self.name}: empty file (0 bytes)")
        self._copy_audio = copy_audio
        self._timeout_s = open_kw.get("timeout")
        #: why the input stopped before its end, when a read failed (a stalled or lost network source)
        self.read_error: str | None = None
        #: end (s, from the video's start) of the latest audio packet: a file whose audio
        #: outlasts its video was read to its end even though the video stops earlier
        self.read_until_s = float("nan")
        #: seconds spent in the read that timed out (waiting is not work: fps leaves it out)
        self.idle_s = 0.0
        self._c = _open_container(spec, self.name, path, **open_kw)
        try:
            self._v = self._video_stream()
            self._open_stream()
        except BaseException:
            self._c.close()
            raise

    def _video_stream(self):
        """The first video stream, or a StabError that says what the file holds instead."""
        if not self._c.streams.video:
            kinds = sorted({s.type for s in self._c.streams})
            if not kinds:
                raise StabError(f"{self.name}: no streams found (damaged, or not a video)")
            raise StabError(f"{self.name}: no video stream (found: {', '.join(kinds)})")
        v, note = pick_video_stream(self._c, self._wanted, self.name)
        if note:
            self.notes.append(note)
        if v.codec_context is None:
            raise StabError(f"{self.name}: video codec unknown to this FFmpeg (damaged header, or an "
                            f"unsupported codec)")
        return v

    def _open_stream(self) -> None:
        # Slice threads, not frame threads: frame threading keeps one frame per
        # thread in flight (latency a live feed does not want) and, when a packet
        # is damaged, drops the frames in flight with it (a truncated file lost
        # two more frames than a plain decode gets). Decoding runs on the reader
        # thread, beside the stabilizer, which costs more per frame anyway.
        self._v.thread_type = "SLICE"
        cc = self._v.codec_context
        if not cc.width or not cc.height:
            raise StabError(f"{self.name}: video stream has no picture size (not a video?)")
        rate = self._v.average_rate or self._v.guessed_rate or self._v.base_rate
        fps = float(rate) if rate else 0.0
        if not (0 < fps < 1000):
            fps = 30.0
        tb = self._v.time_base or (Fraction(1, round(fps)) if fps else Fraction(1, 30))
        self._copy = tuple(s for s in self._c.streams.audio if _copyable(s)) if self._copy_audio else ()
        self._frames: Iterator[Frame] | None = None
        self.on_packet = None
        #: called with a video packet's decode time (s from the stream's start) just before it is decoded:
        #: a reader pacing a file at its own rate waits there, so a frame is decoded when a live
        #: feed would have sent it, not early (on top of the work on the frame before it)
        self.before_decode: Callable[[float], None] | None = None
        self.decode_errors = 0
        self.resized_frames = 0  # frames whose size changed mid-stream, scaled to the first's
        self.packets_read = 0
        self._size: tuple[int, int] | None = None
        # Read the first frame now: it tells the rotation and the size, and a file
        # that opens but has no decodable picture fails here, before any output.
        self._frames = self._decode()
        first = next(self._frames, None)
        if first is None:
            raise StabError(f"{self.name}: no decodable video frame")
        check_picture_size(self.name, first.image.shape[1], first.image.shape[0])
        # (frame, the decoded picture it came from, its picture format)
        self._head = [(first, self._last_raw, self.picture)]
        #: the pictures use the full 0-255 range (JPEG), not video range
        self.full_range = (str(cc.pix_fmt).startswith("yuvj")
                           or int(getattr(self._last_raw, "color_range", 0) or 0) == 2)
        fmt = self._c.format.name
        if _is_image_format(fmt):
            second = next(self._frames, None)
            if second is None:
                raise StabError(f"{self.name}: is a still image ({cc.name}), not a video")
            self._head.append((second, self._last_raw, self.picture))
        self.info = StreamInfo(
            width=first.image.shape[1], height=first.image.shape[0], fps=fps, time_base=tb,
            frame_count=self._v.frames or None, codec=cc.name, pix_fmt=str(cc.pix_fmt),
            rotation_deg=first.rotation_deg, copy_streams=self._copy, name=self.name,
            duration_s=_declared_duration_s(self._c, self._v),
            start_s=float(self._v.start_time * self._v.time_base) if self._v.start_time and self._v.time_base else 0.0,
        )

    def _read_error(self, e: Exception) -> str:
        if isinstance(e, av.error.ExitError):
            self.idle_s = float(self._timeout_s or 0.0)
            return f"no data for {self._timeout_s or 10:g} s: the source stalled"
        return f"read failed: {_ff_reason(e)}"

    def _decode(self) -> Iterator[Frame]:
        # Every audio stream is demuxed (not only those copied) to know where the file ends.
        streams = (self._v, *self._c.streams.audio)
        copied = {s.index for s in self._copy}
        start = self._v.start_time or 0
        start_s = float(start * self._v.time_base) if self._v.time_base else 0.0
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
            except av.error.FFmpegError as e:
                # A damaged container, or a source that stopped sending: keep what decoded so far.
                if isinstance(e, av.error.InvalidDataError):
                    self.decode_errors += 1
                else:
                    self.read_error = self._read_error(e)
                break
            if packet.stream.index != self._v.index and packet.pts is not None and packet.stream.time_base:
                end = float((packet.pts + (packet.duration or 0)) * packet.stream.time_base) - start_s
                if not end <= self.read_until_s:
                    self.read_until_s = end
            if packet.stream.index != self._v.index:
                if packet.dts is None or packet.stream.index not in copied:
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
            if self.before_decode is not None and packet.dts is not None:
                # Decode time, not presentation time: one packet a frame period, as a feed
                # sends them, whatever order B-frames are stored in (pts would bunch them).
                self.before_decode(float((packet.dts - start) * tb))
            try:
                frames = packet.decode()
            except av.error.FFmpegError:
                self.decode_errors += 1
                continue
            yield from self._convert(frames, start, tb)
        try:
            yield from self._convert(self._v.decode(None), start, tb)
        except av.error.EOFError:
            pass  # the demuxer's own empty packet already flushed the decoder
        except av.error.FFmpegError:
            self.decode_errors += 1

    def _convert(self, frames, start: int, tb: Fraction) -> Iterator[Frame]:
        for f in frames:
            try:
                fr = self._to_frame(f, start, tb)
            except (av.error.FFmpegError, ValueError):
                self.decode_errors += 1  # a picture swscale cannot convert (damaged parameters)
                continue
            yield fr

    def _to_frame(self, f: av.VideoFrame, start: int, tb: Fraction) -> Frame:
        self._last_raw = f
        if self.picture == "yuv420p":
            if self._size is not None and (f.width, f.height) != self._size:
                self.resized_frames += 1
                f = f.reformat(width=self._size[0], height=self._size[1])
            elif self._size is None:
                self._size = (f.width, f.height)
            luma = luma_of(f)
            img = YUV420.from_av(f)  # views of the decoded planes: no copy
        elif self.picture == "gray":
            img = luma = self._keep_size(luma_of(f))
        else:
            img = self._keep_size(f.to_ndarray(format=self.picture))
            luma = self._keep_size(luma_of(f), count=False)
        pts = f.pts
        t = float((pts - start) * tb) if pts is not None else None
        return Frame(img, pts, t, int(getattr(f, "rotation", 0) or 0), luma)

    def _keep_size(self, img: np.ndarray, count: bool = True) -> np.ndarray:
        """Scale a picture whose size changed mid-stream back to the first one's.

        The output has one picture size, and the stabilizer tracks features
        between frames of one size; a stream that changes size (spliced
        recordings, a damaged parameter set) keeps going, and is reported.
        """
        h, w = img.shape[:2]
        if self._size is None:
            self._size = (w, h)
        elif (w, h) != self._size:
            import cv2

            self.resized_frames += count
            img = cv2.resize(img, self._size, interpolation=cv2.INTER_AREA)
        return img

    def __iter__(self) -> Iterator[Frame]:
        while self._head:
            fr, raw, picture = self._head.pop(0)
            if picture != self.picture:  # the caller chose another picture format after opening
                fr = self._to_frame(raw, self._v.start_time or 0, self._v.time_base or Fraction(1, 30))
            yield fr
        yield from self._frames

    def close(self) -> None:
        self._c.close()
