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
  ``DisturbanceVertices(w, matrix=E)``: the disturbance enters through a
  state-dependent matrix, x' = f_cl(x) + E(x) w_j (rows w_j of a (V, k)
  array; E(x) of shape (n, k)), e.g. a torque on a rigid body, E = [0; M^-1].
  ``DisturbanceVertices(theta, term=F)``: a term not linear in the vertex,
  x' = f_cl(x) + F(x, theta_j) (rows theta_j of a (V, k) array), e.g. the
  plant at a corner of a parameter box minus the model (robust.parameter_vertices):
  under the vmap over the vertices every vertex evaluates its own term once,
  where E(x) d_j would build all V columns of E for every vertex.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .params import bind

Array = jax.Array


class NominalRollout:
    """f_cl = f + g u_b, the closed loop of the model (today's rollout). Takes no arguments."""

    vertices: np.ndarray | None = None

    def closed_loop(self, system, backup, p) -> Callable[[Array], Array]:
        """The closed-loop field the filters roll out.

        Args:
            system (ControlAffine): The (parameter-bound) system.
            backup (Callable): The (parameter-bound) backup law ``u_b(x) -> (m,)``.
            p (Any): Per-call parameters, or None.

        Returns:
            ``f_cl(x) -> (n,)`` for states of shape ``(n,)``.
        """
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

    Args:
        f_cl: ``f_cl(x) -> (n,)`` (or ``f_cl(x, p)``) in ``jax.numpy``, in state units per second.
        rtol: Relative tolerance of the construction check. Default 1e-8.
        atol: Absolute tolerance of the construction check. Default 1e-10.

    Raises:
        TypeError: ``f_cl`` is not callable.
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


class VertexTerm:
    """A disturbance term F(x, d) -> (n,) of a vertex d, not necessarily linear in d (the ``term=`` of
    DisturbanceVertices). It travels in the rollout's ``matrix`` slot; ``_push`` calls it with the vertex.

    Args:
        fn: ``F(x (n,), d (k,)) -> (n,)`` in ``jax.numpy``, in state units per second.

    Raises:
        TypeError: ``fn`` is not callable.
    """

    def __init__(self, fn: Callable):
        if not callable(fn):
            raise TypeError("DisturbanceVertices(term=F): F must be a callable (x, d) -> (n,) array")
        self.fn = fn

    def __call__(self, x, d):
        return self.fn(x, d)

    def __repr__(self):
        return f"VertexTerm({getattr(self.fn, '__name__', self.fn)!r})"


