"""The QP backend interface: status codes, the result record, the backend base class."""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax

Array = jax.Array


class QPStatus(enum.IntEnum):
    """What a backend says of its answer; the filter checks the answer against every row anyway."""

    SOLVED = 0
    INFEASIBLE = 1
    FAILED = 2  # max iterations, numerical trouble, solver error


class QPResult(NamedTuple):
    """A backend's answer: the minimiser u (d,), a QPStatus and the iteration count."""

    u: Array  # (m,)
    status: Array  # int, a QPStatus
    iterations: Array  # int


class QPBackend:
    """A QP solver. ``in_jax`` backends are traceable (jit/vmap); others run on the host."""

    name: str = "?"
    in_jax: bool = False
    fixed_cost: bool = False  # in JAX without data-dependent loops: the same cost at every call

    def solve(self, H, c, A, l, lb, ub) -> QPResult:  # pragma: no cover - abstract
        """Solve min 1/2 z^T H z + c^T z s.t. A z >= l, lb <= z <= ub.

        Args:
            H (Array): (d, d) positive definite (diagonal for every filter QP).
            c (Array): (d,) linear term.
            A (Array): (p, d) constraint rows.
            l (Array): (p,) lower bounds of A z (-inf: no bound).
            lb (Array): (d,) lower bounds of z.
            ub (Array): (d,) upper bounds of z.

        Returns:
            QPResult: z of shape (d,), a QPStatus and the iterations; NumPy for host backends,
            traced JAX values for ``in_jax`` ones.
        """
        raise NotImplementedError

    def __repr__(self):
        return f"<QP backend {self.name}>"
