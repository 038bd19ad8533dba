"""Exact one-variable QPs: min (u - u_des)^2 s.t. a_i u >= l_i, lb <= u <= ub.

The feasible set is an interval [lo, hi]; the minimiser is clip(u_des, lo, hi).
Branch-free, so it runs under jit and vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .core import QPResult, QPStatus

Array = jax.Array


def feasible_interval(a: Array, l: Array, lb, ub, tol: float = 1e-12):
    """[lo, hi] = {u in [lb, ub] : a_i u >= l_i} and whether rows with a_i ~ 0 hold."""
    tiny = jnp.abs(a) <= tol
    safe_a = jnp.where(tiny, 1.0, a)
    ratio = l / safe_a
    lo = jnp.max(jnp.where((a > 0) & ~tiny, ratio, -jnp.inf), initial=-jnp.inf)
    hi = jnp.min(jnp.where((a < 0) & ~tiny, ratio, jnp.inf), initial=jnp.inf)
    zero_rows_ok = jnp.all(jnp.where(tiny, l <= tol * (1.0 + jnp.abs(l)), True))
    lo = jnp.maximum(lo, lb[0])
    hi = jnp.minimum(hi, ub[0])
    return lo, hi, zero_rows_ok


def interval_solve(a: Array, l: Array, lb: Array, ub: Array, u_des: Array) -> QPResult:
    """Exact minimiser of (u - u_des)^2 over the interval; status INFEASIBLE if empty."""
    lo, hi, ok = feasible_interval(a, l, lb, ub)
    feasible = ok & (lo <= hi)
    u = jnp.clip(u_des[0], lo, hi)
    status = jnp.where(feasible, QPStatus.SOLVED, QPStatus.INFEASIBLE).astype(jnp.int32)
    return QPResult(jnp.reshape(u, (1,)), status, jnp.int32(0))


def interval_relaxed_solve(a: Array, l: Array, lb: Array, ub: Array, u_des: Array, weight: float, iters: int = 80):
    """min (u - u_des)^2 + M s^2, s = max(0, max_i(l_i - a_i u)), over [lb, ub].

    The objective is convex in u with a monotone subgradient, so bisection on
    its sign converges to machine precision in ``iters`` halvings of the box.
    Returns (u (1,), slack s).
    """

    def slack_and_slope(u):
        viol = l - a * u
        i = jnp.argmax(viol)
        s = jnp.maximum(viol[i], 0.0)
        return s, jnp.where(viol[i] > 0, -a[i], 0.0)

    def grad(u):
        s, ds = slack_and_slope(u)
        return 2.0 * (u - u_des[0]) + 2.0 * weight * s * ds

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        up = grad(mid) > 0
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iters, body, (lb[0], ub[0]))
    u = 0.5 * (lo + hi)
    return jnp.reshape(u, (1,)), slack_and_slope(u)[0]
