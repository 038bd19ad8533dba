"""Backup-trajectory rollouts with sensitivities, eqs. (19)-(20).

The flow phi_t^{u_b}(x0) of the closed loop f_cl = f + g u_b is integrated with
a fixed-step explicit Runge-Kutta method inside one ``lax.scan``. The
sensitivity Q(t) = D phi_t(x0) obeys Q' = Df_cl(phi_t(x0)) Q, Q(0) = I (19).
The filter only ever needs Q(t) D for a few directions D (the columns of
[f(x0), g(x0)]: m + 1 of them), so we integrate V = Q D, V' = Df_cl V, with the
Jacobian-vector products of forward-mode autodiff and never form Q.

Integrating the variational equation with the same RK stages is exactly the
derivative of the discrete RK map (RK methods commute with linearisation), so
V is the exact Jacobian of the computed trajectory, and converges to the
continuous Q at the method's order.

Why hand-written and not diffrax: the hot path is a fixed-step loop of <= 500
steps on a 2-12 state system; a bare scan body is what XLA CPU compiles into
one kernel (see _config.py). Adaptive stepping is not wanted here: Theorem 1
needs known constraint times.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array

# Butcher tableaux (a, b, c) of explicit methods: name -> (A rows, b, order).
_TABLEAUX = {
    "euler": (((),), (1.0,), 1),
    "heun": (((), (1.0,)), (0.5, 0.5), 2),
    "rk4": (((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6), 4),
}
INTEGRATORS = tuple(_TABLEAUX)


def order(method: str) -> int:
    """Convergence order of an integrator name."""
    return _tableau(method)[2]


def _tableau(method: str):
    try:
        return _TABLEAUX[method]
    except KeyError:
        raise ValueError(f"unknown integrator {method!r}; choose one of {INTEGRATORS}") from None


def rk_step(F: Callable, z, dt: float, method: str = "rk4"):
    """One explicit RK step of z' = F(z) for a pytree z."""
    A, b, _ = _tableau(method)
    ks = []
    for row in A:
        zi = z
        for aij, kj in zip(row, ks):
            if aij != 0.0:
                zi = jax.tree.map(lambda s, k, a=aij: s + (a * dt) * k, zi, kj)
        ks.append(F(zi))
    out = z
    for bi, ki in zip(b, ks):
        out = jax.tree.map(lambda s, k, w=bi: s + (w * dt) * k, out, ki)
    return out


def integrate(f: Callable, x0: Array, dt: float, steps: int, method: str = "rk4") -> Array:
    """Trajectory of x' = f(x): shape (..., steps + 1, n), x0 first. Batched over leading axes."""
    x0 = jnp.asarray(x0)
    if x0.ndim > 1:
        return jax.vmap(lambda x: integrate(f, x, dt, steps, method))(x0.reshape(-1, x0.shape[-1])).reshape(
            x0.shape[:-1] + (steps + 1, x0.shape[-1])
        )

    def body(x, _):
        x = rk_step(f, x, dt, method)
        return x, x

    _, xs = jax.lax.scan(body, x0, None, length=steps)
    return jnp.concatenate([x0[None], xs], 0)


def variational_field(f_cl: Callable) -> Callable:
    """(x, V) -> (f_cl(x), Df_cl(x) V) with V of shape (n, d): eq. (19) on d directions."""

    def F(z):
        x, V = z
        fx, jvp = jax.linearize(f_cl, x)
        return fx, jax.vmap(jvp, in_axes=1, out_axes=1)(V)

    return F


class Rollout(NamedTuple):
    """Backup trajectory at the integration times t_k = k dt, k = 0..N."""

    xs: Array  # (N + 1, n) states phi_{t_k}(x0)
    Vs: Array  # (N + 1, n, d) sensitivities Q(t_k) D


def rollout(f_cl: Callable, x0: Array, directions: Array, dt: float, steps: int, method: str = "rk4") -> Rollout:
    """Integrate the backup flow and Q(t) @ directions over ``steps`` steps of ``dt``."""
    F = variational_field(f_cl)

    def body(z, _):
        z = rk_step(F, z, dt, method)
        return z, z

    z0 = (x0, directions)
    _, (xs, Vs) = jax.lax.scan(body, z0, None, length=steps)
    return Rollout(jnp.concatenate([x0[None], xs], 0), jnp.concatenate([directions[None], Vs], 0))


def sensitivity(f_cl: Callable, x0: Array, dt: float, steps: int, method: str = "rk4") -> Rollout:
    """Full sensitivity matrices Q(t_k) = D phi_{t_k}(x0), eq. (20) (directions = I)."""
    x0 = jnp.asarray(x0, dtype=jnp.float64)
    return rollout(f_cl, x0, jnp.eye(x0.shape[0]), dt, steps, method)


def rollout_observe(f_cl: Callable, x0: Array, directions: Array, dt: float, steps: int, observe: Callable,
                    stride: int = 1, method: str = "rk4", reduce: Callable | None = None):
    """Roll out the flow and sensitivities, applying ``observe(x, V)`` at t_k = k stride dt.

    Returns (observations, (x_T, V_T)). Without ``reduce`` the observations
    are stacked over k = 0..steps/stride; with ``reduce(acc, obs) -> acc`` they
    are folded into a running accumulator instead (nothing is stored per step;
    ``reduce(None, obs)`` starts the accumulator).
    Observing inside the scan keeps the whole rollout plus constraint build in
    one loop: on XLA CPU every op outside a loop costs about a microsecond.
    """
    F = variational_field(f_cl)

    def inner(z, _):
        return rk_step(F, z, dt, method), None

    def advance(z):
        return jax.lax.scan(inner, z, None, length=stride)[0] if stride > 1 else rk_step(F, z, dt, method)

    z0 = (x0, directions)
    first = observe(*z0)
    if reduce is not None:
        def body_r(carry, _):
            z, acc = carry
            z = advance(z)
            return (z, reduce(acc, observe(*z))), None

        (zT, acc), _ = jax.lax.scan(body_r, (z0, reduce(None, first)), None, length=steps // stride)
        return acc, zT

    def body(z, _):
        z = advance(z)
        return z, observe(*z)

    zT, obs = jax.lax.scan(body, z0, None, length=steps // stride)
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b], 0), first, obs), zT
