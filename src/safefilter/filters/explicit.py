"""CBF-QP filters for an explicitly known safe set: QP (10) and relaxed QP (11)."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..params import bind, param_spec, require_params
from ..sets import Set, as_set
from ..systems import ControlAffine
from .base import Assembly, QPFilter, class_k


class RelaxedCBFExtra(NamedTuple):
    """info.extra of the relaxed CBF filter (11)."""

    barrier_gain: jax.Array  # the gain a chosen by QP (11) (0 under fallback)


def _fallback(system: ControlAffine, backup, x, p):
    """u_b(x) clipped into U, or the centre of U without a backup law."""
    if backup is None:
        return jnp.asarray(0.5 * (system.u_min + system.u_max))
    return system.clip(bind(backup, p)(x))


class _ExplicitBase(QPFilter):
    """What both CBF-QP filters share: the set, the per-call parameters, the Lie derivatives at x."""

    def _setup(self, system: ControlAffine, safety, backup, params) -> None:
        self.system = system
        self.safety = as_set(safety, system.n)
        self.backup = backup
        self.param_spec = param_spec(params)
        require_params({"the system": system, "the safety set": self.safety, "the backup law": backup},
                       self.param_spec)
        if self.param_spec is not None:  # shapes of the parametric parts, for the example
            bind(system, self.param_spec.example).check()
            self.safety.bind(self.param_spec.example).num_constraints

    def _lie(self, x, p):
        """(h, L_f h, L_g h) at x for parameters p."""
        s, safety = bind(self.system, p), self.safety.bind(p)
        h, J = safety.h(x), safety.jacobian(x)  # (N,), (N, n)
        return h, J @ s.f(x), J @ s.g(x)


class ExplicitCBFFilter(_ExplicitBase):
    """min |u - u_des|^2 s.t. L_f h_i + L_g h_i u + alpha(h_i) >= 0 (8), u in U: QP (10).

    ``safety`` must be a control invariant set for the guarantee. On an
    infeasible QP the output is ``backup(x)`` clipped if a backup law is given,
    else the centre of U, and info.status says so.

    Call: ``u, info = filt(x, u_des[, params=p])`` with ``x`` shape ``(n,)``,
    ``u_des`` shape ``(m,)``; returns ``u`` shape ``(m,)`` in U and a FilterInfo
    (h_min = min_i h_i(x), h_backup_end = inf); ValueError on bad shapes or
    NaN/inf. ``filt.step`` is the pure JAX form (None with a host QP backend).

    Args:
        system: The control-affine system (1).
        safety: Safety set: a Set, or a callable ``h(x) -> (N,)``; control invariant for the guarantee.
        alpha (float | Callable): Extended class-K function of (8): a positive gain (``alpha * h``) or a callable.
            Default 1.0.
        backup (Callable | None): Optional fallback law ``u_b(x) -> (m,)`` (or ``u_b(x, p)``), clipped into U;
            default None: the centre of U.
        qp (str | QPBackend): QP backend name (``'auto'``: interval for m == 1, else active set) or a QPBackend
            instance.
        params (Any): Example pytree of per-call parameters; default None: none.

    Raises:
        ValueError: Invalid ``alpha`` or ``qp``, or parameter/shape mismatches of the parametric parts.
        TypeError: ``safety`` is neither a Set nor callable.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, *, alpha=1.0, backup=None, qp="auto",
                 params=None):
        self._setup(system, safety, backup, params)
        self.alpha = class_k(alpha)
        self._init_qp(qp, system.m)

    def _assemble(self, x, u_des, p=None):
        s = self.system
        h, Lf, Lg = self._lie(x, p)
        return Assembly(
            H=jnp.eye(s.m), c=-u_des, A=Lg, l=-(Lf + self.alpha(h)),
            lb=jnp.asarray(s.u_min), ub=jnp.asarray(s.u_max),
            u_fallback=_fallback(s, self.backup, x, p), h_min=jnp.min(h), h_backup_end=jnp.asarray(jnp.inf),
        )


class RelaxedCBFFilter(_ExplicitBase):
    """QP (11): min |u - u_des|^2 + M a^2 s.t. L_f h_i + L_g h_i u + a h_i >= 0, a >= 0, u in U.

    The barrier gain a is a decision variable, so the QP stays feasible
    wherever the sub-tangentiality condition can be met; the chosen gain is
    reported in ``info.extra.barrier_gain`` (info.slack stays 0: the rows of
    (11) hold exactly). Decision variables: m + 1 (``qp='auto'``: the in-JAX active-set method).

    Call contract as ExplicitCBFFilter: ``u, info = filt(x, u_des)``, ``u``
    shape ``(m,)``, ``info.extra`` a RelaxedCBFExtra.

    Args:
        system: The control-affine system (1).
        safety: Safety set: a Set, or a callable ``h(x) -> (N,)``.
        M: Positive weight of the gain term M a^2. Default 100.0.
        backup (Callable | None): Optional fallback law ``u_b(x) -> (m,)``, clipped into U; default None: the centre
            of U.
        qp (str | QPBackend): QP backend name or QPBackend instance (for m + 1 decision variables). Default
            ``'auto'``: ``'active_set'``.
        a_max: Upper bound of the barrier gain a. Default 1e6.
        params (Any): Example pytree of per-call parameters; default None: none.

    Raises:
        ValueError: ``M`` is not positive and finite, or ``qp`` is invalid.
        TypeError: ``safety`` is neither a Set nor callable.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, *, M: float = 100.0,
                 backup=None, qp="auto", a_max: float = 1e6, params=None):
        if not np.isfinite(M) or M <= 0:
            raise ValueError(f"relaxation weight M must be positive, got {M}")
        self._setup(system, safety, backup, params)
        self.M, self.a_max = float(M), float(a_max)
        self._init_qp(qp, system.m + 1)

    def _assemble(self, x, u_des, p=None):
        s = self.system
        h, Lf, Lg = self._lie(x, p)
        m = s.m
        H = jnp.diag(jnp.concatenate([jnp.ones(m), jnp.full(1, self.M)]))
        return Assembly(
            H=H, c=jnp.concatenate([-u_des, jnp.zeros(1)]),
            A=jnp.concatenate([Lg, h[:, None]], 1), l=-Lf,
            lb=jnp.concatenate([jnp.asarray(s.u_min), jnp.zeros(1)]),
            ub=jnp.concatenate([jnp.asarray(s.u_max), jnp.full(1, self.a_max)]),
            u_fallback=_fallback(s, self.backup, x, p), h_min=jnp.min(h), h_backup_end=jnp.asarray(jnp.inf),
        )

    def _extra(self, xp, status, z):
        return RelaxedCBFExtra(xp.where(status == 0, z[self.system.m], 0.0))
