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


def test_the_vectorised_limit_matches_a_bisection_of_the_window_check():
    """limit_correction's grid search finds what bisecting the matrix check finds, and stays inside."""
    rng = np.random.default_rng(3)
    size, zoom = (1280, 720), 1 / 0.9
    checked = 0
    for _ in range(300):
        corr = rng.normal(0, [60, 40, 0.05, 0.03])
        if window_inside(frame_warp(corr, zoom, size), size):
            continue
        lo, hi = 0.0, 1.0
        for _ in range(14):  # the reference: a bisection on window_inside of frame_warp
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if window_inside(frame_warp(corr * mid, zoom, size), size) else (lo, mid)
        _, factor = limit_correction(corr, zoom, size)
        assert factor == pytest.approx(lo, abs=2**-13)
        assert window_inside(frame_warp(corr * factor, zoom, size), size)
        assert 1 / budget_usage(corr, zoom, size) == pytest.approx(lo, abs=4 / 2**12 + 2**-13)  # its 12 steps over 0-4
        checked += 1
    assert checked > 100
