"""Audio in the output: copied where the container plays it well, else encoded, else left out.

The video is always re-encoded, the audio is copied packet for packet when
it can be: no generation loss, no cost. Some pairs a muxer accepts play
badly or not at all (Vorbis or PCM in MP4: most players stay silent), and
some it refuses when writing its header (Opus or FLAC in MOV), which would
fail the whole run. Such a stream is encoded to the container's usual codec
(AAC; Opus for WebM) instead, and said once; only when that cannot be done
either is it left out.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import av

_PCM_MOV = {f"pcm_{k}" for k in ("s16le", "s16be", "s24le", "s24be", "s32le", "s32be", "f32le", "f32be",
                                   "f64le", "f64be", "u8", "alaw", "mulaw")}

#: Audio codecs copied as they are into containers whose players are choosy; a
#: codec not listed is encoded. Containers not listed (Matroska, NUT, MPEG-TS,
#: AVI...) take what their muxer accepts.
PLAYS_WELL = {
    "mp4": {"aac", "mp3", "ac3", "eac3", "alac", "opus", "flac"},
    "ipod": {"aac", "alac", "ac3", "eac3"},
    "mov": {"aac", "mp3", "ac3", "eac3", "alac"} | _PCM_MOV,
    "3gp": {"aac", "amr_nb", "amr_wb"},
    "webm": {"opus", "vorbis"},
    "flv": {"aac", "mp3"},
    # MPEG-TS has stream types for these only; anything else goes in as private data no player decodes.
    "mpegts": {"aac", "aac_latm", "mp3", "mp2", "ac3", "eac3", "opus", "dts", "truehd"},
}
#: How a muxer is named to the user.
LABELS = {"mpegts": "MPEG-TS", "matroska": "Matroska", "webm": "WebM", "ipod": "M4V", "nut": "NUT"}


def container_label(fmt: str) -> str:
    return LABELS.get(fmt, fmt.upper())


#: Encoder used when a stream cannot be copied (default AAC: every MP4/MOV/FLV/TS player has it).
ENCODER = {"webm": "libopus", "ogg": "libopus"}
_ENCODER_LABEL = {"aac": "AAC", "libopus": "Opus"}
#: Muxers that cannot be tried on a memory buffer (they open network sessions): copy as before.
_UNPROBED = {"rtp", "rtsp"}


@dataclass(frozen=True)
class AudioPlan:
    """What happens to one input audio stream: ``action`` is copy, encode or drop."""

    stream: object  # the input av stream
    action: str
    encoder: str | None = None
    note: str | None = None  # the one sentence said about it (None when copied as is)


def _codec(stream) -> str:
    return stream.codec_context.name if stream.codec_context is not None else "unknown"


def _header_ok(fmt: str, add) -> bool:
    """Can the ``fmt`` muxer write a header for the stream ``add(container)`` adds?"""
    buf = io.BytesIO()
    try:
        with av.logging.Capture(local=False):  # the muxer's complaint is this module's to say
            c = av.open(buf, "w", format=fmt)
            try:
                add(c)
                c.start_encoding()
            finally:
                try:
                    c.close()
                except Exception:
                    pass
        return True
    except Exception:
        return False


def _add_encoder(c, stream, encoder: str):
    cc = stream.codec_context
    # An unordered layout ("1 channels", as raw PCM often declares) becomes the usual one for its count.
    name = cc.layout.name if cc.layout is not None else ""
    usual = {1: "mono", 2: "stereo", 3: "2.1", 4: "quad", 5: "5.0", 6: "5.1", 7: "6.1", 8: "7.1"}
    layout = name if name and "channels" not in name else usual.get(cc.channels, "stereo")
    return c.add_stream(encoder, rate=cc.sample_rate if encoder != "libopus" else 48000, layout=layout)


def plan_audio(fmt: str, ext_label: str, streams) -> list[AudioPlan]:
    """Decide copy / encode / drop for each audio stream going into an ``fmt`` container."""
    plans = []
    for s in streams:
        name = _codec(s)
        well = PLAYS_WELL.get(fmt)
        if fmt in _UNPROBED:
            plans.append(AudioPlan(s, "copy"))
            continue
        holds = _header_ok(fmt, lambda c, s=s: c.add_stream_from_template(s))
        if holds and (well is None or name in well):
            plans.append(AudioPlan(s, "copy"))
            continue
        encoder = ENCODER.get(fmt, "aac")
        why = f"{ext_label} players do not take {name} well" if holds else f"{ext_label} cannot hold {name}"
        if _header_ok(fmt, lambda c, s=s, e=encoder: _add_encoder(c, s, e)):
            plans.append(AudioPlan(s, "encode", encoder,
                                   f"audio {name} encoded to {_ENCODER_LABEL.get(encoder, encoder)} ({why}; "
                                   f"an .mkv output keeps it as it is)"))
        else:
            plans.append(AudioPlan(s, "drop", note=f"audio {name} left out ({why}, and it cannot be encoded for it)"))
    return plans


class AudioEncoder:
    """Decode one input audio stream's packets and encode them into an output stream."""

    def __init__(self, container, stream, encoder: str):
        self._c = container
        self._in = stream
        self.out = _add_encoder(container, stream, encoder)

    def feed(self, packet) -> None:
        try:
            frames = self._in.codec_context.decode(packet)
        except av.error.FFmpegError:
            return  # a damaged audio packet is not worth the video
        for f in frames:
            for p in self.out.encode(f):
                self._c.mux(p)

    def flush(self) -> None:
        try:
            for f in self._in.codec_context.decode(None):
                for p in self.out.encode(f):
                    self._c.mux(p)
        except av.error.FFmpegError:
            pass
        for p in self.out.encode(None):
            self._c.mux(p)
