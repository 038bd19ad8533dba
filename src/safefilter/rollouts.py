"""How the backup trajectory is rolled out: the seam between the backup problem and the flow.

A rollout strategy turns the (parameter-bound) system and backup law into
the closed-loop field f_cl that the filters integrate with its sensitivity
(19), plus an optional set of disturbance vertices:

* ``NominalRollout()`` (default): f_cl = f + g u_b.
* ``ExactClosedLoop(f_cl)``: a closed loop the user knows in closed form
  (e.g. a manipulator under its own computed-torque backup law), checked at
  construction against f + g u_b on sampled states.
* ``DisturbanceVertices(d)``: constant additive disturbances d_j (rows of a
  (V, n) array); the backup flow of x' = f_cl(x) + d_j is rolled out for every
  j under vmap and every constraint must hold for each of them, i.e. at the
  worst vertex. For a disturbance that is constant over the horizon this is
  exact; for time-varying disturbances it is sound only when the closed loop
  is monotone in d (the caller's assumption to check, e.g. issue #15).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .params import bind

Array = jax.Array


class NominalRollout:
    """f_cl = f + g u_b, the closed loop of the model (today's rollout)."""

    vertices: np.ndarray | None = None

    def closed_loop(self, system, backup, p) -> Callable[[Array], Array]:
        return system.closed_loop(backup)

    def check(self, system, backup, f_cl: Callable, states: np.ndarray) -> None:
        """ValueError if ``f_cl`` (from closed_loop) does not fit the bound system; nothing to check here."""

    def __repr__(self):
        return "NominalRollout()"


class ExactClosedLoop(NominalRollout):
    """A user-given closed loop f_cl(x) (or f_cl(x, p)), used instead of f + g u_b.

    It must equal f + g u_b (the filter's constraints linearise f + g u around
    it): checked at construction on sampled states of the safety set to
    ``atol + rtol |f + g u_b|``, ValueError otherwise.
    """

    def __init__(self, f_cl: Callable, *, rtol: float = 1e-8, atol: float = 1e-10):
        if not callable(f_cl):
            raise TypeError("ExactClosedLoop(f_cl): f_cl must be a callable x -> x' (or (x, p) -> x')")
        self.f_cl, self.rtol, self.atol = f_cl, float(rtol), float(atol)

    def closed_loop(self, system, backup, p):
        return bind(self.f_cl, p)

    def check(self, system, backup, f_cl, states: np.ndarray) -> None:
        X = jnp.asarray(states)
        mine = jax.vmap(system.closed_loop(backup))(X)
        try:
            given = jax.vmap(f_cl)(X)
        except Exception as e:
            raise ValueError(f"the exact closed loop failed on states of shape ({system.n},): {e}") from e
        if given.shape != mine.shape:
            raise ValueError(f"the exact closed loop must return shape ({system.n},), got {given.shape[1:]}")
        err = np.asarray(jnp.max(jnp.abs(given - mine) - self.rtol * jnp.abs(mine), axis=1))
        i = int(np.argmax(err))
        if not err[i] <= self.atol:
            raise ValueError(
                f"the exact closed loop differs from f + g u_b at x = {np.round(states[i], 6).tolist()}: "
                f"{np.asarray(given[i]).tolist()} vs {np.asarray(mine[i]).tolist()}")

    def __repr__(self):
        return f"ExactClosedLoop({getattr(self.f_cl, '__name__', self.f_cl)!r})"


class DisturbanceVertices(NominalRollout):
    """Constant additive disturbances d_j (rows of ``d``, shape (V, n)): constraints hold at every vertex."""

    def __init__(self, d, base: NominalRollout | None = None):
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 2 or d.shape[0] < 1:
            raise ValueError(f"disturbance vertices must be an array of shape (V, n), V >= 1, got {d.shape}")
        if not np.all(np.isfinite(d)):
            raise ValueError("disturbance vertices contain NaN or inf")
        self.vertices = d
        self.base = NominalRollout() if base is None else base

    def closed_loop(self, system, backup, p):
        return self.base.closed_loop(system, backup, p)

    def check(self, system, backup, f_cl, states) -> None:
        if self.vertices.shape[1] != system.n:
            raise ValueError(f"disturbance vertices must have n = {system.n} columns, got {self.vertices.shape[1]}")
        self.base.check(system, backup, f_cl, states)

    def __repr__(self):
        return f"DisturbanceVertices({self.vertices.shape[0]} vertices, base={self.base!r})"


def over_vertices(fn: Callable, f_cl: Callable, vertices: np.ndarray | None):
    """fn(f_cl), or fn(x -> f_cl(x) + d_j) for every vertex d_j stacked on a leading axis (vmap)."""
    if vertices is None:
        return fn(f_cl)
    return jax.vmap(lambda d: fn(lambda x: f_cl(x) + d))(jnp.asarray(vertices))


def shifted(system, d: np.ndarray):
    """The system x' = f(x) + d + g(x) u (one disturbance vertex), for construction-time checks."""
    f = system.f
    dj = jnp.asarray(d)
    return system._replace(f=lambda x: f(x) + dj)
