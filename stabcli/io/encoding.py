"""What an output gets: its container, its encoder and their options, decided and tried before the first frame.

:func:`plan_output` turns a target (a file, ``-``, an URL, a device) and the
user's :class:`~stabcli.io.sinks.SinkOptions` into an :class:`OutputPlan`:
the muxer (from ``--format``, the URL's scheme or the file's extension), the
encoder (VP9 for WebM, which cannot hold H.264), and the encoder options that
encoder really takes. ``--crf`` goes to encoders with a constant-quality
mode; MPEG-4 Part 2 and its kin have a fixed quantiser instead, which
``--crf`` is mapped onto (and the plan says so); an encoder with neither
refuses an explicit ``--crf`` rather than ignore it.

:func:`check_output` then tries the plan in memory: it opens the encoder
with its options and writes the container's header into a buffer (one that
cannot seek when the target is a pipe or a stream), so a muxer that needs a
seekable file, a misspelt preset or an encoder without its hardware fails
now, in one line, not after a first pass over the input.
"""

from __future__ import annotations

import os
import stat
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from fractions import Fraction
from functools import lru_cache

import av

from ..errors import SettingError
from .fflog import restore_level

#: Schemes whose container is implied: what FFmpeg users pass with -f for them.
SCHEME_FORMATS = {"udp": "mpegts", "srt": "mpegts", "tcp": "mpegts", "rtmp": "flv", "rtmps": "flv",
                  "rtp": "rtp", "rtsp": "rtsp"}
#: Containers that carry pictures uncompressed by default: no encode cost, no latency.
RAW_FORMATS = {"yuv4mpegpipe", "rawvideo"}
#: The encoder a container gets when H.264 is not among the codecs it holds.
DEFAULT_CODEC_FOR = {"webm": "libvpx-vp9"}
#: Encoders with a fixed quantiser (``-q:v`` in FFmpeg, 1 best to 31 worst) and no constant-quality mode.
QSCALE_ENCODERS = {"mpeg4", "mpeg1video", "mpeg2video", "msmpeg4", "msmpeg4v2", "wmv1", "wmv2", "h263", "h263p",
                   "flv", "mjpeg", "libxvid", "libtheora"}
#: Highest --crf an encoder takes where it is not 63.
CRF_MAX = {"libx264": 51, "libx265": 51}
#: Encoder presets, for the hint when a --preset is refused.
PRESETS = {**dict.fromkeys(("libx264", "libx265"), "ultrafast, superfast, veryfast, faster, fast, medium, slow, "
                                                  "slower, veryslow, placebo"),
           "libsvtav1": "0 (slowest) to 13 (fastest)"}
#: MP4 and QuickTime write their index at the end by seeking back; on a pipe or a
#: stream they are written fragmented (the index before each fragment) instead.
FRAGMENTED_MOVFLAGS = "frag_keyframe+empty_moov+default_base_moof"
MOV_MUXERS = {"mp4", "mov", "ipod", "ismv", "3gp", "3g2", "f4v", "psp"}
#: Muxers that write other files themselves (one picture per frame, playlists and segments).
_MANY_FILES = {"image2", "hls", "dash", "segment", "stream_segment", "tee", "fifo", "webm_chunk"}
#: Extensions to name in a hint, in order.
HINT_EXTENSIONS = ".mp4, .mkv, .mov, .ts, .nut"


@dataclass(frozen=True)
class OutputPlan:
    """How an output is written: decided by :func:`plan_output`."""

    muxer: str
    codec: str
    pix_fmt: str
    #: encoder options (crf, preset, ...), all of them taken by this encoder
    options: dict = field(default_factory=dict)
    #: fixed quantiser (1 best .. 31 worst) for an encoder that has no crf; None: not used
    qscale: int | None = None
    container_options: dict = field(default_factory=dict)
    #: what was chosen for the user (an encoder for a container), one sentence each
    notes: tuple[str, ...] = ()
    #: what became of a setting the user gave (a --crf mapped to a quantiser), one sentence each
    warnings: tuple[str, ...] = ()


