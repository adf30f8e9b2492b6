"""Which way a configuration runs: one pass or two, how far it looks ahead, whether it may run live.

The CLI (exit 2 before the first frame) and the job (library calls, inputs
that turn out live) ask these functions; the lists of names in their
messages come from the smoother registry, so a new smoother is classified
by what it declares.
"""

from __future__ import annotations

from .config import SmoothingConfig, StabilizerConfig
from .smoothing import DELAY_SMOOTHERS, REGISTRY, is_offline, make_smoother


def needs_two_passes(config: StabilizerConfig) -> bool:
    """True for the offline modes: the ``l1`` smoother, or the automatic crop (``--crop auto``)."""
    return config.render.auto_crop or is_offline(config.smoothing.method)


def look_ahead(cfg: SmoothingConfig, fps: float) -> int:
    """Frames the smoother ``cfg`` holds back before it answers (``WHOLE_STREAM`` for the offline ones)."""
    if is_offline(cfg.method):
        from .smoothing import WHOLE_STREAM

        return WHOLE_STREAM
    return make_smoother(cfg, fps).lag_frames


def live_delay_allowed(cfg: SmoothingConfig) -> int:
    """Frames of delay a live run accepts for ``cfg``: its ``--delay`` (chosen by the operator), else 0."""
    return cfg.delay_frames if cfg.method in DELAY_SMOOTHERS else 0


def causal_smoothers() -> list[str]:
    """Registered smoothers that answer every frame at once (may run live)."""
    names = []
    for name in sorted(REGISTRY):
        if is_offline(name):
            continue
        if make_smoother(SmoothingConfig(method=name), 30.0).lag_frames == 0:
            names.append(name)
    return names


def live_refusal(config: StabilizerConfig, fps: float) -> str | None:
    """Why ``config`` cannot stabilize a live feed (one sentence), or None when it can.

    Live means every frame is answered as it comes: no second pass over the
    input and no look-ahead beyond the delay the operator asked for.
    """
    sc = config.smoothing
    if is_offline(sc.method):
        return f"live runs need a causal smoother ({', '.join(causal_smoothers())}); {sc.method} needs the whole " \
               f"input first"
    ahead = look_ahead(sc, fps)
    if ahead > live_delay_allowed(sc):
        return f"live runs need a causal smoother ({', '.join(causal_smoothers())}); {sc.method} looks {ahead} " \
               f"frames ahead"
    if config.render.auto_crop:
        return "live runs cannot use --crop auto (it reads the input twice; give a crop, e.g. --crop 10)"
    return None


def one_pass_smoothers() -> list[str]:
    """Registered smoothers that need no first pass (causal or with a bounded look-ahead)."""
    return [name for name in sorted(REGISTRY) if not is_offline(name)]
