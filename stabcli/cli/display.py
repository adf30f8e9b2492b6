"""What the user sees while and after a run: progress bars (tqdm), the summary line, the batch table.

tqdm lives here only: the library reports progress through callbacks and
observers, and never draws.
"""

from __future__ import annotations

import os

from ..batch import Job, JobResult
from ..trace import HELD_CUT

#: Widest label a bar gets: the rest of the line is the bar and its figures.
LABEL_WIDTH = 40


def bar_label(path: str, width: int = LABEL_WIDTH) -> str:
    """``path``'s file name, at most ``width`` characters: the start and the end kept, "..." between.

    ``drone_flight_2024_05_12_morning_take_1.mp4`` and ``..._take_2.mp4`` must
    not show as the same label: their ends are where they differ.
    """
    name = os.path.basename(str(path).rstrip("/")) or str(path)
    if len(name) <= width:
        return name
    tail = (width - 3) // 2
    head = width - 3 - tail
    return f"{name[:head]}...{name[-tail:]}"


def advance(bar, n: int) -> None:
    """Move ``bar`` to ``n`` done; the last step is left for ``close()`` to draw.

    tqdm's ``close()`` draws the final state again whatever ``update()`` drew
    last: in a log (stderr not a terminal, or ``| tee``) a bar whose last
    update was drawn shows its 100 % line twice.
    """
    if bar.total and n >= bar.total:
        bar.n = n
    else:
        bar.update(n - bar.n)


