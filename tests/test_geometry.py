import numpy as np
import pytest

from stabcli.geometry import (
    budget_usage,
    frame_warp,
    limit_correction,
    matrix_to_params,
    params_to_matrix,
    window_inside,
)


@pytest.mark.parametrize("p", [[0, 0, 0, 0], [3.5, -2.0, 0.02, 0.01], [-40, 12, -0.3, -0.1]])
def test_params_round_trip(p):
    np.testing.assert_allclose(matrix_to_params(params_to_matrix(np.array(p, float))), p, atol=1e-12)


def test_zoom_alone_keeps_window_inside():
    assert window_inside(frame_warp(np.zeros(4), 1.0 / 0.9, (640, 360)), (640, 360))


def test_correction_beyond_budget_is_cut_to_the_edge():
    size, zoom = (640, 360), 1.0 / 0.9
    # The budget is 5 % of the width on each side: 32 px; ask for 100.
    corr, factor = limit_correction(np.array([100.0, 0, 0, 0]), zoom, size)
    assert 0.25 < factor < 0.35
    assert window_inside(frame_warp(corr, zoom, size), size)
    assert not window_inside(frame_warp(corr * 1.02, zoom, size), size)


def test_budget_usage_is_one_at_the_edge():
    size, zoom = (640, 360), 1.0 / 0.9
    corr, _ = limit_correction(np.array([0.0, 50.0, 0.01, 0]), zoom, size)
    assert budget_usage(corr, zoom, size) == pytest.approx(1.0, abs=0.01)
    assert budget_usage(corr * 0.5, zoom, size) == pytest.approx(0.5, abs=0.01)
    assert budget_usage(np.zeros(4), zoom, size) == 0.0
