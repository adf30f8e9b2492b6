"""The frame loop on its own: pictures in memory in, a sink that keeps nothing out."""

import numpy as np
import pytest

from stabcli import SmoothingConfig, Stabilizer, StabilizerConfig
from stabcli.io.reader import array_items
from stabcli.offline import PlannedStabilizer, detect_motion, plan_path
from stabcli.stream import NullWriter, run_stream

from .conftest import FPS


class Keeper(NullWriter):
    """A null sink that remembers what it was handed."""

    def __init__(self, fail_after: int | None = None):
        super().__init__()
        self.pts, self.images, self.fail_after = [], [], fail_after

    def write(self, image, pts, read_at):
        if self.fail_after is not None and self.frames >= self.fail_after:
            raise BrokenPipeError(32, "Broken pipe")
        super().write(image, pts, read_at)
        self.pts.append(pts)
        self.images.append(image)


LAG = StabilizerConfig().with_(smoothing=SmoothingConfig(method="lag", lag_frames=5))


@pytest.mark.parametrize("config", [StabilizerConfig(), LAG], ids=["kalman", "lag5"])
def test_every_frame_reaches_the_sink_in_order_with_the_answer_of_process(handheld, config):
    frames = handheld[0][:40]
    sink = Keeper()
    end = run_stream(array_items(frames, FPS), Stabilizer(config, FPS), sink)
    assert (end.frames_in, end.frames_out, sink.frames) == (40, 40, 40) and not end.interrupted
    assert sink.pts == list(range(40))  # each picture with its own pts, the look-ahead's too
    lib = Stabilizer(config, FPS)
    direct = [o for i, f in enumerate(frames) for o in lib.push(f, i / FPS)] + lib.flush()
    assert all(np.array_equal(a, b) for a, b in zip(sink.images, direct))


def test_should_stop_ends_the_loop_and_keeps_what_the_look_ahead_held(handheld):
    frames = handheld[0][:40]
    sink = Keeper()
    seen = []

    def stop():
        seen.append(1)
        return len(seen) > 12

    end = run_stream(array_items(frames, FPS), Stabilizer(LAG, FPS), sink, should_stop=stop)
    assert end.interrupted and end.stop_requested and end.signal is None and end.frames_in == 12
    assert sink.pts == list(range(12))  # the 5 frames still inside the smoother were flushed, not lost


def test_a_reader_that_leaves_ends_the_loop_quietly(handheld):
    sink = Keeper(fail_after=7)
    end = run_stream(array_items(handheld[0][:30], FPS), Stabilizer(fps=FPS), sink)
    assert end.downstream_closed and end.frames_out == 7 and not end.interrupted


def test_a_planned_pass_stops_where_the_input_outgrows_its_plan(handheld):
    frames = handheld[0][:30]
    config = StabilizerConfig().with_(smoothing=SmoothingConfig(method="l1"))
    plan = plan_path(detect_motion(((f, i / FPS) for i, f in enumerate(frames[:20])), config, FPS), config)
    sink = Keeper()
    end = run_stream(array_items(frames, FPS), PlannedStabilizer(plan, config, FPS), sink)
    assert end.plan_mismatch and end.frames_in == end.frames_out == 20 and sink.pts == list(range(20))
