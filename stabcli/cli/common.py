"""What both commands share: one error line and its exit code, option parsers, a quiet stderr.

Exit codes: 0 done; 1 runtime error (one line on stderr); 2 usage error;
130 interrupted (the output still holds every frame written so far).
"""

from __future__ import annotations

import math
import sys

import click

from ..entry import say


class FiniteFloatRange(click.FloatRange):
    """A FloatRange that also refuses nan: NaN compares false with both bounds, so FloatRange lets it in."""

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


def stall_timeout_option(help: str):
    """``--stall-timeout SECONDS``, one definition for every command that writes files: the same
    range (0 to a day, finite; 0 waits for ever), the same default, each with its own help."""
    from ..io.writer import STALL_TIMEOUT_S

    return click.option("--stall-timeout", type=FiniteFloatRange(min=0, max=86400), default=STALL_TIMEOUT_S,
                        show_default=True, metavar="SECONDS", help=help)


#: What an FFmpeg user types, and the stabcli spelling of it (an option, or a sentence).
FFMPEG_HABITS = {
    "-c:v": "--codec", "-vcodec": "--codec", "-codec:v": "--codec", "-c": "--codec", "-codec": "--codec",
    "-r": "--fps", "-s": "--size", "-pix_fmt": "--pix-fmt", "-an": "--no-audio", "-f": "--format",
    "-vframes": "--max-frames", "-frames:v": "--max-frames",
    **dict.fromkeys(("-q:v", "-qscale:v", "-qscale"), "stabilize's quality setting is --crf (0-63, lower is better)"),
    "-b:v": "stabilize encodes at a constant quality, not a bitrate: use --crf (lower is better)",
    "-c:a": "audio is copied as it is; --no-audio drops it", "-acodec": "audio is copied as it is; --no-audio drops it",
}


FLAGS = ("--no-audio",)


def ffmpeg_habit(token: str, next_token: str | None, known: set[str]) -> str | None:
    """The stabcli spelling of an FFmpeg-style option ``token`` (``-crf``), or None if it is not one."""
    value = f" {next_token}" if next_token and not next_token.startswith("-") else ""
    if token == "-i":
        return f"-i: stabilize takes its input without -i: stabilize{value or ' IN'} -o OUT"
    if "--" + token[1:] in known:
        return f"{token}: stabilize's long options take two dashes: --{token[1:]}{value}"
    hint = FFMPEG_HABITS.get(token)
    if hint is None:
        return None
    if hint.startswith("--"):
        return f"{token} is FFmpeg's spelling; stabilize's is {hint}{'' if hint in FLAGS else value}"
    return f"{token}: {hint}"


class OneLineUsageError(click.UsageError):
    """A usage error shown as the one line a script reads, with where to look.

    ``prog`` starts the line (``stabilize``, ``stabcli``); ``command`` is the
    command whose ``--help`` lists the options (``stabcli detect``).
    """

    def __init__(self, message: str, prog: str = "stabilize", command: str | None = None):
        super().__init__(message)
        self.prog, self.command = prog, command or prog

    def show(self, file=None) -> None:
        line = " ".join(self.format_message().split())
        say(f"{self.prog}: error: {line} ({self.command} --help lists the options)")


class OneLineErrors:
    """For a Click command or group: every usage error as one :class:`OneLineUsageError` line.

    Mixed in before ``click.Command`` or ``click.Group``; ``prog`` names the
    program (the first word of the line). A group called without a command
    still shows its help (Click's NoArgsIsHelpError), which is asked for.
    """

    prog = "stabilize"

    def make_context(self, info_name, args, parent=None, **extra):
        args = list(args)
        where = f"{parent.command_path} {info_name}" if parent is not None else self.prog
        try:
            return super().make_context(info_name, list(args), parent=parent, **extra)
        except (OneLineUsageError, click.exceptions.NoArgsIsHelpError):
            raise
        except click.NoSuchOption as e:
            raise OneLineUsageError(self._habit(args, e.option_name) or e.format_message(), self.prog,
                                    where) from None
        except click.UsageError as e:
            raise OneLineUsageError(e.format_message(), self.prog, where) from None

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (OneLineUsageError, click.exceptions.NoArgsIsHelpError):
            raise
        except click.UsageError as e:  # raised by the command's own checks, or a group's unknown command
            raise OneLineUsageError(e.format_message(), self.prog,
                                    ctx.command_path if ctx.parent is not None else self.prog) from None

    def _habit(self, args: list[str], option: str) -> str | None:
        """A better line for the unknown ``option`` than Click's (None: Click's)."""
        return None