def _is_url(target: str) -> bool:
    from .sources import is_url

    return is_url(target)


def seekable(target) -> bool:
    """Can the muxer seek back in ``target`` (a regular file, existing or to be made)?

    ``target`` may be a Python file object (stdout, a FIFO or a device written through Python): it cannot.
    """
    if not isinstance(target, str):
        return False
    if target == "-" or _is_url(target):  # a file called pipe:1 is a file, as every output name is
        return False
    try:
        return stat.S_ISREG(os.stat(target).st_mode)
    except OSError:
        return True  # a file to be made


def _muxer(target: str, fmt: str | None, label: str) -> str:
    """The muxer for ``target``: ``fmt`` if given, else from the scheme, or from the file's extension."""
    from .sinks import STDOUT_FORMAT

    if fmt:
        return fmt
    if not _is_url(target) and not seekable(target):
        return STDOUT_FORMAT  # stdout, a device, a FIFO: no extension to go by
    if _is_url(target):
        scheme = target.split(":", 1)[0].lower()
        if scheme in SCHEME_FORMATS:
            return SCHEME_FORMATS[scheme]
    guessed = guess_muxer(target)  # FFmpeg goes by the extension (of an URL's path too)
    if guessed:
        return guessed
    if _is_url(target):
        raise SettingError(f"{label}: cannot tell the container from the URL; name it with --format "
                           f"(mpegts, flv, nut, matroska, ...)")
    ext = os.path.splitext(target)[1]
    if not ext:
        raise SettingError(f"{label}: no extension to choose the container by; add one ({HINT_EXTENSIONS}) "
                           f"or name it with --format")
    raise SettingError(f"{label}: no video container is known for the extension {ext}; use {HINT_EXTENSIONS}, "
                       f"or name one with --format")


def guess_muxer(name: str) -> str | None:
    """The muxer FFmpeg picks for a file called ``name`` (from its extension), or None."""
    named = _NoSeek()
    named.name = os.path.basename(name)
    try:
        with av.open(named, "w") as c:
            return c.format.name
    except ValueError:
        return None


def _holds(muxer: str, codec: str) -> bool:
    try:
        with av.open(_NoSeek(), "w", format=muxer) as c:
            c.add_stream(codec, rate=30)
        return True
    except ValueError:
        return False
    except av.error.FFmpegError:
        return True  # refused for another reason, which check_output reports


#: The containers a refusal suggests instead, in order of preference (extension, muxer).
SUGGESTED_CONTAINERS = ((".mkv", "matroska"), (".mp4", "mp4"), (".mov", "mov"))


def _containers_for(codec: str, muxer: str) -> str:
    """The first two of :data:`SUGGESTED_CONTAINERS` that can hold ``codec`` ("" for none), never ``muxer``."""
    names = [ext for ext, m in SUGGESTED_CONTAINERS if m != muxer and _holds(m, codec)][:2]
    return " or ".join(names)


def resolve_codec(opts, muxer: str | None = None) -> tuple[str, str]:
    """(codec, pix_fmt) for these options written to ``muxer`` (``opts.format`` when None)."""
    muxer = muxer or opts.format
    raw = muxer in RAW_FORMATS or (muxer == "nut" and opts.codec is None)
    codec = opts.codec or ("rawvideo" if raw else DEFAULT_CODEC_FOR.get(muxer, "libx264"))
    if opts.pix_fmt:
        return codec, opts.pix_fmt
    if muxer == "rawvideo":
        return codec, "bgr24"
    try:
        formats = [f.name for f in av.codec.Codec(codec, "w").video_formats or ()]
    except Exception:
        formats = []
    if codec == "mjpeg":
        return codec, "yuvj420p"  # it lists yuv420p, then refuses limited range as non-standard
    if not formats or "yuv420p" in formats:
        return codec, "yuv420p"
    # MJPEG takes full-range 4:2:0 only, some encoders 4:4:4 or RGB: the first 8-bit one they list.
    for name in ("yuvj420p", "yuv444p", "yuv422p", "bgr24", "rgb24", "bgr0", "gbrp"):
        if name in formats:
            return codec, name
    return codec, formats[0]


