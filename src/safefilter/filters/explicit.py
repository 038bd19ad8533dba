"""CBF-QP filters for an explicitly known safe set: QP (10) and relaxed QP (11)."""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp
import numpy as np

from ..sets import Set, as_set
from ..systems import ControlAffine
from .base import Assembly, QPFilter, class_k


def _fallback_law(system: ControlAffine, backup):
    if backup is None:
        mid = 0.5 * (system.u_min + system.u_max)
        return lambda x: jnp.asarray(mid)
    return lambda x: system.clip(backup(x))


class ExplicitCBFFilter(QPFilter):
    """min |u - u_des|^2 s.t. L_f h_i + L_g h_i u + alpha(h_i) >= 0 (8), u in U: QP (10).

    ``safety`` must be a control invariant set for the guarantee. On an
    infeasible QP the output is ``backup(x)`` clipped if a backup law is given,
    else the centre of U, and info.status says so.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, *, alpha=1.0, backup=None, qp="auto"):
        self.system = system
        self.safety = as_set(safety, system.n)
        self.alpha = class_k(alpha)
        self._fallback = _fallback_law(system, backup)
        self._init_qp(qp, system.m)

    def _assemble(self, x, u_des):
        s = self.system
        h = self.safety.h(x)
        J = self.safety.jacobian(x)  # (N, n)
        Lf = J @ s.f(x)
        Lg = J @ s.g(x)
        return Assembly(
            H=jnp.eye(s.m), c=-u_des, A=Lg, l=-(Lf + self.alpha(h)),
            lb=jnp.asarray(s.u_min), ub=jnp.asarray(s.u_max),
            u_fallback=self._fallback(x), h_min=jnp.min(h), h_backup_end=jnp.asarray(jnp.inf),
        )


class RelaxedCBFFilter(QPFilter):
    """QP (11): min |u - u_des|^2 + M a^2 s.t. L_f h_i + L_g h_i u + a h_i >= 0, a >= 0, u in U.

    The barrier gain a is a decision variable, so the QP stays feasible
    wherever the sub-tangentiality condition can be met; the chosen gain is
    reported in ``info.slack``. Decision variables: m + 1 (default solver daqp).
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, *, M: float = 100.0,
                 backup=None, qp="auto", a_max: float = 1e6):
        if not np.isfinite(M) or M <= 0:
            raise ValueError(f"relaxation weight M must be positive, got {M}")
        self.system = system
        self.safety = as_set(safety, system.n)
        self.M, self.a_max = float(M), float(a_max)
        self._fallback = _fallback_law(system, backup)
        self._init_qp(qp, system.m + 1)

    def _assemble(self, x, u_des):
        s = self.system
        h = self.safety.h(x)
        J = self.safety.jacobian(x)
        Lf = J @ s.f(x)
        Lg = J @ s.g(x)
        m = s.m
        H = jnp.diag(jnp.concatenate([jnp.ones(m), jnp.full(1, self.M)]))
        return Assembly(
            H=H, c=jnp.concatenate([-u_des, jnp.zeros(1)]),
            A=jnp.concatenate([Lg, h[:, None]], 1), l=-Lf,
            lb=jnp.concatenate([jnp.asarray(s.u_min), jnp.zeros(1)]),
            ub=jnp.concatenate([jnp.asarray(s.u_max), jnp.full(1, self.a_max)]),
            u_fallback=self._fallback(x), h_min=jnp.min(h), h_backup_end=jnp.asarray(jnp.inf),
        )

    def _slack(self, status, slack, z):
        # the barrier gain a chosen by QP (11) is this filter's relaxation
        return jnp.where(status == 0, z[self.system.m], 0.0)
