"""The QP backend interface: status codes, the result record, the backend base class."""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax

Array = jax.Array


class QPStatus(enum.IntEnum):
    SOLVED = 0
    INFEASIBLE = 1
    FAILED = 2  # max iterations, numerical trouble, solver error


class QPResult(NamedTuple):
    u: Array  # (m,)
    status: Array  # int, a QPStatus
    iterations: Array  # int


class QPBackend:
    """A QP solver. ``in_jax`` backends are traceable (jit/vmap); others run on the host."""

    name: str = "?"
    in_jax: bool = False

    def solve(self, H, c, A, l, lb, ub) -> QPResult:  # pragma: no cover - abstract
        raise NotImplementedError

    def __repr__(self):
        return f"<QP backend {self.name}>"
