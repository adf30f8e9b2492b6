"""What progress bars call a file: its name, shortened in the middle so the end still tells files apart."""

from __future__ import annotations

import os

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
