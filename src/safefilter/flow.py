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

import numbers
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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


def rk_step(F: Callable, z, dt: float, method: str = "rk4", k1=None):
    """One explicit RK step of z' = F(z) for a pytree z (``k1``: F(z) if already known)."""
    A, b, _ = _tableau(method)
    ks = [] if k1 is None else [k1]
    for row in A[len(ks):]:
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


def hermite_weights(interpolate: int) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite weights of (z0, H F0, z1, H F1) at theta = j / c, j = 1..c: values and H * d/dt, each (4, c)."""
    t = np.arange(1, interpolate + 1) / interpolate
    value = np.stack([2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t, -2 * t**3 + 3 * t**2, t**3 - t**2])
    slope = np.stack([6 * t**2 - 6 * t, 3 * t**2 - 4 * t + 1, -6 * t**2 + 6 * t, 3 * t**2 - 2 * t])
    return value, slope


def _weigh(w: np.ndarray, a: Array) -> Array:
    return jnp.asarray(w).reshape((-1,) + (1,) * jnp.ndim(a)) * a[None]


def _hermite(w: np.ndarray, H: float, a, fa, b, fb):
    return _weigh(w[0], a) + _weigh(H * w[1], fa) + _weigh(w[2], b) + _weigh(H * w[3], fb)


def dense_step(F: Callable, z, Fz, H: float, interpolate: int, method: str = "rk4"):
    """One RK step of size H from z (with F(z) = Fz known) plus its dense output.

    Returns (z1, F(z1), zs, dzs): zs the cubic Hermite interpolant of the
    step at t + j H / c, j = 1..c (stacked on a leading axis; the last is z1
    exactly) and dzs its time derivative (the last is F(z1) exactly); XLA
    drops whatever a caller does not use. The interpolant has O(H^4) error,
    RK4's order, and costs no extra evaluation: F(z1) is the next step's
    first stage.
    """
    z1 = rk_step(F, z, H, method, k1=Fz)
    F1 = F(z1)
    if interpolate == 1:
        return z1, F1, *(jax.tree.map(lambda a: a[None], t) for t in (z1, F1))
    value, slope = hermite_weights(interpolate)
    zs = jax.tree.map(lambda a, fa, b, fb: _hermite(value, H, a, fa, b, fb), z, Fz, z1, F1)
    dzs = jax.tree.map(lambda a, fa, b, fb: _hermite(slope, H, a, fa, b, fb) / H, z, Fz, z1, F1)
    return z1, F1, zs, dzs


def check_interpolate(interpolate, steps: int, stride: int = 1) -> int:
    """Validate the dense-output factor: a positive integer dividing ``steps``, not combined with a stride."""
    if isinstance(interpolate, bool) or not isinstance(interpolate, numbers.Integral) or interpolate < 1:
        raise ValueError(f"interpolate must be a positive integer, got {interpolate!r}")
    if steps % interpolate:
        raise ValueError(f"interpolate = {interpolate} must divide the {steps} constraint intervals of the horizon")
    if interpolate > 1 and stride > 1:
        raise ValueError("use either stride (fewer constraint times) or interpolate (fewer RK steps), not both")
    return int(interpolate)


def rollout_observe(f_cl: Callable, x0: Array, directions: Array, dt: float, steps: int, observe: Callable,
                    stride: int = 1, method: str = "rk4", reduce: Callable | None = None, interpolate: int = 1,
                    indexed: bool = False, keep: bool = False):
    """Roll out the flow and sensitivities, applying ``observe(x, V, dx)`` at t_k = k stride dt.

    ``dx`` is the trajectory's time derivative there (f_cl(x) at the
    integration points, free: it is the next RK step's first stage). Returns
    (observations, (x_T, V_T)). Without ``reduce`` the observations are
    stacked over k = 0..steps/stride; with ``reduce(acc, obs) -> acc`` they
    are folded into a running accumulator instead (nothing is stored per
    step; ``reduce(None, obs)`` starts it). ``reduce`` receives observations
    stacked on a leading axis of length ``interpolate`` (1 without), so it
    must be an elementwise fold such as a running min. With ``reduce`` and
    ``keep=True``, ``observe`` returns (kept, folded): kept stacked, folded
    reduced, both in one loop; the observations are then (kept, acc). Each
    stacked output is a buffer written at every step: the 2-input implicit
    filter's call took 143.8 us with [a | l] kept and h folded, 147.2 us with
    h, a and l stacked (BENCHMARKS.md, one process).

    With ``interpolate = c > 1`` the integrator takes steps of c dt and the
    c - 1 times in between come from the step's cubic Hermite interpolant
    (``dense_step``): c times fewer evaluations of f and its JVP, the same
    constraint times. Observing inside the scan keeps the whole rollout plus
    constraint build in one loop: on XLA CPU every op outside a loop costs
    about a microsecond.

    ``indexed=True`` calls ``observe(x, V, dx, k)`` with k the constraint-time
    index: the Python int 0 at t_0 (observed before the loop), an int32 scalar
    1..steps/stride inside it; for tightenings that vary along the trajectory
    (robust.py, ImplicitFilter's ``initial_rows``).
    """
    F = variational_field(f_cl)
    c = check_interpolate(interpolate, steps, stride)
    z0 = (x0, directions)
    F0 = F(z0)
    if not indexed:
        plain = observe
        observe = lambda x, V, dx, k: plain(x, V, dx)  # noqa: E731
    first = jax.tree.map(lambda o: jnp.broadcast_to(o, (c,) + o.shape),
                         observe(x0, directions, F0[0], 0))

    def advance(z, Fz, j):
        if stride > 1:  # unobserved steps between constraint times
            def inner(zf, _):
                z1 = rk_step(F, zf[0], dt, method, k1=zf[1])
                return (z1, F(z1)), None

            z, Fz = jax.lax.scan(inner, (z, Fz), None, length=stride - 1)[0]
        z, Fz, zs, dzs = dense_step(F, z, Fz, c * dt, c, method)
        ks = j * c + jnp.arange(1, c + 1, dtype=jnp.int32)  # constraint-time indices of this step's observations
        return z, Fz, jax.vmap(observe)(zs[0], zs[1], dzs[0], ks)  # observations stacked (c, ...)

    n_adv = steps // (c * stride)
    js = jnp.arange(n_adv, dtype=jnp.int32)
    if reduce is not None and keep:
        def body_k(carry, j):
            z, Fz, acc = carry
            z, Fz, (kept, folded) = advance(z, Fz, j)
            return (z, Fz, reduce(acc, folded)), kept

        (zT, _, acc), kept = jax.lax.scan(body_k, (z0, F0, reduce(None, first[1])), js)
        return (_with_first(first[0], kept), acc), zT
    if reduce is not None:
        def body_r(carry, j):
            z, Fz, acc = carry
            z, Fz, obs = advance(z, Fz, j)
            return (z, Fz, reduce(acc, obs)), None

        (zT, _, acc), _ = jax.lax.scan(body_r, (z0, F0, reduce(None, first)), js)
        return acc, zT

    def body(carry, j):
        z, Fz, obs = advance(*carry, j)
        return (z, Fz), obs

    (zT, _), obs = jax.lax.scan(body, (z0, F0), js)
    return _with_first(first, obs), zT


def _with_first(first, obs):
    """t_0's observation (broadcast on a leading axis) then the loop's (steps, c, ...), as one (N_b + 1, ...) stack."""
    return jax.tree.map(lambda a, b: jnp.concatenate([a[:1], b.reshape((-1,) + b.shape[2:])], 0), first, obs)


def time_to_safety(f_cl: Callable, h_b: Callable, x0, directions, dt: float, steps: int, method: str = "rk4",
                   bisect_iters: int = 40):
    """Rollout with sensitivities and the first crossing of h_b = 0 from below.

    Returns (xs, Vs, hb_k, T_b, reached, x_bar, V_bar, k_star): ``k_star`` is the
    first step index with h_b >= 0 (crossing in (t_{k*-1}, t_{k*}]).
    """
    xs, Vs = rollout(f_cl, x0, directions, dt, steps, method)
    hb = jax.vmap(lambda x: jnp.min(h_b(x)))(xs)
    after = hb[1:] >= 0
    reached = jnp.any(after) & (hb[0] < 0)
    k_star = jnp.argmax(after) + 1  # first index >= 1 with h_b >= 0
    z_prev = (xs[k_star - 1], Vs[k_star - 1])
    F = variational_field(f_cl)

    def g(tau):
        return jnp.min(h_b(rk_step(F, z_prev, tau, method)[0]))

    def body(_, br):
        lo, hi = br
        mid = 0.5 * (lo + hi)
        up = g(mid) >= 0
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

    _, hi = jax.lax.fori_loop(0, bisect_iters, body, (0.0, dt))
    x_bar, V_bar = rk_step(F, z_prev, hi, method)
    T_b = (k_star - 1) * dt + hi
    return xs, Vs, hb, T_b, reached, x_bar, V_bar, k_star
