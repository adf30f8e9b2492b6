"""What a damaged or truncated input lost: frames declared but never decoded, pictures rescaled.

A file is stabilized as far as it decodes; these functions compare what was
read with what the container declared, and put it in sentences for the user
(``RunResult.warnings``). An intact file is never called truncated: every
tolerance errs on the side of "nothing lost".
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TimeSpan:
    """First and last timestamp (s) of the frames read, to compare with the declared duration."""

    first_s: float = float("nan")
    last_s: float = float("nan")
    frames: int = 0

    def add(self, t: float | None) -> None:
        if t is not None and t == t:  # None: the frame had no timestamp
            if self.frames == 0:
                self.first_s = t
            self.last_s = t
            self.frames += 1

    def frame_period_s(self, fps: float) -> float:
        """Mean spacing of the frames read; 1/fps when there are too few to tell."""
        if self.frames >= 2 and self.last_s > self.first_s:
            return (self.last_s - self.first_s) / (self.frames - 1)
        return 1.0 / fps if fps else 1.0 / 30


def missing_frames(info, frames_read: int, span: TimeSpan, read_until_s: float = float("nan")) -> tuple[int, bool]:
    """Frames the container declares but that never decoded: ``(count, exact)``.

    A counted total (MP4's sample table) is compared as is. Otherwise the
    declared duration is compared with where the decoded frames end, and the
    gap is converted at the rate the frames actually came at: a variable-rate
    file's nominal rate says little about its count, its timestamps do.

    The file is read to its end when any stream got there (``read_until_s``,
    from the video's start): FLV declares one duration for all streams, and
    audio that outlasts the video is not lost video. A header's duration may
    count from 0 or from the first timestamp (Matroska's DURATION tag is the
    last timestamp, so a recording that starts at 1:00:00 declares 1:00:03);
    the smaller gap is taken, so an intact file is never called truncated.
    """
    if info.frame_count:
        return max(0, info.frame_count - frames_read), True
    if not info.duration_s or span.frames == 0:
        return 0, False
    period = span.frame_period_s(info.fps)
    end_s = span.last_s + period
    if end_s < read_until_s:
        end_s = read_until_s
    start_s = getattr(info, "start_s", 0.0)
    duration_s = info.duration_s - start_s if 0 < start_s < info.duration_s else info.duration_s
    gap_s = duration_s - end_s
    # Rounding of durations and the last frame's own length: 2 periods or 2 %.
    if gap_s <= max(2 * period, 0.02 * duration_s):
        return 0, False
    return round(gap_s / period), False


def input_warnings(info, src, frames_read: int, span: TimeSpan, stopped_early: bool) -> tuple[int, list[str]]:
    """Frames lost from a damaged input, and the sentences that tell the user what was lost.

    Parameters
    ----------
    info : the source's StreamInfo (declared count or duration).
    src : the source (``resized_frames`` if it scaled pictures whose size changed).
    frames_read : frames that decoded (live frames dropped on purpose included).
    span : timestamps of the frames that decoded.
    stopped_early : the run stopped on purpose (``max_frames``): nothing was lost.
    """
    name = info.name or "input"
    warnings = []
    read_until = getattr(src, "read_until_s", float("nan"))
    missing, exact = (0, True) if stopped_early else missing_frames(info, frames_read, span, read_until)
    if missing:
        total = f"{frames_read + missing}" if exact else f"about {frames_read + missing}"
        why = getattr(src, "read_error", None) or "the file is truncated or damaged"
        warnings.append(f"{name}: ended early: only {frames_read} of {total} frames could be decoded ({missing} "
                        f"lost: {why})")
    elif getattr(src, "read_error", None) and not stopped_early and not info.live:
        # (A live feed has no end but the timeout: that it ended is no news.)
        warnings.append(f"{name}: ended early after {frames_read} frames ({src.read_error})")
    resized = getattr(src, "resized_frames", 0)
    if resized:
        warnings.append(f"{name}: {resized} frames changed size mid-stream and were scaled to "
                        f"{info.width}x{info.height}")
    return missing, warnings
