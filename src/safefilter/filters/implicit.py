"""The implicit (backup-set) safety filter, paper Sec. III-B, constraints (21)."""

from __future__ import annotations

import numbers
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..analysis import Margins, _steps, check_domain, integration_error, sample_set, theorem1_margins
from ..flow import INTEGRATORS, check_interpolate, rollout_observe
from ..qp import interval_relaxed_solve
from ..sets import Box, Set, as_set
from ..systems import ControlAffine, matvec
from .base import Assembly, FilterStatus, QPFilter, class_k, into_box


def _check_backup_law(system: ControlAffine, backup, safety: Set, domain) -> None:
    if not callable(backup):
        raise TypeError("backup must be a callable x -> u (e.g. LinearBackup(K).saturated(system))")
    try:
        shape = jax.eval_shape(backup, jax.ShapeDtypeStruct((system.n,), jnp.float64)).shape
    except Exception as e:
        raise ValueError(f"backup law failed on a state of shape ({system.n},): {e}") from e
    if shape != (system.m,):
        raise ValueError(f"backup law must return shape ({system.m},), got {shape}")
    X = sample_set(safety, 2000, domain=domain, seed=7)
    U = np.asarray(jax.vmap(backup)(jnp.asarray(X)))
    if not np.all(np.isfinite(U)):
        raise ValueError("backup law returned NaN/inf on states of the safety set")
    if np.any(U < system.u_min - 1e-9) or np.any(U > system.u_max + 1e-9):
        raise ValueError(
            "backup law leaves the input box U on states of the safety set; the implicit filter "
            "needs a smooth law into U (Assumption 2): wrap it with safefilter.saturate(law, system) "
            "or use LinearBackup(...).saturated(system)"
        )
    kink = _slope_jump(backup, X)
    if kink is not None:
        warnings.warn(
            f"the backup law is not smooth: its slope jumps by about {kink[0]:.3g} near x = "
            f"{np.round(kink[1], 4).tolist()} (a hard clip or a ReLU?). The sensitivity ODE (19) and the "
            "Theorem 1 margins assume a smooth (C^1) law: use safefilter.saturate(law, system) or "
            "LinearBackup(...).saturated(system)", UserWarning, stacklevel=4)


def _slope_jump(law, X: np.ndarray, lines: int = 64, points: int = 257, refine: int = 8, seed: int = 11):
    """Largest slope jump of ``law`` found along random lines through the samples X, or None if smooth.

    Second differences |u(s+h) - 2u(s) + u(s-h)| / h^2 converge for a C^2 law
    as h shrinks, but grow like 1/h across a kink (a hard clip): the line's
    worst point is re-sampled ``refine`` times finer, and a ratio above half
    of ``refine`` marks a kink. Returns (jump, state) for the worst line.
    """
    rng = np.random.default_rng(seed)
    span = X.max(0) - X.min(0)
    starts = X[rng.integers(0, len(X), lines)]
    dirs = rng.standard_normal((lines, X.shape[1])) * span
    s = np.linspace(-0.5, 0.5, points)
    h = s[1] - s[0]
    ev = jax.jit(jax.vmap(jax.vmap(law)))

    def curvature(S, step):  # (L, K) line parameters -> (L, K - 2) max second difference over inputs
        U = np.asarray(ev(jnp.asarray(starts[:, None, :] + S[:, :, None] * dirs[:, None, :])))
        return np.max(np.abs(U[:, 2:] - 2 * U[:, 1:-1] + U[:, :-2]), axis=-1) / step**2, np.ptp(U)

    coarse, u_range = curvature(np.broadcast_to(s, (lines, points)), h)
    worst = s[1:-1][np.argmax(coarse, axis=1)]
    fine_s = worst[:, None] + np.linspace(-2 * h, 2 * h, 4 * refine + 1)[None]
    fine = curvature(fine_s, h / refine)[0]
    ratio = fine.max(1) / np.maximum(coarse.max(1), 1e-300)
    jump = fine.max(1) * h / refine  # ~ the slope change across the kink, per unit of the line parameter
    kinked = (ratio > refine / 2) & (jump > 1e-3 * max(u_range, 1e-9))
    if not kinked.any():
        return None
    i = int(np.argmax(np.where(kinked, jump, -np.inf)))
    j = int(np.argmax(fine[i])) + 1
    return float(jump[i] / np.linalg.norm(dirs[i])), starts[i] + fine_s[i, j] * dirs[i]