class ToolCommand(OneLineErrors, click.Command):
    """A ``stabcli`` sub-command: usage errors in one line, as ``stabilize``'s."""

    prog = "stabcli"


class ToolGroup(OneLineErrors, click.Group):
    """The ``stabcli`` group: an unknown command in one line; its sub-commands are :class:`ToolCommand`."""

    prog = "stabcli"
    command_class = ToolCommand


class StabCommand(OneLineErrors, click.Command):
    """The stabilize command: every usage error in one line; FFmpeg spellings answered with ours."""

    def _habit(self, args: list[str], option: str) -> str | None:
        """What the user meant by the token that Click read as the unknown ``option``."""
        known = {name for p in self.params for name in getattr(p, "opts", ())}
        for i, token in enumerate(args):
            if token == "--":
                break
            # Click reads -crf as -c -r -f and -q:v as -q -: -v: the token holds the unknown letter.
            single = token.startswith("-") and not token.startswith("--") and token not in known
            if single and (token == option or (len(token) > 2 and option[1:] in token[1:])):
                return ffmpeg_habit(token.split("=")[0], args[i + 1] if i + 1 < len(args) else None, known)
        return None


def parse_size(ctx, param, value):
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
        if w < 2 or h < 2 or w > 16384 or h > 16384:
            raise ValueError
        return w, h
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT (e.g. 1280x720)") from None


def fail(message: str, code: int = 1, bar=None, prog: str = "stabilize") -> None:
    """Print ``message`` as the one error line on stderr and exit with ``code``.

    A progress bar still on screen is cleared first rather than left above the
    error, and a message that spans lines (an FFmpeg log, a chained error) is
    joined into one: scripts read the error as the last line of stderr.
    """
    if bar is not None:
        bar.leave = False
        try:
            bar.close()
        except (OSError, ValueError):
            pass
    line = " ".join(str(message).split())
    say(f"{prog}: error: {line}")
    sys.exit(code)


def parse_ignore(ctx, param, values):
    """``--ignore x,y,w,h`` (repeatable): rectangles in pixels of the input."""
    rects = []
    for v in values or ():
        try:
            r = tuple(int(p) for p in v.split(","))
            if len(r) != 4 or min(r) < 0 or r[2] == 0 or r[3] == 0:
                raise ValueError
        except ValueError:
            raise click.BadParameter(f"{v!r} is not x,y,w,h in pixels (e.g. 0,0,320,40)") from None
        rects.append(r)
    return tuple(rects)


class QuietStderr:
    """stderr for progress bars: once a write fails (closed, full, | head gone) the bar goes quiet.

    Progress is chatter: it must never fail a run, nor be taken for the
    video's reader leaving (which a failed write to stdout means).
    """

    def __init__(self):
        self.broken = False
        #: the last text written did not end its line (a bar is on it, or was cut short by a signal)
        self.open_line = False

    def write(self, text: str) -> None:
        if self.broken or sys.stderr is None or not text:
            return
        self.open_line = not text.endswith("\n")
        try:
            sys.stderr.write(text)
        except (OSError, ValueError):
            self.broken = True

    def flush(self) -> None:
        if self.broken or sys.stderr is None:
            return
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            self.broken = True

    def isatty(self) -> bool:
        try:
            return bool(sys.stderr) and sys.stderr.isatty()
        except (OSError, ValueError):
            return False


def parse_crop(ctx, param, value):
    """``--crop``: a percentage, ``auto``, or None (the default of the smoother chosen)."""
    if value is None or str(value).lower() == "auto":
        return None if value is None else "auto"
    try:
        crop = float(value)
    except ValueError:
        raise click.BadParameter(f"{value!r} is not a percentage or auto") from None
    if not 0 <= crop <= 50:
        raise click.BadParameter(f"{value} is not between 0 and 50")
    return crop


def given_settings(ctx: click.Context) -> frozenset[str]:
    """The encoder settings typed on the command line: an encoder that cannot honour one is refused, not silent."""
    from click.core import ParameterSource

    return frozenset(name for name in ("crf", "preset")
                     if ctx.get_parameter_source(name) not in (None, ParameterSource.DEFAULT))


def discard_all(*targets) -> None:
    """The run failed before its outputs were finished: remove their partial files."""
    for t in targets:
        if t is None:
            continue
        try:
            (getattr(t, "abort", None) or t.discard)()
        except Exception:
            pass
