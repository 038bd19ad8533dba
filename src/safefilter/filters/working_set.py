"""Exact filter QPs on a verified working set of rows (issue #12): many rows, a small QP.

A filter QP with m > 1 inputs has (N_b + 1) N_s + N_hb rows (thousands), of
which at most m + 1 are active at the answer. So the QP is solved on a
working set W of ``size`` rows:

1. W = the ``size`` rows most violated (or least satisfied) at the
   box-clipped target z0 (rows in unit norm, so residuals are in input units);
2. solve the QP on W (an in-JAX backend); its answer z is optimal for the
   relaxation to W, hence for the full QP if it meets every row;
3. check every row at z; if some are violated, the ``size`` most violated
   replace the slack of W (rows already in W stay) and the QP is solved again,
   at most ``rounds`` times.

Infeasible on W means infeasible on all rows (a superset of constraints).
The answer is then checked once more against every row by the filter
(base._finish): an answer that still violates a row is never used (status
FALLBACK_SOLVER, ``info.extra.converged`` False). Buffers have fixed shape
(jit/vmap): W holds ``size * (rounds + 1)`` slots, unused slots are the
trivial row 0 z >= -1.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..qp import QPResult, QPStatus

Array = jax.Array


class WorkingSetExtra(NamedTuple):
    """info.extra of a filter on the working-set path."""

    working_set: Array  # rows in the working set of the last solve
    rounds: Array  # QP solves (1 + growth rounds); 0 when the clipped target met every row
    converged: Array  # the last answer met every row (or the QP was infeasible: then nothing to grow)


def _violation(A, l, z):
    """Row residuals l - A z (positive: violated), for unit rows: in input units."""
    return l - jnp.sum(A * z, axis=1)


def solve_on_working_set(qp, prep, size: int, rounds: int, tol: float = 1e-7):
    """(QPResult, WorkingSetExtra, the working-set rows (A_w, l_w)) for a prepared QP (base.Prepared).

    ``tol``: a row counts as met when its unit-row residual is at most this (base.FEASIBILITY_TOL).
    """
    asm = prep.asm
    A, l = prep.A_unit, prep.l_unit
    p, d = A.shape
    k = min(size, p)
    slots = k * (rounds + 1)
    # the trivial row in unused slots: 0 z >= -1
    A_buf = jnp.zeros((slots, d))
    l_buf = jnp.full((slots,), -1.0)
    taken = jnp.zeros((p,), bool)

    def add(state, viol):
        """Put the k most violated rows (residuals ``viol`` at the last answer) not yet in W into the next k slots."""
        A_buf, l_buf, taken, filled = state
        top, idx = jax.lax.top_k(jnp.where(taken, -jnp.inf, viol), k)
        new = jnp.isfinite(top)  # (rows already taken have -inf)
        pos = filled + jnp.arange(k)
        A_buf = A_buf.at[pos].set(jnp.where(new[:, None], A[idx], 0.0))
        l_buf = l_buf.at[pos].set(jnp.where(new, l[idx], -1.0))
        taken = taken.at[idx].set(taken[idx] | new)
        return A_buf, l_buf, taken, filled + k

    def solve(state):
        """The QP on W, and every row's residual at its answer (computed once per solve)."""
        sol = qp.solve(asm.H, asm.c, state[0], state[1], asm.lb, asm.ub)
        sol = QPResult(jnp.asarray(sol.u, jnp.float64), jnp.asarray(sol.status, jnp.int32),
                       jnp.asarray(sol.iterations, jnp.int32))
        return sol, _violation(A, l, sol.u)

    def met(viol):
        return jnp.max(viol, initial=-jnp.inf) <= tol

    state = add((A_buf, l_buf, taken, jnp.int32(0)), _violation(A, l, prep.z_box))
    sol, viol = solve(state)

    def cond(carry):
        state, sol, viol, r, iters = carry
        return (r < rounds + 1) & (sol.status == QPStatus.SOLVED) & ~met(viol)

    def body(carry):
        state, sol, viol, r, iters = carry
        state = add(state, viol)
        new, viol = solve(state)
        return state, new, viol, r + 1, iters + new.iterations

    state, sol, viol, r, iters = jax.lax.while_loop(cond, body, (state, sol, viol, jnp.int32(1), sol.iterations))
    converged = (sol.status != QPStatus.SOLVED) | met(viol)
    extra = WorkingSetExtra(jnp.sum(state[2]).astype(jnp.int32), r, converged)
    return sol._replace(iterations=iters), extra, (state[0], state[1])