def _check_backup_set(backup_set: Set, safety: Set, n: int, domain=None) -> None:
    """Error if no sampled point lies in both sets (S_b must sit inside the safety set)."""
    (blo, bhi), (slo, shi) = backup_set.bounds(), safety.bounds()
    lo, hi = np.maximum(blo, slo), np.minimum(bhi, shi)
    if domain is not None:
        lo, hi = np.maximum(lo, domain[0]), np.minimum(hi, domain[1])
    # unbounded directions: sample a window of +-10 around what is bounded
    lo = np.where(np.isfinite(lo), lo, np.minimum(hi, 0.0) - 10.0)
    hi = np.where(np.isfinite(hi), hi, np.maximum(lo, 0.0) + 10.0)
    if np.any(lo > hi):
        raise ValueError("the backup set does not intersect the safety set (their bounding boxes are disjoint)")
    rng = np.random.default_rng(3)
    pts = [0.5 * (lo + hi), lo + (hi - lo) * rng.random((4096, n))]
    X = jnp.asarray(np.vstack([np.atleast_2d(p) for p in pts]))
    both = jax.vmap(lambda x: (jnp.min(backup_set.h(x)) >= 0) & (jnp.min(safety.h(x)) >= 0))(X)
    if not bool(jnp.any(both)):
        raise ValueError(
            "the backup set does not intersect the safety set (no sampled state lies in both); "
            "the backup set must be a subset of the safety set"
        )


def _check_backup_set_sound(system: ControlAffine, backup, backup_set: Set, safety: Set, horizon: float, dt: float,
                            domain, invariant: bool) -> None:
    """ValueError unless sampled points of S_b (boundary included) lie in the safety set and, with
    ``invariant``, rollouts of u_b from them stay in S_b over the horizon (backup.check_backup_set_invariance)."""
    from ..backup import check_backup_set_in_safety, check_backup_set_invariance

    opt_out = " (check_backup_set=False skips this check, if you know better)"
    cont = check_backup_set_in_safety(backup_set, safety, domain=domain)
    if not cont.inside:
        raise ValueError(
            f"the backup set reaches outside the safety set: at x = {np.round(cont.worst_state, 6).tolist()} "
            f"of S_b, min_i h_i = {cont.min_h:.3g} < 0; the backup set must be a subset of the safety set{opt_out}")
    if invariant:
        rep = check_backup_set_invariance(system, backup, backup_set, horizon, min(dt, 0.01), domain=domain)
        if not rep.invariant:
            raise ValueError(
                f"the backup set is not forward invariant under the backup law: the rollout from "
                f"x = {np.round(rep.worst_state, 6).tolist()} reaches h_b = {rep.min_hb:.3g} < 0 at "
                f"t = {rep.worst_time:g} s ({rep}){opt_out}")


def setup_backup_problem(filt, system: ControlAffine, safety, backup, backup_set, horizon: float, dt: float,
                         integrator: str, domain, check_backup_set: bool = True, invariant: bool = True) -> None:
    """Validate and store what every backup-rollout filter needs (implicit, finite-time, blending).

    ``check_backup_set``: sample S_b and refuse it unless it lies in the safety
    set and (``invariant``; not for the finite-time filter, whose S_b need only
    be reached) is forward invariant under the backup law over the horizon.
    """
    filt.system = system
    filt.safety = as_set(safety, system.n)
    filt.backup_set = as_set(backup_set, system.n)
    filt.backup = backup
    filt.steps = _steps(horizon, dt)
    filt.horizon, filt.dt = float(horizon), float(dt)
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; choose one of {INTEGRATORS}")
    filt.integrator = integrator
    domain = check_domain(filt.safety, domain)
    _check_backup_law(system, backup, filt.safety, domain)
    _check_backup_set(filt.backup_set, filt.safety, system.n, domain)
    if check_backup_set:
        _check_backup_set_sound(system, backup, filt.backup_set, filt.safety, filt.horizon, filt.dt, domain, invariant)
    filt._f_cl = system.closed_loop(backup)


