"""Finite-time safety: the time-to-safety filter of paper Sec. IV, eqs. (28)-(35).

The backup set S_b = {h_b >= 0} (one twice-differentiable function) need not
be invariant under u_b: it only has to be *reached*. For x0 outside S_b:

    T_b(x0)   first t with h_b(phi_t(x0)) = 0 (28), event refined by bisection
              on an RK sub-step to dt / 2^bisect_iters;
    x_bar     = phi_{T_b}(x0); Q_bar = D phi_{T_b}(x0) (directions [f0, g0]);
    grad T_b . v = -grad h_b(x_bar) Q_bar v / (grad h_b(x_bar) . f_cl(x_bar))   (31);
    cos~      = grad h_b . f_cl / (|grad h_b| |f_cl|) at x_bar                   (34),
              differentiated through x_bar(x0) (total derivative Q_bar + f_cl grad T_b)
              by forward-mode autodiff: this is where the Hessian of h_b enters;

and the QP (10) is taken over the constraints (35):

    grad h_i(x_k) Q(t_k) f0(u) + alpha(h_i(x_k) - eps_i) >= 0,   t_k <= T_b(x0)  (and at x_bar)
    -grad T_b f0(u) + beta(T - T_b) >= 0
    grad cos~ f0(u) + gamma(cos~ - eps_b) >= 0.

In S_b (T_b = 0) only the current-state safety rows remain: u_des passes
subject to staying in the safety set. Not reached within T, or cos~ < eps_b
(outside C_T, (33)): the backup law, with status FALLBACK_NOT_REACHED /
FALLBACK_TRANSVERSALITY. Theorem 2: from the safe backward reachable set
(32) the state stays safe until it enters S_b, in finite time or never.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..flow import time_to_safety
from ..problem import BackupProblem, UsesBackupProblem
from ..qp import get_backend
from ..rollouts import DisturbanceVertices, NominalRollout
from ..sets import Set
from ..systems import ControlAffine
from .base import Assembly, FilterStatus, QPFilter, _finish, class_k, into_box, prepare


class FiniteTimeExtra(NamedTuple):
    """info.extra of the finite-time filter: the time-to-safety diagnostics."""

    time_to_safety: jax.Array  # T_b(x0) (28); 0 in S_b; +inf if not reached within T
    cos_transversality: jax.Array  # cos~(x0) (34); 1 in S_b
    active_safety: jax.Array  # number of active (35a) rows
    active_time: jax.Array  # (35b) active (bool)
    active_transversality: jax.Array  # (35c) active (bool)
    in_backup_set: jax.Array


class FiniteTimeFilter(UsesBackupProblem, QPFilter):
    """Time-to-safety filter (Sec. IV): keep x in the safe backward reachable set (32).

    Same call contract as the other filters; ``info.extra`` is a
    FiniteTimeExtra. Needs an in-JAX QP backend ('interval' for one input,
    'active_set' or 'qpax' otherwise). ``params``/``param_range`` as for ImplicitFilter;
    ``rollout`` may be an ExactClosedLoop, not disturbance vertices (the event
    time T_b would differ per vertex).

    Call: ``u, info = filt(x, u_des[, params=p])`` with ``x`` shape ``(n,)``,
    ``u_des`` shape ``(m,)``; returns ``u`` shape ``(m,)`` in U and a FilterInfo;
    ``filt.step`` is the pure JAX form.

    Args:
        system: The control-affine system (1).
        safety: Safety set S (4): a Set, or a callable ``h(x) -> (N_s,)``.
        backup: Backup law ``u_b(x) -> (m,)`` (or ``u_b(x, p)``), into U.
        backup_set: Backup set S_b given by ONE twice-differentiable function h_b; it must be
            reached, not invariant.
        horizon: Horizon T within which S_b must be reached, in seconds.
        dt: Rollout step, in seconds; ``horizon / dt`` must be a whole number of steps.
        alpha (float | Callable): Class-K function of the safety rows (35a): a positive gain or a callable. Default 1.0.
        beta (float | Callable): Class-K function of the time-to-safety row (35b). Default 1.0.
        gamma (float | Callable): Class-K function of the transversality row (35c). Default 1.0.
        eps_b: Transversality threshold on cos~ (33), in (0, 1). Default 0.05.
        epsilon (str | float | array_like): Tightening of (35a): ``'theorem1'`` (default), ``'theorem1-lipschitz'``
            or a number /
            ``(N_s,)`` array.
        integrator: ``'rk4'`` (default), ``'heun'`` or ``'euler'``.
        qp (str | QPBackend): ``'auto'`` (interval for m == 1, else active set), or an in-JAX backend name / instance.
        bisect_iters: Bisection steps refining the event time T_b to dt / 2^bisect_iters. Default 40.
        domain (tuple | None): Sampling box ``(lower, upper)`` of two ``(n,)`` arrays; default None: S's bounding box.
        check_backup_set: Sample S_b at construction (it must lie in S). Default True.
        params (Any): Example pytree of per-call parameters; default None: none.
        param_range (tuple | None): ``(lower, upper)`` pytrees bounding the parameters; default None.
        rollout: NominalRollout (default) or ExactClosedLoop.

    Raises:
        ValueError: ``eps_b`` not in (0, 1); ``rollout`` is DisturbanceVertices; S_b has more than one
            function; a host (not in-JAX) QP backend; or an invalid class-K gain, integrator or domain.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, backup: Callable, backup_set: Set | Callable,
                 horizon: float, dt: float, *, alpha=1.0, beta=1.0, gamma=1.0, eps_b: float = 0.05,
                 epsilon="theorem1", integrator: str = "rk4", qp="auto", bisect_iters: int = 40, domain=None,
                 check_backup_set: bool = True, params=None, param_range=None,
                 rollout: NominalRollout | None = None):
        if not (0 < eps_b < 1):
            raise ValueError(f"eps_b must be in (0, 1), got {eps_b}")
        self.alpha, self.beta, self.gamma = class_k(alpha), class_k(beta), class_k(gamma)
        self.eps_b = float(eps_b)
        self.bisect_iters = int(bisect_iters)
        if isinstance(rollout, DisturbanceVertices):
            raise ValueError("FiniteTimeFilter does not take disturbance vertices (the time to safety differs per "
                             "vertex); use ImplicitFilter or BlendingFilter, or rollout=ExactClosedLoop(...)")
        self.problem = BackupProblem(system, safety, backup, backup_set, horizon, dt, integrator=integrator,
                                     domain=domain, check_backup_set=check_backup_set, params=params,
                                     param_range=param_range, rollout=rollout,
                                     invariant=False)  # S_b only has to be reached (Sec. IV)
        self.param_spec = self.problem.params
        if self.problem.samples()[0].backup_set.num_constraints != 1:
            raise ValueError("the finite-time filter needs a backup set given by ONE function h_b (Sec. IV-A)")
        self.margins = self.problem.margins(epsilon, self.dt)
        self.epsilon = self.margins.eps
        if qp == "auto":  # the event and transversality rows need the QP inside the compiled call
            qp = "interval" if system.m == 1 else "active_set"
        if not get_backend(qp, system.m).in_jax:
            raise ValueError("FiniteTimeFilter needs an in-JAX QP backend: qp='interval' (m = 1), 'active_set' or 'qpax'")
        self._init_qp(qp, system.m)

    def _assemble(self, x0, u_des, p=None):
        pb = self.problem.bind(p)
        s, f_cl = pb.system, pb.f_cl
        m = s.m
        f0, g0 = s.f(x0), s.g(x0)
        D = jnp.concatenate([f0[:, None], g0], 1)  # (n, 1 + m)
        h_b = pb.backup_set.h

        def cos(y):
            gh = jax.grad(lambda z: jnp.min(h_b(z)))(y)
            fy = f_cl(y)
            return jnp.sum(gh * fy) / (jnp.linalg.norm(gh) * jnp.linalg.norm(fy) + 1e-300)

        xs, Vs, hb, T_b, reached, x_bar, V_bar, k_star = time_to_safety(
            f_cl, h_b, x0, D, self.dt, self.steps, self.integrator, self.bisect_iters)
        in_bs = hb[0] >= 0
        # (35a): safety rows at the rollout steps before the event, and at x_bar
        X = jnp.concatenate([xs, x_bar[None]])
        V = jnp.concatenate([Vs, V_bar[None]])
        k = jnp.arange(self.steps + 2)
        use = jnp.where(in_bs, k == 0, (k < k_star) | (k == self.steps + 1))
        h = jax.vmap(pb.safety.h)(X)  # (K, N_s)
        J = jax.vmap(pb.safety.jacobian)(X)
        dh = jnp.sum(J[:, :, :, None] * V[:, None, :, :], axis=2)  # (K, N_s, 1 + m)
        a_s = jnp.where(use[:, None, None], dh[:, :, 1:], 0.0).reshape(-1, m)
        l_s = jnp.where(use[:, None], -(dh[:, :, 0] + self.alpha(h - self.epsilon)), -1.0).reshape(-1)
        # (35b): time to safety. grad T_b . [f0, g0] (31)
        ghb = jax.grad(lambda z: jnp.min(h_b(z)))(x_bar)
        f_bar = f_cl(x_bar)
        tb = -(ghb @ V_bar) / jnp.sum(ghb * f_bar)  # (1 + m,)
        # (35c): d cos~ along the total derivative of x_bar: Q_bar v + f_cl(x_bar) (grad T_b . v)
        W = V_bar + f_bar[:, None] * tb[None, :]
        cos_val, dcos = jax.vmap(lambda w: jax.jvp(cos, (x_bar,), (w,)), in_axes=1, out_axes=(None, 0))(W)
        active_ft = ~in_bs & reached
        a_t = jnp.where(active_ft, -tb[1:], 0.0)
        l_t = jnp.where(active_ft, tb[0] - self.beta(self.horizon - T_b), -1.0)
        a_c = jnp.where(active_ft, dcos[1:], 0.0)
        l_c = jnp.where(active_ft, -(dcos[0] + self.gamma(cos_val - self.eps_b)), -1.0)
        A = jnp.concatenate([a_s, a_t[None], a_c[None]], 0)
        l = jnp.concatenate([l_s, l_t[None], l_c[None]])
        h_min = jnp.min(jnp.where(use[:, None], h, jnp.inf))
        hb_end = jnp.where(in_bs, hb[0], jnp.where(reached, jnp.min(h_b(x_bar)), hb[-1]))
        extra = (jnp.where(in_bs, 0.0, jnp.where(reached, T_b, jnp.inf)), jnp.where(active_ft, cos_val, 1.0),
                 in_bs, reached, hb_end)
        # every state the certificate uses (up to the event; all of them when not reached) must be finite
        states_used = jnp.where(in_bs, k[:-1] == 0, jnp.where(reached, k[:-1] < k_star, True))
        finite = (jnp.all(jnp.isfinite(xs) | ~states_used[:, None]) & jnp.all(jnp.isfinite(hb) | ~states_used)
                  & (in_bs | ~reached | (jnp.all(jnp.isfinite(x_bar)) & jnp.all(jnp.isfinite(V_bar))
                                         & jnp.all(jnp.isfinite(tb)) & jnp.isfinite(cos_val)
                                         & jnp.all(jnp.isfinite(dcos)))))
        ub0 = pb.backup(x0)
        return Assembly(H=jnp.eye(m), c=-u_des, A=A, l=l, lb=jnp.asarray(s.u_min), ub=jnp.asarray(s.u_max),
                        u_fallback=s.clip(ub0), h_min=h_min, h_backup_end=extra[4],
                        finite=finite & jnp.all(jnp.isfinite(ub0))), extra

    def _step(self, x0, u_des, p=None):
        asm, (T_b, cos_val, in_bs, reached, hb_end) = self._assemble(x0, u_des, p)
        prep = prepare(asm, self.system.m)
        asm = prep.asm
        sol = self.qp.solve(asm.H, asm.c, asm.A, asm.l, asm.lb, asm.ub)
        u, status, slack, n_active, _ = _finish(jnp, prep, sol.u, sol.status, self.system.m)
        nonfinite = ~asm.finite | (status == FilterStatus.FALLBACK_NONFINITE)  # data fault first: it says the most
        not_reached = ~in_bs & ~reached
        lost = ~in_bs & reached & ~(cos_val >= self.eps_b)
        status = jnp.where(not_reached, FilterStatus.FALLBACK_NOT_REACHED,
                           jnp.where(lost, FilterStatus.FALLBACK_TRANSVERSALITY, status))
        status = jnp.where(nonfinite, FilterStatus.FALLBACK_NONFINITE, status)
        u = jnp.where(not_reached | lost | nonfinite, into_box(jnp, asm.u_fallback, asm.lb, asm.ub), u)
        resid = jnp.abs(asm.l - jnp.sum(asm.A * u, axis=1)) <= 1e-6
        n_rows = asm.A.shape[0] - 2
        extra = FiniteTimeExtra(
            time_to_safety=T_b, cos_transversality=cos_val, active_safety=jnp.sum(resid[:n_rows]).astype(jnp.int32),
            active_time=resid[n_rows], active_transversality=resid[n_rows + 1], in_backup_set=in_bs)
        return u, self._info(jnp, asm._replace(h_backup_end=hb_end), status, slack, n_active, sol.iterations, extra)