def crf_to_qscale(crf: int) -> int:
    """The MPEG-4 style quantiser (1..31) of about the quality H.264 has at ``crf``.

    H.264's quantiser step doubles every 6 QP (0.625 x 2^(QP/6)), MPEG-4's is
    twice its qscale: qscale = 0.3125 x 2^(crf/6). --crf 20 gives 3 (good),
    18 gives 2, 30 gives 10, 40 and above 31 (the worst).
    """
    return max(1, min(31, round(0.3125 * 2 ** (crf / 6))))


def plan_output(target: str, opts, given=(), label: str | None = None) -> OutputPlan:
    """Decide how ``target`` is written with ``opts``; nothing is opened.

    Parameters
    ----------
    target : a file, ``-``, an URL or a device/FIFO path.
    opts : the :class:`~stabcli.io.sinks.SinkOptions`.
    given : the settings the user gave explicitly (``"crf"``, ``"preset"``): an
        encoder that cannot honour one of them is refused (:class:`SettingError`)
        instead of leaving it out silently.
    label : how the user named the target, for messages (default: ``target``).
    """
    if not isinstance(target, str):  # a file object (stdout, a FIFO, a device): written as a stream
        name = getattr(target, "name", None)
        label = label or (name if isinstance(name, str) else "output")
        target = "-"
    label = label or target
    muxer = _muxer(target, opts.format, label)
    if muxer in _MANY_FILES and not _is_url(target):
        raise SettingError(f"{label}: the {muxer} muxer writes pictures or segments, not one video file; "
                           f"use {HINT_EXTENSIONS}")
    codec, pix_fmt = resolve_codec(opts, muxer)
    _check_encoder(codec)
    if codec == "libsvtav1":
        # SVT-AV1 logs to stderr itself, past -q and the one-line rule; its level is an
        # environment variable, read when the library first opens. A user's own is kept.
        os.environ.setdefault("SVT_LOG", "1")
    notes: list[str] = []
    warnings: list[str] = []
    if not _holds(muxer, codec):
        elsewhere = _containers_for(codec, muxer)
        if opts.codec:
            fallback = DEFAULT_CODEC_FOR.get(muxer)
            hints = ([f"leave --codec out ({fallback} is chosen)"] if fallback else []) + (
                [f"write {elsewhere} instead"] if elsewhere else [])
            hint = " or ".join(hints) if hints else "choose another --codec"
            raise SettingError(f"{label}: the {muxer} container cannot hold {codec}; {hint}")
        raise SettingError(f"{label}: the {muxer} container cannot hold {codec}; give another --codec"
                           + (f", or write {elsewhere}" if elsewhere else ""))
    if opts.codec is None and codec in DEFAULT_CODEC_FOR.values():
        notes.append(f"{label}: {muxer} holds no H.264; encoding {codec} (--codec changes it)")
    options: dict = {}
    qscale = None
    if opts.crf is not None:
        if _takes(codec, pix_fmt, "crf", str(opts.crf)):
            top = CRF_MAX.get(codec, 63)
            if opts.crf > top:
                if "crf" in given:
                    raise SettingError(f"--crf {opts.crf}: {codec} takes 0 to {top}")
                options["crf"] = str(top)
            else:
                options["crf"] = str(opts.crf)
            if codec.startswith(("libvpx", "libaom")):
                options["b"] = "0"  # constant quality: without it the crf only caps a 256 kb/s target
        elif codec in QSCALE_ENCODERS:
            qscale = crf_to_qscale(opts.crf)
            # FFmpeg's -q:v also sets each frame's quality, which PyAV cannot: the quantiser
            # range pinned to the one value holds it instead.
            options.update(qmin=str(qscale), qmax=str(qscale))
            if "crf" in given:
                warnings.append(f"--crf {opts.crf}: {codec} has no crf; mapped to its quantiser -q:v {qscale} "
                             f"(1 best, 31 worst)")
        elif "crf" in given:
            what = "stores pictures uncompressed" if codec == "rawvideo" else "has no quality setting to map it to"
            hint = " (add --codec libx264 to encode)" if codec == "rawvideo" else " (leave --crf out)"
            raise SettingError(f"--crf {opts.crf}: {codec} {what}{hint}")
    if opts.preset:
        if "preset" in given:
            options["preset"] = opts.preset  # tried by check_output: refused there when the encoder has none
        elif _takes(codec, pix_fmt, "preset", opts.preset):
            options["preset"] = opts.preset
    if codec.startswith("libvpx") and "preset" not in given:
        # libvpx's own default (good, cpu-used 1) runs at a few frames per second at 1080p.
        options.update({"deadline": "good", "cpu-used": "5", "row-mt": "1"})
    if codec == "libx265":
        options["x265-params"] = _x265_params(opts.extra.get("x265-params", ""))
    copts: dict = {}
    if muxer in MOV_MUXERS and not seekable(target):
        copts["movflags"] = FRAGMENTED_MOVFLAGS
    if opts.live:
        copts["flush_packets"] = "1"
    return OutputPlan(muxer, codec, pix_fmt, options, qscale, copts, tuple(notes), tuple(warnings))


