"""The interacting-multiple-model smoother and the budget figure its report relies on."""

import numpy as np

from stabcli.config import SmoothingConfig
from stabcli.smoothing import make_smoother

FPS = 30.0


def shake_then_pan(n=240, seed=1):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    path = np.zeros((n, 4))
    path[:, 0] = 3 * np.sin(2 * np.pi * 4.3 * t) + rng.normal(0, 1.0, n)
    path[:, 1] = 2 * np.sin(2 * np.pi * 5.1 * t)
    pan = np.clip(t - 4, 0, None) * 150.0  # still for 4 s, then a 150 px/s pan
    path[:, 0] += pan
    return t, path, pan


def run(name, path):
    sm = make_smoother(SmoothingConfig(method=name), FPS, (640, 360), 1 / 0.9)
    out, probs = [], []
    for p in path:
        s = sm.push(p, 1 / FPS)[0]
        out.append(s.path)
        probs.append(getattr(sm, "probabilities", np.full((4, 2), np.nan))[0])
    return np.array(out), np.array(probs)


def test_imm_trails_a_pan_less_than_the_default_and_still_removes_shake():
    t, path, pan = shake_then_pan()
    still, moving = (t > 1.5) & (t < 4), t > 5.5
    imm, probs = run("imm", path)
    kal, _ = run("kalman", path)
    lag_imm, lag_kal = (np.mean(pan[moving] - o[moving, 0]) for o in (imm, kal))
    assert lag_imm < 0.6 * lag_kal, (lag_imm, lag_kal)
    # The 3 px shake at 4.3 Hz (plus 1 px noise) is cut at least 10x while the camera is still.
    assert np.std(imm[still, 0]) < 0.1 * np.std(path[still, 0])
    assert np.allclose(probs.sum(axis=1), 1.0) and (probs >= 0).all()


def test_gain_figure_shows_the_budget_used():
    """The gain figure's third panel: the share of the crop budget the applied correction used,
    never above the edge when the limiter held it, and the wanted one beyond it."""
    from stabcli.diagnostics.plots import budget_use, crop_budget_px

    n = 50
    t = {k: np.zeros(n) for k in ("raw_x_px", "raw_y_px", "smooth_y_px")}
    t["smooth_x_px"] = np.linspace(0, 40, n)  # wants up to 40 px
    t["corr_x_px"] = np.minimum(t["smooth_x_px"], 14.4)  # held at 90 % of a 16 px budget
    t["corr_y_px"] = np.zeros(n)
    budget = crop_budget_px(10.0, (320, 180))
    wanted, applied = budget_use(t, budget)
    assert budget[0] == 16.0 and wanted.max() == 2.5 and applied.max() == 0.9
