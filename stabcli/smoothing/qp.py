"""A small box-constrained quadratic program, solved exactly by an active set.

    minimise  1/2 z' M z - b' z
    subject to lo_k <= z_k <= hi_k          for k in ``hard``
    plus       ws/2 * (distance of z_k outside [lo_k, hi_k])^2   for the other k

``M`` is symmetric positive definite and small (the planner's horizon, 10-30
variables), so each step is one dense solve on the free variables. The
active set (Nocedal & Wright, Numerical Optimization, 2nd ed., Sec. 16.5)
fixes a violated hard bound, frees a fixed one whose multiplier has the
wrong sign, and adds or drops the quadratic penalty of a soft bound; the
soft part is piecewise quadratic, so the same loop finds its exact minimum.
It starts from the previous solution's active set (warm start): between
frames it rarely changes, so one solve usually settles it.
"""

from __future__ import annotations

import numpy as np


def box_qp(M: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, hard: np.ndarray, ws: float,
           M_inv: np.ndarray | None = None, start: np.ndarray | None = None,
           max_iter: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Solve the program above; returns ``(z, active)``.

    ``active`` is -1/+1 where a bound is active (fixed on a hard bound, or
    penalised beyond a soft one), 0 elsewhere: pass it back as ``start`` for
    the next, similar problem. ``M_inv`` (the inverse of ``M``) answers the
    common case of no active bound with one product.
    """
    n = len(b)
    max_iter = max_iter or 4 * n
    active = np.zeros(n, dtype=np.int8) if start is None else start.astype(np.int8).copy()
    bound = np.where(active > 0, hi, lo)
    z = np.empty(n)
    for it in range(max_iter):
        fixed = hard & (active != 0)
        soft = ~hard & (active != 0)
        if not active.any() and M_inv is not None:
            z = M_inv @ b
        else:
            Ms = M.copy()
            bs = b.copy()
            idx = np.flatnonzero(soft)
            # Penalty ws/2 (z - bound)^2 on a violated soft bound.
            Ms[idx, idx] += ws
            bs[idx] += ws * bound[idx]
            free = ~fixed
            z[fixed] = bound[fixed]
            if free.any():
                rhs = bs[free] - Ms[np.ix_(free, fixed)] @ z[fixed]
                z[free] = np.linalg.solve(Ms[np.ix_(free, free)], rhs)
        changed = False
        # Multipliers of the fixed hard bounds: lam = b - M z (>= 0 at an upper bound, <= 0 at a lower).
        if fixed.any():
            lam = b - M @ z
            wrong = fixed & (lam * active < -1e-12)
            if wrong.any():
                if it < n // 2:
                    active[wrong] = 0  # a stale warm start: free them all
                else:
                    # Then the worst one only: freeing several at once can cycle.
                    active[int(np.argmin(np.where(wrong, lam * active, np.inf)))] = 0
                changed = True
        # A soft bound is penalised on the side its variable is beyond, and not when inside.
        side = np.where(z > hi + 1e-12, 1, np.where(z < lo - 1e-12, -1, 0)).astype(np.int8)
        moved = ~hard & (side != active)
        if moved.any():
            active[moved] = side[moved]
            changed = True
        over = hard & (active == 0) & (side != 0)
        if over.any():
            active[over] = side[over]
            changed = True
        if changed:
            bound = np.where(active > 0, hi, lo)
        if not changed:
            break
    return z, active