def _x265_params(params: str) -> str:
    """x265's own parameters with its log level at errors: it prints its banner and warnings itself."""
    kept = [p for p in params.split(":") if p]
    if not any(p.startswith("log-level=") for p in kept):
        kept.append("log-level=error")
    return ":".join(kept)


def _check_encoder(codec: str) -> None:
    try:
        av.codec.Codec(codec, "w")
    except Exception:
        raise SettingError(f"unknown or unavailable video encoder {codec!r} (try libx264, mpeg4, ffv1)") from None


@lru_cache(maxsize=64)
def _takes(codec: str, pix_fmt: str, option: str, value: str) -> bool:
    """Does ``codec`` take ``option=value``? (Opened once per process on a 64x64 picture.)"""
    with _quiet_stderr():  # the context is freed inside too: x265 says goodbye when it goes
        ctx = _context(codec, pix_fmt, (64, 64), 30.0)
        ctx.options = {option: value, **({"x265-params": _x265_params("")} if codec == "libx265" else {})}
        try:
            ctx.open()
        except Exception:
            return False
        taken = option not in (ctx.options or {})
        del ctx
    return taken


#: Encoders whose time base denominator must fit in 16 bits.
SHORT_TICK_CODECS = {"mpeg4", "h263", "h263p", "flv", "msmpeg4v2", "msmpeg4v3", "wmv1", "wmv2"}
#: Muxers whose time base is one frame (AVI): a finer one would round two
#: close frames of a variable-rate input onto one tick, which they refuse.
FRAME_TICK_MUXERS = {"avi"}
#: Encoders that store a frame rate, not a clock (MPEG-1/2's frame_rate_code): they refuse any
#: time base but 1/fps, and an fps not in their table.
FRAME_RATE_CODECS = {"mpeg1video", "mpeg2video"}
#: The input time base the pre-flight check stands in for (before the input is open): a fine one,
#: as MP4's 1/15360 or MPEG-TS's 1/90000, which is what a sink keeps.
PREFLIGHT_TIME_BASE = Fraction(1, 90000)


def codec_time_base(codec: str, muxer: str, in_tb: Fraction, rate: Fraction) -> Fraction:
    """The time base the output's encoder is given: the one the sink uses, and the pre-flight check tries.

    Timestamps pass through at the input's own precision, so variable frame
    rate stays in sync with audio. A coarse time base (MKV's 1 ms) is moved to
    1/90000 (exact for 1 ms): the MP4 muxer would rescale a coarse one after
    the header, which breaks the encoder's flushed timestamps.
    """
    tb = in_tb if in_tb.denominator >= 10000 else Fraction(1, 90000)
    if codec in SHORT_TICK_CODECS and tb.denominator > 65535:
        # MPEG-4 part 2 and its kin store the time base in 16 bits; 1/60000 is
        # exact for 1 ms and for 24, 25, 29.97, 30, 50 and 60 fps.
        tb = Fraction(1, 60000)
    if muxer in FRAME_TICK_MUXERS or codec in FRAME_RATE_CODECS:
        # Such a container or encoder counts frames, not time: timestamps are rounded
        # to frame ticks, and the +1 rule in the sink's write() keeps close ones apart.
        tb = 1 / rate
    return tb


