"""A small box-constrained quadratic program, solved exactly by an active set.

    minimise  1/2 z' M z - b' z
    subject to lo_k <= z_k <= hi_k          for k in ``hard``
    plus       ws/2 * (distance of z_k outside [lo_k, hi_k])^2   for the other k

``M`` is symmetric positive definite, small (the planner's horizon, 10-150
variables) and the same at every frame, so its inverse ``K`` is computed
once. The active set (Nocedal & Wright, Numerical Optimization, 2nd ed.,
Sec. 16.5) fixes a violated hard bound, frees a fixed one whose multiplier
has the wrong sign, and adds or drops the quadratic penalty of a soft bound
(the soft part is piecewise quadratic, so the same loop finds its exact
minimum). With active set A (fixed F, penalised S) the optimum is

    z = K b - ws K[:, S] (z_S - beta_S) + K[:, F] lam

and only the |A| x |A| system for (z_S, lam) is solved per step, not the
whole problem. It starts from the previous frame's active set (warm start):
between frames that rarely changes, so one or two steps usually settle it.
"""

from __future__ import annotations

import numpy as np


def box_qp(M_inv: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, hard: np.ndarray, ws: float,
           start: np.ndarray | None = None, max_iter: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Solve the program above given ``M_inv`` (= M^-1); returns ``(z, active)``.

    ``active`` is -1/+1 where a bound is active (fixed on a hard bound, or
    penalised beyond a soft one), 0 elsewhere: pass it back as ``start`` for
    the next, similar problem. If ``max_iter`` steps do not settle the set
    (not seen on the test paths, but a frame must go out on time), the hard
    bounds are enforced by clipping, so they hold whatever happens.
    """
    K = M_inv
    n = len(b)
    z0 = K @ b
    active = np.zeros(n, dtype=np.int8) if start is None else start.astype(np.int8).copy()
    z = z0
    for it in range(max_iter):
        idx = np.flatnonzero(active)
        lam = np.zeros(0)
        if len(idx):
            bound = np.where(active[idx] > 0, hi[idx], lo[idx])
            is_soft = ~hard[idx]
            # Unknowns y = (z_S - beta_S for soft, lam for fixed): A y = r.
            Kaa = K[np.ix_(idx, idx)]
            coef = np.where(is_soft, -ws, 1.0)
            A = Kaa * coef[None, :]
            A[is_soft, :] -= np.eye(len(idx))[is_soft, :]  # soft rows: z_S = beta_S + y_S
            r = bound - z0[idx]
            y = np.linalg.solve(A, r)
            z = z0 + K[:, idx] @ (coef * y)
            lam = y[~is_soft]
            fixed_idx = idx[~is_soft]
            z[fixed_idx] = bound[~is_soft]
        else:
            fixed_idx = idx
            z = z0
        changed = False
        # KKT: M z - b + soft terms = E_F lam; at an upper bound lam <= 0, at a lower lam >= 0.
        if len(fixed_idx):
            wrong = lam * active[fixed_idx] > 1e-12 * max(1.0, float(np.abs(b).max()))
            if wrong.any():
                if it < 3:
                    active[fixed_idx[wrong]] = 0  # a stale warm start: free them all
                else:
                    # Then the worst one only: freeing several at once can cycle.
                    active[fixed_idx[np.argmax(np.where(wrong, lam * active[fixed_idx], -np.inf))]] = 0
                changed = True
        side = np.where(z > hi + 1e-9, 1, np.where(z < lo - 1e-9, -1, 0)).astype(np.int8)
        # A soft bound is penalised on the side its variable is beyond, and not when inside.
        moved = ~hard & (side != active)
        # A free hard variable beyond its bound gets fixed there.
        moved |= hard & (active == 0) & (side != 0)
        if moved.any():
            active[moved] = side[moved]
            changed = True
        if not changed:
            return z, active
    z = z.copy()
    np.clip(z, np.where(hard, lo, -np.inf), np.where(hard, hi, np.inf), out=z)
    return z, active
