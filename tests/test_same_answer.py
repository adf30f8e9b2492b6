"""Diagnostics observe; they never change the result.

One clip is stabilized plainly, with ``--compare`` and ``--show-tracks``
(pictures drawn on), with ``--transforms`` (numbers only), and through the
library's ``Stabilizer.process`` fed the pictures the project's own source
decodes. Every way must measure the same motion (the trace, to the last digit
written) and give the same output frames.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from stabcli import Stabilizer, StabilizerConfig
from stabcli.diagnostics import TraceWriter
from stabcli.io.sources import SourceOptions, open_source
from stabcli.synth import shaky_clip, write_clip

from .conftest import FPS, read_frames
from .test_cli import run_cli


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("same")
    src = d / "in.mp4"
    frames, _ = shaky_clip(60, (320, 180), FPS, shake_px=3.0, shake_deg=0.4, seed=11)
    write_clip(str(src), frames, FPS)
    variants = {"plain": [], "transforms": [], "compare": ["--compare", d / "cmp.mp4"],
                "tracks": ["--show-tracks", d / "trk.mp4"]}
    traces = {}
    for name, extra in variants.items():
        trace = d / f"{name}.csv"
        # FFV1 (lossless, deterministic) so the frames compared are the stabilizer's own: x264 itself
        # gives a slightly different stream now and then for the very same input in one process.
        code, text = run_cli(src, "-o", d / f"{name}.mkv", "--codec", "ffv1", "--transforms", trace, "-q", *extra)
        assert code == 0, text
        traces[name] = trace
    return d, src, traces


def rows(path) -> list[list[str]]:
    """The trace's rows, without its header line (which names the input and the run's settings)."""
    with open(path, newline="") as f:
        return [r for r in csv.reader(f) if not r[0].startswith("#")]


@pytest.mark.parametrize("name", ["transforms", "compare", "tracks"])
def test_taps_do_not_change_the_trace_or_the_frames(runs, name):
    d, _, traces = runs
    assert rows(traces[name]) == rows(traces["plain"])
    a, b = read_frames(d / "plain.mkv"), read_frames(d / f"{name}.mkv")
    assert len(a) == len(b) == 60
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_the_library_on_the_same_pictures_gives_the_same_trace(runs, tmp_path):
    _, src, traces = runs
    writer = TraceWriter(tmp_path / "lib.csv")
    stab = Stabilizer(StabilizerConfig(), fps=FPS, on_frame=writer.add)
    source = open_source(str(src), SourceOptions(picture="yuv420p", copy_audio=False))
    try:
        for fr in source:
            stab.process(fr.image, fr.time_s)
    finally:
        source.close()
    writer.close()
    assert rows(tmp_path / "lib.csv") == rows(traces["plain"])