class RunProgress:
    """The progress bars of one run: one, or pass 1 (motion) then pass 2 (warp) for an offline mode.

    A bar is made at the first frame of its pass, not when the input opens: a
    run refused before any frame (a pipe for two passes, an output that cannot
    open) leaves no 0 % bar above its error. When pass 2 starts, pass 1's bar
    is drawn complete and stays above it.
    """

    def __init__(self, label: str, quiet: bool, two_pass: bool, file=None):
        self.label = label
        self.quiet = quiet
        self.two_pass = two_pass
        self.file = file
        self.total: int | None = None
        self.bar = None
        self._phase: str | None = None

    def on_start(self, info, max_frames: int | None) -> None:
        """The input is open: the bars' total (the declared frame count, or ``max_frames``)."""
        n = info.frame_count
        self.total = min(n, max_frames) if n and max_frames else n or max_frames

    def _advance(self, phase: str, desc: str, n: int) -> None:
        if self.quiet:
            return
        if self._phase != phase:
            if self.bar is not None:
                advance(self.bar, self.bar.total or self.bar.n)
                self.bar.close()
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit="frame", desc=desc, file=self.file, dynamic_ncols=True,
                            mininterval=0.5)
            self._phase = phase
        advance(self.bar, n)

    def analysed(self, n: int) -> None:
        """Pass 1 has measured the motion of ``n`` frames."""
        self._advance("motion", f"{self.label} pass 1/2 (motion)", n)

    def written(self, n: int) -> None:
        """``n`` frames are written."""
        self._advance("warp", f"{self.label} pass 2/2 (warp)" if self.two_pass else self.label, n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def end_line(self) -> None:
        """Before an error line: a bar a signal cut short while tqdm drew it first (so ``bar`` was
        never set, and nothing can clear it) must not have the error glued to its end."""
        if self.bar is None and getattr(self.file, "open_line", False):
            self.file.write("\n")


def summary_line(result, auto_crop: bool = False) -> str:
    st = result.stats
    parts = [f"{result.frames_out} frames in {result.seconds:.1f} s ({result.fps:.1f} fps)",
             f"correction mean {st.corr_mean_px:.1f} px, max {st.corr_max_px:.1f} px"]
    if auto_crop:
        crop = f"automatic crop {100 * (1 - 1 / result.zoom):.1f} % (zoom {result.zoom:.3f})"
        if result.zoom_wanted > result.zoom + 1e-3:
            # At its bound, the clip's shake was eased off rather than held: say what would hold it.
            more = (f"--max-zoom {result.zoom_wanted:.2f} would hold it" if result.zoom_wanted < 2.0 - 1e-3
                    else "even --max-zoom 2 would not hold it all")
            crop += f", at its bound: the shake needed more, eased off instead ({more})"
        parts.append(crop)
    if st.fallback_frames:
        reasons = ", ".join(f"{k}: {v}" for k, v in st.fallbacks.most_common(3))
        parts.append(f"{st.fallback_frames} frames fell back ({reasons})")
    else:
        parts.append("no fallbacks")
    if st.limited:
        parts.append(f"{st.limited} frames held by the crop budget (over {100 * HELD_CUT:.0f} % of their "
                     f"correction cut)")
    if st.fixed_frames:
        parts.append(f"a part fixed to the camera (up to {100 * st.fixed_share_max:.0f} % of the frame) left out of "
                     f"the fit on {st.fixed_frames} frames (--no-auto-ignore keeps it)")
    if result.decode_errors:
        parts.append(f"{result.decode_errors} damaged packets skipped")
    if result.dropped:
        parts.append(f"{result.dropped} stale live frames skipped")
    return "; ".join(parts)


class BatchDisplay:
    """tqdm on stderr: an overall bar (files done) and one line per running file.

    Bars for running files take the free line nearest the top, so at most
    ``jobs`` file lines show at once.
    """

    def __init__(self, jobs: list[Job], file=None):
        import sys

        from tqdm import tqdm

        self._tqdm = tqdm
        self._file = file or sys.stderr
        self._labels = {j.index: bar_label(j.label) for j in jobs}
        self._bars: dict[int, object] = {}
        self._free: list[int] = []
        self.overall = tqdm(total=len(jobs), unit="file", desc="batch", position=0, file=self._file,
                            dynamic_ncols=True, mininterval=0.5)

    def _line(self) -> int:
        if self._free:
            self._free.sort()
            return self._free.pop(0)
        return len(self._bars) + 1

    def started(self, index: int, total_frames: int) -> None:
        if index not in self._bars:
            self._bars[index] = self._tqdm(total=total_frames or None, unit="frame", desc=self._labels[index],
                                           position=self._line(), leave=False, file=self._file,
                                           dynamic_ncols=True, mininterval=0.5)

    def advanced(self, index: int, frames_done: int) -> None:
        bar = self._bars.get(index)
        if bar is not None:
            advance(bar, frames_done)

    def finished(self, index: int, result: JobResult) -> None:
        bar = self._bars.pop(index, None)
        if bar is not None:
            self._free.append(bar.pos if bar.pos >= 0 else -bar.pos)
            bar.close()
        advance(self.overall, self.overall.n + 1)  # the last file's step is drawn once, by close()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self.overall.close()


def status_text(r: JobResult) -> str:
    if r.status == "failed":
        return f"FAILED: {r.message}"
    if r.status == "interrupted":
        return f"interrupted ({r.frames} frames kept)"
    if r.status == "skipped":
        return "skipped (already complete)"
    if r.status == "cancelled":
        return "not started"
    return "ok"


def summary_table(results: list[JobResult]) -> list[str]:
    """The end-of-batch table as lines: file, frames, fps, status (with the error message)."""
    width = max([4] + [len(r.label) for r in results])
    lines = [f"{'file':<{width}}  {'frames':>6}  {'fps':>6}  status"]
    for r in results:
        frames = str(r.frames) if r.frames or r.status in ("ok", "interrupted") else "-"
        fps = f"{r.fps:.1f}" if r.seconds > 0 else "-"
        lines.append(f"{r.label:<{width}}  {frames:>6}  {fps:>6}  {status_text(r)}")
    return lines


def totals_line(results: list[JobResult], seconds: float) -> str:
    counts: dict[str, int] = {}
    for r in results:
        counts[r.status] = counts.get(r.status, 0) + 1
    order = [("ok", "done"), ("skipped", "skipped"), ("failed", "failed"), ("interrupted", "interrupted"),
             ("cancelled", "not started")]
    parts = [f"{counts[k]} {word}" for k, word in order if counts.get(k)]
    frames = sum(r.frames for r in results if r.status in ("ok", "interrupted"))
    return f"{len(results)} files: {', '.join(parts)}; {frames} frames in {seconds:.1f} s"
