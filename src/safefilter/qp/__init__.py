"""QP backends for the filters, behind one interface with a status result.

Every filter QP is

    minimize 1/2 u^T H u + c^T u   s.t.   A u >= l,   lb <= u <= ub

tiny and dense (m = 1..12 variables, 10..1000 rows). Backends:

* ``interval`` - exact closed form for one decision variable (the feasible
  set is an interval; the answer is a clip). In JAX: jit/vmap-able, no
  iterations. The default whenever m == 1.
* ``daqp`` - DAQP dual active-set solver, called from the host; the fastest
  bare solve (benchmarks/active_set.py), but a host round trip per call.
* ``active_set`` - exact dual active-set (Goldfarb-Idnani) solver in JAX for
  diagonal H (every filter QP): jit/vmap/scan, certifies infeasibility,
  returns the active set for warm starts (qp/active_set.py). The default for
  m > 3: inside the compiled filter call it beat the host round trip to
  DAQP (benchmarks/multi_input.py), and ``filt.step`` exists.
* ``enumerate`` - exact for m <= 3 by KKT enumeration (qp/enumerate.py): on a
  few rows per round (those most violated, plus the last answer's active
  ones) every candidate active set of at most m rows is solved in closed form
  at once; the dearest dual-feasible one is the optimum; every row is checked
  and rounds repeat a bounded number of times. No iterative solver loop, so
  it vmaps. The default for m = 2, 3 (agrees with quadprog/DAQP to 1e-7,
  tests/test_enumerate.py).
* ``qpax`` - qpax primal-dual interior point in JAX: jit/vmap/GPU for batches.
* ``quadprog`` - Goldfarb-Idnani, host; the independent test oracle.

Every result is checked by the filter against the constraints (residual
test), so "max iterations" or "inaccurate" is never taken as success.
"""

from .core import QPResult, QPStatus, QPBackend
from .base import get_backend, BACKENDS
from .interval import interval_solve, interval_relaxed_solve

__all__ = [
    "QPResult",
    "QPStatus",
    "QPBackend",
    "get_backend",
    "BACKENDS",
    "interval_solve",
    "interval_relaxed_solve",
]
