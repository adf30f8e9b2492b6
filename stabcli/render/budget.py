"""Keep the correction inside the crop budget without ever adding shake.

A correction the crop cannot absorb must be cut back. Cutting it to the hard
edge frame by frame (a clipper) lets every bit of shake beyond the edge
through at once, and a filter sped up to stay inside rings at the shake's
own frequency, which makes the output shakier than the input. Instead the
correction is scaled by one factor ``alpha`` in (0, 1], like an audio
limiter: the shown path ``raw + alpha * (smooth - raw)`` is a blend of the
raw and the smooth path, so it can never move more than the camera did.
``alpha`` drops at once when a peak needs it (no border may show) and
recovers over ``release_s``, so it changes slowly and draws no jerks.

With ``max_zoom`` (``--max-zoom``) the crop itself adapts first: while the
correction presses on the budget the zoom grows, rate-limited, up to
``max_zoom``, and it relaxes back to the base crop when the shake calms, so
violent shake costs field of view for a while instead of letting shake through.
"""

from __future__ import annotations

import numpy as np

from ..geometry import budget_usage, limit_correction


class BudgetLimiter:
    """Stateful limiter for one stream: ``apply(wanted) -> (correction, alpha, usage)``."""

    #: Share of the budget the limited correction may use; the rest is margin for the
    #: frames it takes ``alpha`` to react.
    CEILING = 0.9

    #: Adaptive zoom: grow while the correction uses more than this share of the budget,
    #: shrink back towards the base crop while it uses less than ``ZOOM_RELAX``.
    ZOOM_GROW = 0.8
    ZOOM_RELAX = 0.4

    def __init__(self, zoom: float, size: tuple[int, int], fps: float, release_s: float = 0.5,
                 max_zoom: float | None = None, zoom_rate_per_s: float = 0.10):
        self.base_zoom = self.zoom = zoom
        self.max_zoom = max(zoom, max_zoom or zoom)
        self.size = size
        self._alpha = 1.0
        self._release = 1.0 / max(release_s * fps, 1.0)
        # Zoom moves by at most this much per frame: grows at the rate given,
        # relaxes 4x slower, so the picture never jumps or breathes visibly.
        self._zoom_step = zoom_rate_per_s / fps

    def _adapt_zoom(self, wanted: np.ndarray) -> None:
        if self.max_zoom <= self.base_zoom:
            return
        usage = budget_usage(wanted, self.zoom, self.size)
        if usage > self.ZOOM_GROW:
            self.zoom = min(self.max_zoom, self.zoom + self._zoom_step)
        elif usage < self.ZOOM_RELAX:
            self.zoom = max(self.base_zoom, self.zoom - self._zoom_step / 4)

    def apply(self, wanted: np.ndarray) -> tuple[np.ndarray, float, float]:
        self._adapt_zoom(wanted)
        usage = budget_usage(wanted, self.zoom, self.size)
        if self.zoom <= 1.0:
            return wanted, 1.0, usage
        need = min(1.0, self.CEILING / usage) if usage > 0 else 1.0
        # Attack at once, release slowly.
        self._alpha = need if need < self._alpha else min(need, self._alpha + self._release)
        corr = wanted * self._alpha
        # Safety net for rotation/zoom corners the linear scaling misjudges.
        corr, f = limit_correction(corr, self.zoom, self.size)
        return corr, self._alpha * f, usage
