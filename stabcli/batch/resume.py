"""``--skip-existing``: is an earlier output complete? (declared against playable frame counts)"""

from __future__ import annotations

import os

#: An output counts as complete when it is at most this many frames short of
#: the input (or 2 %, whichever is more): container durations are rounded and
#: the last frame's own length is not always counted.
COMPLETE_TOLERANCE_FRAMES = 2


def declared_frames(path: str) -> int | None:
    """Frame count the container declares (sample table, else duration x rate); None if unreadable."""
    import av

    try:
        with av.open(path) as c:
            if not c.streams.video:
                return None
            from ..io.avsource import pick_video_stream

            v = pick_video_stream(c)[0]  # the stream a run stabilizes
            if v.frames:
                return int(v.frames)
            rate = float(v.average_rate or v.guessed_rate or 0)
            if c.duration and rate:
                return round(c.duration / 1e6 * rate)
            if v.duration and v.time_base and rate:
                return round(float(v.duration * v.time_base) * rate)
            return None
    except (av.error.FFmpegError, OSError, ValueError):
        return None


def playable_frames(path: str) -> int | None:
    """Frames ``path`` really holds: video packets demuxed to the end, the last GOP decoded; None if unreadable.

    A header only says what the file was meant to hold: Matroska writes its
    duration first, so a file cut to a third still declares the whole. The
    packets are counted (reading the file, not decoding it), and the frames
    from the last keyframe on are decoded, so a damaged tail counts for what
    decodes of it.
    """
    import av

    try:
        with av.open(path) as c:
            if not c.streams.video:
                return None
            v = c.streams.video[0]
            count, tail = 0, []
            for packet in c.demux(v):
                if packet.size == 0:
                    continue
                count += 1
                if packet.is_keyframe:
                    tail = []
                tail.append(packet)
            decoded = 0
            for packet in tail:
                try:
                    decoded += len(v.decode(packet))
                except av.error.FFmpegError:
                    pass
            try:
                decoded += len(v.decode(None))
            except av.error.FFmpegError:
                pass
            return count - len(tail) + decoded
    except (av.error.FFmpegError, OSError, ValueError):
        return None


def output_is_complete(input_path: str, output_path: str, max_frames: int | None = None) -> bool:
    """True when ``output_path`` holds a finished stabilization of ``input_path``.

    Finished means: the file's video packets, read to its end with the last
    GOP decoded (:func:`playable_frames`), number the input's declared frame
    count (or ``max_frames``), less a small tolerance. Reading an output
    costs about what copying it would (no decoding but its last GOP); it tells
    a finished file from a truncated one (an MKV cut short still declares its
    whole duration) and from an interrupted run (Ctrl-C finalises a shorter,
    playable file under the target name), but not from a file damaged in the
    middle after it was written. The hidden ``.NAME.partial.EXT`` leftovers
    are never targets.
    """
    if not os.path.isfile(output_path):
        return False
    have = playable_frames(output_path)
    if not have:
        return False
    want = declared_frames(input_path)
    if want is None:
        return True  # the input's length is unknown: a readable video is all we can ask
    if max_frames:
        want = min(want, max_frames)
    return have >= want - max(COMPLETE_TOLERANCE_FRAMES, 0.02 * want)


#: How the containers a run writes begin: ``(offset, bytes)``. A file cut short before its index
#: (an MP4 without its moov) opens in no demuxer but still starts like its container.
_CONTAINER_MAGIC = ((4, b"ftyp"), (0, b"\x1a\x45\xdf\xa3"), (0, b"RIFF"), (0, b"nut/multimedia container"),
                    (0, b"YUV4MPEG2"), (0, b"FLV"), (0, b"OggS"))


def is_video_file(path: str) -> bool:
    """True when ``path`` is a video, whole or cut short: what an earlier run may have left.

    ``--skip-existing`` redoes such a file; anything else under an output's
    name (notes, a file of another kind) is replaced only with ``-y``.
    """
    if not os.path.isfile(path):  # a FIFO's open would wait for a writer, for ever
        return False
    if playable_frames(path) is not None:
        return True
    try:
        with open(path, "rb") as f:
            head = f.read(565)
    except OSError:
        return False
    if len(head) == 565 and head[0] == head[188] == head[376] == head[564] == 0x47:  # MPEG-TS: sync every 188
        return True
    return any(head[at:at + len(magic)] == magic for at, magic in _CONTAINER_MAGIC)