def output_rate(fps: float | None) -> Fraction:
    """The output's frame rate as the sink gives it to the muxer and encoder (30 for an unknown one)."""
    return Fraction(fps).limit_denominator(1001) if fps else Fraction(30)


def check_frame_rate(codec: str, pix_fmt: str, fps: float | None) -> None:
    """Refuse (:class:`SettingError`) an encoder of :data:`FRAME_RATE_CODECS` for a rate it cannot store.

    The pre-flight check runs before the input is open, at 30 fps: the
    input's own rate is tried here, once it is known, before the first frame.
    """
    if codec not in FRAME_RATE_CODECS:
        return
    rate = output_rate(fps)
    reason = _rate_refusal(codec, pix_fmt, rate)
    if reason is not None:
        # Named by the setting, not the file: the sink writes a hidden partial file the user never named.
        raise SettingError(f"--codec {codec}: cannot encode the input's {float(rate):g} fps ({reason}); choose "
                           f"another --codec (libx264, mpeg4)")


@lru_cache(maxsize=16)
def _rate_refusal(codec: str, pix_fmt: str, rate: Fraction) -> str | None:
    """Why ``codec`` will not open at ``rate`` (FFmpeg's own words), or None."""
    error = None
    with av.logging.Capture(local=False) as logs, _quiet_stderr() as said:
        level = av.logging.get_level()
        av.logging.set_level(av.logging.ERROR)
        try:
            ctx = _context(codec, pix_fmt, (64, 64), rate)
            ctx.open()
        except av.error.FFmpegError as e:
            error = e
        finally:
            restore_level(level)
            ctx = None
    return None if error is None else _reason(error, logs, said.text)


def _context(codec: str, pix_fmt: str, size: tuple[int, int], fps: float, muxer: str = ""):
    """An encoder context as the sink sets it up (its time base for a fine input time base)."""
    ctx = av.CodecContext.create(codec, "w")
    ctx.width, ctx.height = size
    ctx.pix_fmt = pix_fmt
    rate = Fraction(fps).limit_denominator(1001)
    ctx.framerate, ctx.time_base = rate, codec_time_base(codec, muxer, PREFLIGHT_TIME_BASE, rate)
    return ctx


def check_output(target: str, opts, given=(), label: str | None = None, size: tuple[int, int] = (64, 64),
                 fps: float = 30.0) -> OutputPlan:
    """:func:`plan_output`, then the plan tried in memory: encoder opened with its options, header written.

    Nothing is written to ``target``. Raises :class:`SettingError` with one
    line that says what was refused and what to do instead.
    """
    from .sinks import even_size

    label = label or target
    plan = plan_output(target, opts, given, label)
    options = {**plan.options, **opts.extra}
    with av.logging.Capture(local=False) as logs, _quiet_stderr() as said:
        level = av.logging.get_level()
        av.logging.set_level(av.logging.ERROR)
        try:
            ctx = _context(plan.codec, plan.pix_fmt, even_size(*size, plan.pix_fmt), fps, plan.muxer)
            ctx.options = dict(options)
            if plan.qscale is not None:
                ctx.qscale, ctx.global_quality = True, plan.qscale
            ctx.open()
        except av.error.FFmpegError as e:
            error = e
        else:
            error = None
            unused = set(ctx.options or {})
        finally:
            restore_level(level)
            ctx = None  # freed while stderr is held: encoders print as they close
    if error is not None:
        raise SettingError(_refusal(label, plan, options, error, logs, said.text)) from None
    if "preset" in unused & set(plan.options):
        raise SettingError(f"--preset {opts.preset}: {plan.codec} has no presets (they are an x264/x265 setting); "
                           f"leave --preset out")
    _try_header(target, plan, label)
    return plan