def tightening(system: ControlAffine, safety: Set, backup, epsilon, eta: float, domain) -> Margins:
    """epsilon = 'theorem1' (rate bound), 'theorem1-lipschitz' (paper's bound), or given numbers."""
    n_s = safety.num_constraints
    if isinstance(epsilon, str):
        if epsilon not in ("theorem1", "theorem1-lipschitz"):
            raise ValueError(
                f"epsilon must be 'theorem1', 'theorem1-lipschitz', a number or an array, got {epsilon!r}")
        kind = "rate" if epsilon == "theorem1" else "lipschitz"
        return theorem1_margins(system, safety, backup, eta, kind=kind, domain=domain)
    eps = np.asarray(epsilon, dtype=np.float64)
    if eps.shape not in ((), (1,), (n_s,)):
        raise ValueError(f"epsilon must be a number or one value per safety function ({n_s} of them), "
                         f"got shape {eps.shape}")
    eps = np.broadcast_to(eps, (n_s,)).copy()
    if np.any(eps < 0) or not np.all(np.isfinite(eps)):
        raise ValueError(f"epsilon must be finite and >= 0, got {epsilon}")
    return Margins(eps, np.full(n_s, np.nan), float("nan"), eta, False, 0)


def _interval_rows(obs):
    """Rows a u >= l of one input as elementwise bounds (h, lo, hi, bad), each shaped like l.

    The feasible set of a one-input QP is the interval [max lo, min hi]; rows
    with a ~ 0 are either always satisfied (l <= 0) or make it empty (bad > 0).
    """
    h, a, l = obs
    a = a[..., 0]
    tiny = jnp.abs(a) <= 1e-12
    ratio = l / jnp.where(tiny, 1.0, a)
    lo = jnp.where((a > 0) & ~tiny, ratio, -jnp.inf)
    hi = jnp.where((a < 0) & ~tiny, ratio, jnp.inf)
    bad = jnp.where(tiny, jnp.maximum(l - 1e-12 * (1.0 + jnp.abs(l)), 0.0), 0.0)
    # a non-finite row is not "no constraint": it marks the whole QP (NaN survives the max-fold)
    bad = jnp.where(jnp.isfinite(h) & jnp.isfinite(a) & jnp.isfinite(l), bad, jnp.nan)
    return h, lo, hi, bad


def _paired_interval_rows(h_lo, h_hi, a, l_lo, l_hi):
    """_interval_rows for row pairs with opposite gradients (both bounds of a box coordinate), one division each.

    Rows a u >= l_lo and -a u >= l_hi: for a > 0 they bound u below by l_lo / a
    and above by -l_hi / a; for a < 0 the other way round.
    """
    tiny = jnp.abs(a) <= 1e-12
    r = 1.0 / jnp.where(tiny, 1.0, a)
    p1, p2 = l_lo * r, -l_hi * r
    pos = a > 0
    lo = jnp.where(tiny, -jnp.inf, jnp.where(pos, p1, p2))
    hi = jnp.where(tiny, jnp.inf, jnp.where(pos, p2, p1))
    worst = jnp.maximum(l_lo, l_hi)
    bad = jnp.where(tiny, jnp.maximum(worst - 1e-12 * (1.0 + jnp.abs(worst)), 0.0), 0.0)
    ok = jnp.isfinite(h_lo) & jnp.isfinite(h_hi) & jnp.isfinite(a) & jnp.isfinite(l_lo) & jnp.isfinite(l_hi)
    return jnp.minimum(h_lo, h_hi), lo, hi, jnp.where(ok, bad, jnp.nan)


def _interval_fold(acc, rows):
    """Fold interval bounds (h, lo, hi, bad) into the elementwise accumulator (None: start from them).

    Elementwise only, so XLA fuses one rollout step's fold into one kernel;
    the reductions over rows happen once, after the loop (_interval_total).
    """
    if acc is None:
        return rows
    return tuple(op(p, q) for op, p, q in zip(_FOLD_OPS, acc, rows))