class DisturbanceVertices(NominalRollout):
    """Constant disturbances d_j (rows of ``d``): constraints hold at every vertex.

    Without ``matrix`` d has shape (V, n) and is added to the closed loop; with
    ``matrix`` = E, a callable x -> (n, k), d has shape (V, k) and the vertex
    fields are f_cl(x) + E(x) d_j; with ``term`` = F, a callable (x, d) -> (n,), d has shape (V, k) and
    the vertex fields are f_cl(x) + F(x, d_j) (one evaluation of F per vertex under the vmap).

    Args:
        d (array_like): Vertices, shape ``(V, n)`` (or ``(V, k)`` with ``matrix``), V >= 1, finite,
            in state units per second (or the units of w).
        base: The rollout the disturbances are added to; default None: NominalRollout().
        matrix: Optional ``E(x) -> (n, k)``; default None: d is added directly.
        term: Optional ``F(x, d) -> (n,)``, instead of ``matrix``; default None.

    Raises:
        ValueError: ``d`` is not 2-D with V >= 1 rows, or contains NaN/inf; (at filter construction)
            its columns do not match n or E(x)'s shape.
        TypeError: ``matrix`` or ``term`` is given but not callable.
        ValueError: both ``matrix`` and ``term`` are given.
    """

    def __init__(self, d, base: NominalRollout | None = None, *, matrix: Callable | None = None,
                 term: Callable | None = None):
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 2 or d.shape[0] < 1:
            raise ValueError(f"disturbance vertices must be an array of shape (V, n) (or (V, k) with matrix), "
                             f"V >= 1, got {d.shape}")
        if not np.all(np.isfinite(d)):
            raise ValueError("disturbance vertices contain NaN or inf")
        if matrix is not None and not callable(matrix):
            raise TypeError("DisturbanceVertices(matrix=E): E must be a callable x -> (n, k) array")
        if term is not None:
            if matrix is not None:
                raise ValueError("DisturbanceVertices: give matrix=E or term=F, not both")
            matrix = term if isinstance(term, VertexTerm) else VertexTerm(term)
        self.vertices = d
        self.matrix = matrix
        self.base = NominalRollout() if base is None else base

    def closed_loop(self, system, backup, p):
        return self.base.closed_loop(system, backup, p)

    def check(self, system, backup, f_cl, states) -> None:
        k = self.vertices.shape[1]
        if self.matrix is None and k != system.n:
            raise ValueError(f"disturbance vertices must have n = {system.n} columns, got {k}")
        if isinstance(self.matrix, VertexTerm):
            spec = jax.ShapeDtypeStruct((system.n,), jnp.float64), jax.ShapeDtypeStruct((k,), jnp.float64)
            try:
                shape = jax.eval_shape(self.matrix, *spec).shape
            except Exception as e:
                raise ValueError(f"the vertex term F(x, d) failed on a state of shape ({system.n},) and a vertex of "
                                 f"shape ({k},): {e}") from e
            if shape != (system.n,):
                raise ValueError(f"the vertex term F(x, d) must return shape ({system.n},), got {shape}")
        elif self.matrix is not None:
            try:
                shape = jax.eval_shape(self.matrix, jax.ShapeDtypeStruct((system.n,), jnp.float64)).shape
            except Exception as e:
                raise ValueError(f"the disturbance matrix E(x) failed on a state of shape ({system.n},): {e}") from e
            if shape != (system.n, k):
                raise ValueError(f"the disturbance matrix E(x) must have shape (n, k) = ({system.n}, {k}) "
                                 f"(k from the vertices), got {shape}")
        self.base.check(system, backup, f_cl, states)

    def __repr__(self):
        via = ("" if self.matrix is None else ", through a term F(x, d)" if isinstance(self.matrix, VertexTerm)
               else ", through a matrix E(x)")
        return f"DisturbanceVertices({self.vertices.shape[0]} vertices{via}, base={self.base!r})"


def _push(matrix: Callable | None, x, d):
    """The disturbance's term in x': d itself, E(x) d, or F(x, d) (a VertexTerm)."""
    if isinstance(matrix, VertexTerm):
        return matrix(x, d)
    return d if matrix is None else jnp.sum(matrix(x) * d, axis=-1)


def vertex_field(f_cl: Callable, d, matrix: Callable | None = None) -> Callable:
    """x -> f_cl(x) + d (or f_cl(x) + E(x) d): the closed loop at one disturbance vertex."""
    return lambda x: f_cl(x) + _push(matrix, x, d)


def over_vertices(fn: Callable, f_cl: Callable, vertices: np.ndarray | None, matrix: Callable | None = None):
    """fn(f_cl), or fn(x -> f_cl(x) + d_j) (or + E(x) d_j) for every vertex d_j stacked on a leading axis (vmap).

    Args:
        fn: Maps a closed-loop field ``x (n,) -> (n,)`` to a pytree of arrays.
        f_cl: The closed-loop field.
        vertices: Disturbance vertices, shape ``(V, n)`` (or ``(V, k)`` with ``matrix``), or None.
        matrix: Optional ``E(x) -> (n, k)``; default None.

    Returns:
        (Any): ``fn(f_cl)`` without vertices, else its outputs stacked along a leading axis of size V.
    """
    if vertices is None:
        return fn(f_cl)
    return jax.vmap(lambda d: fn(vertex_field(f_cl, d, matrix)))(jnp.asarray(vertices))


def shifted(system, d: np.ndarray, matrix: Callable | None = None):
    """The system x' = f(x) + d + g(x) u (or f(x) + E(x) d + g(x) u): one disturbance vertex, for checks.

    Args:
        system (ControlAffine): The system.
        d: One disturbance vertex, shape ``(n,)`` (or ``(k,)`` with ``matrix``).
        matrix: Optional ``E(x) -> (n, k)``; default None.

    Returns:
        (ControlAffine): The shifted system.
    """
    f = system.f
    dj = jnp.asarray(d)
    return system._replace(f=lambda x: f(x) + _push(matrix, x, dj))