def _refusal(label: str, plan: OutputPlan, options: dict, error: Exception, logs, said: str) -> str:
    """The one line for an encoder that would not open: its own reason, and what to try."""
    reasons = _reasons(logs, said)
    reason = _reason(error, logs, said)
    if "preset" in options and "preset" in " ".join(reasons + [str(error)]).lower():
        known = PRESETS.get(plan.codec)
        return (f"--preset {options['preset']}: {plan.codec} has no such preset"
                + (f" (its presets: {known})" if known else ""))
    if "preset" in options and plan.codec not in PRESETS:
        return (f"--preset {options['preset']}: {plan.codec} refused it ({reason}); "
                f"leave --preset out or give one of its own")
    return f"{label}: encoder {plan.codec} cannot be opened ({reason}); choose another --codec"


def _reasons(logs, said: str) -> list[str]:
    """What FFmpeg logged and the library printed while trying an encoder, one line each."""
    return [m.strip() for _, _, m in logs if m.strip()] + [ln.strip() for ln in said.splitlines() if ln.strip()]


def _reason(error: Exception, logs, said: str) -> str:
    """The encoder's own reason for refusing (its last line), else the error's."""
    reasons = _reasons(logs, said)
    return reasons[-1] if reasons else (getattr(error, "strerror", None) or str(error))


def _try_header(target: str, plan: OutputPlan, label: str) -> None:
    """Write the container's header into memory, seekable or not as ``target`` is."""
    if av.format.ContainerFormat(plan.muxer).no_file:
        return  # rtsp and rtp open their own connections: nothing to try without the network
    reason = _header_refusal(plan, _NoSeek() if not seekable(target) else _Seekable())
    if reason is None:
        return
    if not seekable(target) and _header_refusal(plan, _Seekable()) is None:
        raise SettingError(f"{label}: the {plan.muxer} container cannot be written to a pipe or a stream "
                           f"({reason}); use --format nut, matroska or mpegts")
    # Refused even where it could seek: the container and the encoder do not go together.
    raise SettingError(f"{label}: the {plan.muxer} container cannot hold {plan.codec} output ({reason}); give "
                       f"another --codec or --format") from None


def _header_refusal(plan: OutputPlan, buf) -> str | None:
    """Why the muxer refuses to start in ``buf`` (FFmpeg's own words where it logged them), or None."""
    try:
        with _quiet_stderr() as said, av.open(buf, "w", format=plan.muxer, options=dict(plan.container_options)) as c:
            s = c.add_stream(plan.codec, rate=30)
            s.width, s.height, s.pix_fmt = 64, 64, plan.pix_fmt
            s.options = {k: v for k, v in plan.options.items() if k != "preset"}
            c.start_encoding()
    except (av.error.FFmpegError, ValueError) as e:
        return said.text.strip().splitlines()[-1] if said.text.strip() else str(getattr(e, "strerror", None) or e)
    return None


class _NoSeek:
    """A write-only sink with no ``seek``: PyAV then treats the output as a pipe."""

    def write(self, data) -> int:
        return len(data)


class _Seekable:
    def __init__(self):
        import io

        self._b = io.BytesIO()

    def write(self, data) -> int:
        return self._b.write(data)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._b.seek(offset, whence)

    def tell(self) -> int:
        return self._b.tell()


class _Said:
    text = ""


@contextmanager
def _quiet_stderr():
    """Hold what libraries print to file descriptor 2 themselves (x264, x265, SVT-AV1) while trying them.

    Yields an object whose ``text`` is what was printed, once the block ends.
    Where descriptor 2 cannot be redirected (closed), nothing is held.
    """
    said = _Said()
    try:
        saved = os.dup(2)
    except OSError:
        yield said
        return
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 2)
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            said.text = tmp.read().decode(errors="replace")