_FOLD_OPS = (jnp.minimum, jnp.maximum, jnp.minimum, jnp.maximum)


def _interval_total(acc):
    """(min h, lo, hi, bad) over every row of an accumulator."""
    return tuple(jnp.min(v) if op is jnp.minimum else jnp.max(v) for op, v in zip(_FOLD_OPS, acc))


def _box_pairs(safety: Set, eps: np.ndarray):
    """(coordinates, lower, upper, eps_lower, eps_upper) if safety is a Box bounded on both sides wherever bounded."""
    if not isinstance(safety, Box) or not np.array_equal(safety._ilo, safety._ihi):
        return None
    k = safety._ilo.size
    return safety._ilo, safety.lower[safety._ilo], safety.upper[safety._ilo], eps[:k], eps[k:]


class ImplicitFilter(QPFilter):
    """Implicit safety filter: QP (10) over the sub-regulation map of the SBI S_T.

    At each call the backup law is rolled out from x0 for ``horizon`` seconds
    (``integrator`` steps of ``dt``), with the sensitivities Q(t_k) g(x0) (19;
    the drift direction is free: Q(t) f_cl(x0) = f_cl(x_t)); ``interpolate = c`` takes RK steps of c dt instead and fills the
    constraint times in between by the steps' cubic Hermite interpolants
    (same rows, c times fewer evaluations of f; see flow.dense_step).
    With f0(u) = f(x0) + g(x0) u, the constraints are

        grad h_b(x_T) Q(T) f0(u) + alpha_b(h_b(x_T)) >= 0                (21a)
        grad h_i(x_k) Q(t_k) f0(u) + alpha(h_i(x_k) - eps_i) >= 0       (21b)

    at the constraint times t_k = k * stride * dt, k = 0..N_b, plus u in U.
    ``epsilon='theorem1'`` computes eps_i = R_i eta / 2 with R_i the sampled
    sup of |grad h_i . f_cl| over the safety set (Theorem 1 via Lemma 1's rate
    bound, eta = stride * dt; see analysis.Margins); 'theorem1-lipschitz' uses
    the paper's L_{h_i} L_phi instead; a number or array sets it directly.
    ``integration_margin`` adds the rollout's sampled integration error of
    each h_i (analysis.integration_error) to eps; by default it does so with
    the Theorem 1 margins whenever the rollout is coarser than RK4 at every
    constraint time (interpolate > 1, or Euler/Heun), where it is not
    negligible.

    Infeasible QP: the backup law u_b(x0) (``info.status`` FALLBACK_INFEASIBLE),
    or with ``relax=M`` the slack-relaxed QP min |u - u_des|^2 + M s^2 with s
    added to every (21) row (rows scaled to unit norm, so s is in input
    units), used when s <= ``max_slack`` (status RELAXED). Relaxation gives up
    the guarantee by s: it is reported, never hidden.

    At construction the backup set is sampled (boundary included): it must lie
    in the safety set and rollouts of u_b from it must stay in it over the
    horizon, else ValueError (``check_backup_set=False`` skips this). A
    backup law that is not smooth (a hard clip) is warned about.
    ``filt.compile()`` compiles before a control loop starts.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, backup: Callable, backup_set: Set | Callable,
                 horizon: float, dt: float, *, alpha=1.0, alpha_b=None, epsilon="theorem1",
                 integrator: str = "rk4", stride: int = 1, interpolate: int = 1, qp="auto",
                 relax: float | None = None, max_slack: float = np.inf, integration_margin: bool | None = None,
                 domain=None, check_backup_set: bool = True):
        if isinstance(stride, bool) or not isinstance(stride, numbers.Integral):
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        self.alpha = class_k(alpha)
        self.alpha_b = class_k(alpha if alpha_b is None else alpha_b)
        if relax is not None and not (np.isfinite(relax) and relax > 0):
            raise ValueError(f"relax must be a positive weight M or None, got {relax}")
        if isinstance(max_slack, bool) or not isinstance(max_slack, numbers.Real) or not max_slack >= 0:
            raise ValueError(f"max_slack must be a number >= 0 (np.inf: any finite slack), got {max_slack!r}")
        self.relax, self.max_slack = relax, float(max_slack)
        setup_backup_problem(self, system, safety, backup, backup_set, horizon, dt, integrator, domain,
                             check_backup_set)
        stride = int(stride)
        if stride < 1 or self.steps % stride:
            raise ValueError(f"stride must be a positive divisor of the {self.steps} rollout steps, got {stride}")
        self.stride = stride
        self.interpolate = check_interpolate(interpolate, self.steps, stride)
        self.margins = tightening(system, self.safety, backup, epsilon, stride * self.dt, domain)
        if integration_margin is None:  # auto: with the Theorem 1 margins, whenever the rollout is not fine RK4
            integration_margin = isinstance(epsilon, str) and (self.interpolate > 1 or integrator != "rk4")
        if integration_margin:
            err = integration_error(system, self.safety, backup, self.horizon, self.dt, integrator,
                                    self.interpolate, domain=domain)
            self.margins = self.margins._replace(eps=self.margins.eps + err, integration=err)
        self.epsilon = self.margins.eps
        # One input, exact solve, no relaxation: fold the rows into the interval as they are produced.
        self._fold = system.m == 1 and relax is None and qp in ("auto", "interval")
        self._pairs = _box_pairs(self.safety, self.epsilon)
        self._init_qp(qp, system.m)

    @property
    def num_constraint_rows(self) -> int:
        """Rows of (21): N_s (N_b + 1) + N_hb, input bounds not counted."""
        return self.safety.num_constraints * (self.steps // self.stride + 1) + self.backup_set.num_constraints

    def _assemble(self, x0, u_des):
        s = self.system
        g0, ub0 = s.g(x0), self.backup(x0)
        # Only the m directions g(x0) are propagated: with f(x0) + g(x0) u = f_cl(x0) + g(x0) (u - u_b(x0))
        # and Q(t) f_cl(x0) = f_cl(phi_t(x0)) (differentiate phi_t(phi_s(x0)) = phi_{t+s}(x0) in s),
        #   Q(t) (f(x0) + g(x0) u) = f_cl(x_t) + Q(t) g(x0) (u - u_b(x0)).
        h_fn, J_fn, f_cl = self.safety.h, self.safety.jacobian, self._f_cl

        def rows(h, J, dx, V, alpha):  # a u >= l with a = grad h Q g0, l = -(grad h Q f0 + alpha(h))
            a = jnp.sum(J[:, :, None] * V[None], axis=1)  # (N, m); not a dot: XLA CPU calls out for tiny dots
            return h, a, -(matvec(J, dx) - matvec(a, ub0) + alpha)

        if self._fold and self._pairs is not None:
            idx, lower, upper, eps_lo, eps_hi = self._pairs

            def observe(x, V, dx):  # rows of (21b) at t_k, both bounds of each box coordinate at once
                xi, a = x[idx], V[idx, 0]
                q = dx[idx] - a * ub0[0]  # grad h (f_cl - V u_b0) for the lower-bound row; negated for the upper
                h_lo, h_hi = xi - lower, upper - xi
                return _paired_interval_rows(h_lo, h_hi, a, -(q + self.alpha(h_lo - eps_lo)),
                                             -(-q + self.alpha(h_hi - eps_hi)))
        else:
            def observe(x, V, dx):  # one constraint time t_k (dx = f_cl(x_k)): rows of (21b)
                h = h_fn(x)
                r = rows(h, J_fn(x), dx, V, self.alpha(h - self.epsilon))
                return _interval_rows(r) if self._fold else r

        reduce = _interval_fold if self._fold else None
        obs, (xT, VT) = rollout_observe(
            f_cl, x0, g0, self.dt, self.steps, observe, self.stride, self.integrator, reduce, self.interpolate)
        hb = self.backup_set.h(xT)
        term = rows(hb, self.backup_set.jacobian(xT), f_cl(xT), VT, self.alpha_b(hb))  # rows of (21a)
        lb, ub = jnp.asarray(s.u_min), jnp.asarray(s.u_max)
        if self._fold:
            folded = [_interval_total(obs), _interval_total(_interval_rows(term))]
            h = folded[0][0]
            _, lo, hi, bad = (op(p, q) for op, p, q in zip(_FOLD_OPS, *folded))
            # the whole of (21) as the equivalent rows u >= lo, -u >= -hi, 0 u >= (infeasible ? bad : -1)
            A = jnp.array([[1.0], [-1.0], [0.0]])
            l = jnp.stack([jnp.maximum(lo, lb[0]), -jnp.minimum(hi, ub[0]),
                           jnp.where((bad > 0) | jnp.isnan(bad), bad, -1.0)])
        else:
            h, a, l = obs
            A = jnp.concatenate([a.reshape(-1, s.m), term[1]], 0)
            l = jnp.concatenate([l.reshape(-1), term[2]])
        # NaN/inf in a state persists to x_T (each RK step adds to it), so the end of the rollout tells
        finite = jnp.all(jnp.isfinite(xT)) & jnp.all(jnp.isfinite(VT)) & jnp.all(jnp.isfinite(ub0))
        return Assembly(
            H=jnp.eye(s.m), c=-u_des, A=A, l=l, lb=lb, ub=ub,
            u_fallback=s.clip(ub0), h_min=jnp.min(h), h_backup_end=jnp.min(hb), finite=finite,
        )

    def _step(self, x0, u_des):
        if not self._fold:
            return super()._step(x0, u_des)
        # One input, folded rows: the exact QP answer is clip(u_des, lo, hi); a
        # dedicated finish keeps the compiled call to a handful of ops.
        asm = self._assemble(x0, u_des)
        lo, hi, bad = asm.l[0], -asm.l[1], asm.l[2]
        finite = (jnp.isfinite(lo) & jnp.isfinite(hi) & jnp.isfinite(bad) & asm.finite
                  & ~jnp.isnan(asm.h_min) & ~jnp.isnan(asm.h_backup_end))
        feasible = finite & (bad < 0) & (lo <= hi)
        u_qp = jnp.clip(u_des, lo, hi)
        u = jnp.where(feasible, u_qp, asm.u_fallback)
        u = into_box(jnp, u, asm.lb, asm.ub)
        status = jnp.where(feasible, FilterStatus.OK,
                           jnp.where(finite, FilterStatus.FALLBACK_INFEASIBLE, FilterStatus.FALLBACK_NONFINITE))
        n_active = jnp.where(feasible, (u_qp[0] == lo).astype(jnp.int32) + (u_qp[0] == hi), 0)
        return u, self._info(jnp, asm, status, 0.0, n_active, 0)

    def _relaxed(self, prep):
        if self.relax is None:
            return None
        asm, A, l = prep.asm, prep.A_unit, prep.l_unit
        if self.system.m == 1:
            z, slack = interval_relaxed_solve(A[:, 0], l, asm.lb, asm.ub, -asm.c, self.relax)
        else:
            sol = self.qp.solve(*self._relaxed_qp(jnp, asm._replace(A=A, l=l)))
            z, slack = sol.u[:-1], jnp.where(sol.status == 0, sol.u[-1], jnp.inf)  # failed solve: never RELAXED
        return z, slack

    def _host_relaxed(self, prep):
        if self.relax is None:
            return None
        sol = self._host_qp(*self._relaxed_qp(np, prep.asm._replace(A=prep.A_unit, l=prep.l_unit)))
        return sol.u[:-1], (sol.u[-1] if sol.status == 0 else np.inf)  # failed solve: never RELAXED

    def _relaxed_qp(self, xp, asm):
        """min |u - u_des|^2 + M s^2 s.t. a_i u + s >= l_i (unit rows), u in U, s >= 0: all of (21) softened."""
        m = self.system.m
        H = xp.diag(xp.concatenate([xp.ones(m), xp.full(1, self.relax)]))
        A = xp.concatenate([asm.A, xp.ones((asm.A.shape[0], 1))], 1)
        big = xp.full(1, 1e9)
        return (H, xp.concatenate([asm.c, xp.zeros(1)]), A, asm.l,
                xp.concatenate([asm.lb, xp.zeros(1)]), xp.concatenate([asm.ub, big]))
