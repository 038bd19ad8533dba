"""The implicit (backup-set) safety filter, paper Sec. III-B, constraints (21)."""

from __future__ import annotations

import numbers
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..analysis import MANY_COMPONENTS, sample_set
from ..flow import check_interpolate, rollout, rollout_observe
from ..problem import BackupProblem, UsesBackupProblem
from ..qp import get_backend, interval_relaxed_solve
from ..rollouts import NominalRollout
from ..sets import Box, Set
from ..systems import ControlAffine, matvec
from .base import Assembly, FilterStatus, QPFilter, class_k, into_box
from .reduced import constraint_rows, directional_rows, reduced_step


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


def _drop_input_free(obs, folded: bool):
    """Rows of the measured state t_0 that no input can change (a ~ 0) removed, non-finite ones kept (they mark the QP).

    Such a row (e.g. a position bound of a second-order system) is a condition on x alone: it cannot
    steer u, it can only declare the QP infeasible. With ``initial_rows='shifted'`` the state
    condition it protects, h_i(x_0) >= 0, follows from the t_1 rows (2 eps_i), so it is dropped.
    """
    if folded:  # (h, lo, hi, bad): only input-free rows have bad > 0
        h, lo, hi, bad = obs
        return h, lo, hi, jnp.where(jnp.isnan(bad), bad, 0.0)
    h, a, l = obs
    free = jnp.all(jnp.abs(a) <= 1e-12, axis=-1) & jnp.isfinite(l)
    return h, a, jnp.where(free, jnp.minimum(l, -1.0), l)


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


def _separable_fold(acc, rows):
    """_interval_fold of (h, lo, hi, bad) plus a running max of ``off`` (the separable rows, _assemble)."""
    return rows if acc is None else _interval_fold(acc[:4], rows[:4]) + (jnp.maximum(acc[4], rows[4]),)


_FOLD_OPS = (jnp.minimum, jnp.maximum, jnp.minimum, jnp.maximum)


def _min_fold(acc, h):
    """Running elementwise min of h (the rows' h_min, folded in the rollout instead of stored)."""
    return h if acc is None else jnp.minimum(acc, h)


def _bounds_as_rows(lo, hi, bad, lb, ub):
    """Intervals lo_j <= u_j <= hi_j per input (``(m,)`` each) and a mark ``bad`` as rows (A, l):
    e_j u >= max(lo_j, lb_j), -e_j u >= -min(hi_j, ub_j), then 0 u >= (bad > 0 or NaN ? bad : -1)
    (rows no input can satisfy, or non-finite ones: the QP is infeasible or its data are)."""
    m = lb.shape[0]
    A = jnp.asarray(np.concatenate([np.kron(np.eye(m), [[1.0], [-1.0]]), np.zeros((1, m))]))
    l = jnp.stack([jnp.maximum(lo, lb), -jnp.minimum(hi, ub)], 1).reshape(-1)
    return A, jnp.concatenate([l, jnp.where((bad > 0) | jnp.isnan(bad), bad, -1.0)[None]])


def _interval_total(acc):
    """(min h, lo, hi, bad) over every row of an accumulator."""
    return tuple(jnp.min(v) if op is jnp.minimum else jnp.max(v) for op, v in zip(_FOLD_OPS, acc))


def _selector(safety: Set):
    """(cols, coef, offset) if h(x) = coef * x[cols] + offset exactly (a box, on any coordinates), else None.

    Each row of such a set's Jacobian has one nonzero, so its rows of (21) are
    gathers of the sensitivities: measured 2x faster than the product with the
    constant Jacobian for the 13-state chain (benchmarks/multi_input.py).
    """
    aff = safety.affine()
    if aff is None or safety.parametric:
        return None
    C, d = aff
    if not np.all(np.count_nonzero(C, axis=1) == 1):
        return None
    cols = np.argmax(C != 0, axis=1)
    return cols, C[np.arange(C.shape[0]), cols], d


def _box_pairs(safety: Set, eps: np.ndarray):
    """(coordinates, lower, upper, eps_lower, eps_upper) if safety is a Box bounded on both sides wherever bounded."""
    if not isinstance(safety, Box) or not np.array_equal(safety._ilo, safety._ihi):
        return None
    k = safety._ilo.size
    return safety._ilo, safety.lower[safety._ilo], safety.upper[safety._ilo], eps[:k], eps[k:]


COLOURING_TOL = 1e-9  # relative residual of the grouped directions' check (rounding is ~1e-15)


def _grouped(S, P, r):
    """Constants of the grouped directions (S, P, r): each input's group (m,) and R = (P diag r) S (n, c), with
    which V r = sum_g W_g R_g and |V| r = sum_g |W_g| R_g for V = (W S^T) * P (P in {0, 1}, r > 0)."""
    return np.argmax(S, axis=1), (P * r) @ S


def _check_residual(W, R):
    """The grouped directions' check: |W[:, c] - V r| / (|V| r) from the c grouped directions W[:, :c] (scalar;
    0 where V keeps to the pattern P), without forming V."""
    Wc = W[:, :R.shape[1]]
    return jnp.max(jnp.abs(W[:, -1] - jnp.sum(Wc * R, axis=1))) / (jnp.max(jnp.sum(jnp.abs(Wc) * R, axis=1)) + 1e-300)


def _decompress(W, S, P, r):
    """V = (W[:, :c] S^T) * P from c grouped directions (a gather: V_j = W_group(j) P_j) and the check's
    residual (_check_residual)."""
    group, R = _grouped(S, P, r)
    return W[:, group] * P, _check_residual(W, R)


class ImplicitFilter(UsesBackupProblem, QPFilter):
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
    ``initial_rows='paper'`` keeps (21b) as printed, every row with eps_i,
    the t_0 row included. At t_0 a component of relative degree >= 2 (a
    position bound) has no input in its row: it is a condition on x alone,
    and where the t_1 row is active (the filter holding the state at the
    boundary, with the backup flow bending inward by a eta^2 / 2 over the
    first interval) x sits just outside it, the QP is infeasible and the
    filter falls back to u_b, back and forth (chattering; issue #17). The
    default ``'shifted'`` covers the first interval [0, t_1] by the t_1 rows
    alone, tightened by Lemma 1's whole bound 2 eps_i (h_i >= 2 eps_i - R_i
    tau' >= 0 for tau' = t_1 - tau in [0, eta]); the t_0 rows are then
    untightened (h_i(x_0) >= 0 follows) and those without input are dropped.
    Every other interval keeps Theorem 1's eps_i, so the tightened set is
    still inside the SBI: the guarantee is Theorem 1's, at the cost of eps_i
    more margin at one time. (The ``rows_per_step`` path keeps the paper's rows.)
    ``integration_margin`` adds the rollout's sampled integration error of
    each h_i (analysis.integration_error) to eps; by default it does so with
    the Theorem 1 margins whenever the rollout is coarser than RK4 at every
    constraint time (interpolate > 1, or Euler/Heun), where it is not
    negligible.

    Infeasible QP, ``fallback='verified'`` (an option; one input, folded rows):
    the first of u_b + lam (u_mid - u_b), lam = 1, 1/2, 1/4, with u_mid the
    rows' compromise (the middle of the empty interval), whose own rollout
    (held one step of dt, then u_b) verifies the guarantee (status
    FALLBACK_VERIFIED, see ``_verified_fallback``; it assumes the input is
    held for at most one rollout step dt, the control period of the apps);
    none verified, or ``fallback='backup'`` (default): the backup law u_b(x0) (``info.status`` FALLBACK_INFEASIBLE),
    or with ``relax=M`` the slack-relaxed QP min |u - u_des|^2 + M s^2 with s
    added to every (21) row (rows scaled to unit norm, so s is in input
    units), used when s <= ``max_slack`` (status RELAXED). Relaxation gives up
    the guarantee by s: it is reported, never hidden.

    With m = 2, 3 the default QP is the in-JAX KKT enumeration (qp/enumerate.py:
    exact, no iterative loop), with m > 3 the in-JAX active-set method (``step``
    exists for jit/vmap either way); ``qp='daqp'`` solves on the host. With
    ``working_set=k`` (default: 4 (m + 1) for qpax with over 200 rows) the QP is solved on a
    verified working set of k rows per round, grown by the most violated rows
    at most ``working_set_rounds`` times; every row is checked against the
    answer (filters/working_set.py; ``info.extra`` reports the set's size and
    the rounds). With an in-JAX QP and m > 1 the components whose rows
    depend on one input only (a box on a decoupled system; found by sampling,
    ``_find_separable``) fold into an interval per input inside the rollout,
    as the one-input filter's rows do: the QP sees the other components' rows
    plus 2 m + 1 (13-state chain: 3625 -> 14 rows, 904 -> 411 us; BENCHMARKS.md).
    ``params`` (an example pytree) makes every
    call take ``params=p``, passed traced to whatever takes (x, p);
    ``param_range`` declares the values the checks and margins cover
    (problem.BackupProblem). ``rollout``: rollouts.py.

    At construction the backup set is sampled (boundary included): it must lie
    in the safety set and rollouts of u_b from it must stay in it over the
    horizon, else ValueError (``check_backup_set=False`` skips this). A
    backup law that is not smooth (a hard clip) is warned about.
    ``filt.compile()`` compiles before a control loop starts.

    Call contract (filters/base.py): ``u, info = filt(x, u_des)`` (or
    ``filt(x, u_des, params=p)`` when built with ``params``) takes NumPy
    ``x`` of shape ``(n,)`` and ``u_des`` of shape ``(m,)`` and returns the safe
    input ``u``, shape ``(m,)``, in U, and a FilterInfo; ValueError on bad
    shapes, NaN/inf or params. ``filt.step(x, u_des, p)`` is the same as a
    pure JAX function for jit/vmap (None with a host QP backend).

    Args:
        system: The control-affine system (1).
        safety: Safety set S (4): a Set, or a callable ``h(x) -> (N_s,)`` (wrapped as FunctionSet).
        backup: Backup law ``u_b(x) -> (m,)`` (or ``u_b(x, p)``), smooth and into U (Assumption 2).
        backup_set: Backup set S_b: a Set or a callable ``h_b(x)``; must lie in S and be invariant under u_b.
        horizon: Rollout horizon T, in seconds (time units of the dynamics).
        dt: Rollout step, in seconds; ``horizon / dt`` must be a whole number of steps.
        alpha (float | Callable): Class-K function of (21b): a positive gain (``alpha * h``) or a callable. Default 1.0.
        alpha_b (float | Callable | None): Class-K function of (21a); default None: the same as ``alpha``.
        epsilon (str | float | array_like): Tightening eps_i of (21b): ``'theorem1'`` (default),
            ``'theorem1-lipschitz'``,
            or a number / array of shape ``(N_s,)``.
        integrator: Rollout integrator, ``'rk4'`` (default), ``'heun'`` or ``'euler'``.
        stride: Constraint times every ``stride`` rollout steps (eta = stride * dt); a positive divisor
            of the number of steps. Default 1.
        interpolate: Dense-output factor c: RK steps of c dt with Hermite-interpolated constraint times;
            a positive divisor of the steps, not combined with ``stride > 1``. Default 1 (off).
        qp (str | QPBackend): QP backend name (``'auto'``: interval for m == 1, enumerate for m = 2, 3, active
            set otherwise; or ``'enumerate'``, ``'active_set'``,
            ``'qpax'``, ``'daqp'``, ``'interval'``, ...) or a QPBackend instance.
        relax: Slack weight M > 0 of the relaxed QP; default None: no relaxation (infeasible QP falls back).
        max_slack: Largest slack s (input units) accepted from the relaxed QP; default inf.
        integration_margin: Add the sampled integration error of each h_i to eps. Default None: on with
            the Theorem 1 margins when interpolate > 1 or the integrator is not RK4.
        domain (tuple | None): Sampling box ``(lower, upper)``, two ``(n,)`` arrays, for the margins and checks;
            default None: the safety set's bounding box (required when S is unbounded).
        check_backup_set: Sample S_b at construction (in S, invariant over the horizon). Default True.
        params (Any): Example pytree of per-call parameters (params.py); every call then takes ``params=p``.
            Default None: no parameters.
        param_range (tuple | None): ``(lower, upper)`` pytrees like ``params``: the parameter values the checks and
            margins cover; calls outside it are refused. Default None: the example only.
        rollout: Rollout strategy (rollouts.py): NominalRollout (default), ExactClosedLoop or
            DisturbanceVertices.
        working_set (str | int | None): Rows per working-set round: ``'auto'`` (4 (m + 1) for qpax with over 200 rows,
            else None), None (all rows) or a positive integer (in-JAX QP backends only).
        working_set_rounds: Most rounds of growing the working set, an integer >= 0. Default 3.
        rows_per_step (str | int | None): Constraint rows kept per constraint time: ``'auto'`` (1 for sets of over 64
            components with an in-JAX hard QP, else all), None (all) or a positive integer; needs an in-JAX
            QP and no relax/working_set.
        initial_rows: ``'shifted'`` (default: t_0 untightened without input-free rows, t_1 with 2 eps)
            or ``'paper'`` ((21b) as printed, eps at every time).
        fallback: ``'backup'`` (default: u_b) or ``'verified'`` (a verified input between the rows'
            compromise and u_b, see above). Only the one-input folded QP has the verified fallback.
        tightening_profile (array_like | None): Extra tightening of (21b) per constraint time, shape
            ``(N_b + 1, N_s)``, finite and >= 0, added to eps at t_k (robust.py builds it from a declared
            disturbance bound). Default None: none. Not combined with ``rows_per_step``.
        fold_one_input_rows: With m > 1 and an in-JAX QP, fold the rows that depend on one input only into
            an interval per input (see above and ``_find_separable``). Default True; False keeps every row
            (e.g. for a backup law whose coupling of the inputs only shows in states the samples miss).
        compress_sensitivity: With m >= 4, propagate one sensitivity direction per group of inputs whose
            directions Q(t) g_j(x0) never share a state (``_find_colouring``), plus one to check that, where
            that halves the directions or better (with interpolation only where every row is a one-input box
            row: ``_direct_applies``). Default True; False propagates all m.

    Raises:
        ValueError: Invalid ``stride``, ``interpolate``, ``relax``, ``max_slack``, ``alpha``, ``integrator``,
            ``domain``, ``working_set``, ``working_set_rounds``, ``rows_per_step`` or ``qp``; a set of the
            wrong dimension; or a backup set that fails the construction check.
        TypeError: ``rollout`` is not a rollout strategy, or a set is neither a Set nor callable.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, backup: Callable, backup_set: Set | Callable,
                 horizon: float, dt: float, *, alpha=1.0, alpha_b=None, epsilon="theorem1",
                 integrator: str = "rk4", stride: int = 1, interpolate: int = 1, qp="auto",
                 relax: float | None = None, max_slack: float = np.inf, integration_margin: bool | None = None,
                 domain=None, check_backup_set: bool = True, params=None, param_range=None,
                 rollout: NominalRollout | None = None, working_set="auto", working_set_rounds: int = 3,
                 rows_per_step="auto", initial_rows: str = "shifted", fallback: str = "backup",
                 tightening_profile=None, fold_one_input_rows: bool = True, compress_sensitivity: bool = True):
        if initial_rows not in ("shifted", "paper"):
            raise ValueError(f"initial_rows must be 'shifted' or 'paper', got {initial_rows!r}")
        if fallback not in ("verified", "backup"):
            raise ValueError(f"fallback must be 'verified' or 'backup', got {fallback!r}")
        self.initial_rows = initial_rows
        if isinstance(stride, bool) or not isinstance(stride, numbers.Integral):
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        self.alpha = class_k(alpha)
        self.alpha_b = class_k(alpha if alpha_b is None else alpha_b)
        if relax is not None and not (np.isfinite(relax) and relax > 0):
            raise ValueError(f"relax must be a positive weight M or None, got {relax}")
        if isinstance(max_slack, bool) or not isinstance(max_slack, numbers.Real) or not max_slack >= 0:
            raise ValueError(f"max_slack must be a number >= 0 (np.inf: any finite slack), got {max_slack!r}")
        self.relax, self.max_slack = relax, float(max_slack)
        self.problem = BackupProblem(system, safety, backup, backup_set, horizon, dt, integrator=integrator,
                                     domain=domain, check_backup_set=check_backup_set, params=params,
                                     param_range=param_range, rollout=rollout)
        self.param_spec = self.problem.params
        stride = int(stride)
        if stride < 1 or self.steps % stride:
            raise ValueError(f"stride must be a positive divisor of the {self.steps} rollout steps, got {stride}")
        self.stride = stride
        self.interpolate = check_interpolate(interpolate, self.steps, stride)
        self.margins = self.problem.margins(epsilon, stride * self.dt)
        if integration_margin is None:  # auto: with the Theorem 1 margins, whenever the rollout is not fine RK4
            integration_margin = isinstance(epsilon, str) and (self.interpolate > 1 or integrator != "rk4")
        if integration_margin:
            err = self.problem.integration_error(self.interpolate)
            self.margins = self.margins._replace(eps=self.margins.eps + err, integration=err)
        self.epsilon = self.margins.eps
        self.tightening_profile = self._check_profile(tightening_profile)
        # One input, exact solve, no relaxation: fold the rows into the interval as they are produced.
        self._fold = system.m == 1 and relax is None and qp in ("auto", "interval")
        # the verified fallback (one input, folded rows): margins of one step of dt under any input in U
        self.fallback = fallback if self._fold else "backup"
        self.step_margin = self._step_margin() if self.fallback == "verified" else None
        self._pairs = _box_pairs(self.safety, self.epsilon)
        self._selector = _selector(self.problem.samples()[0].safety)
        self._set_working_set(working_set, working_set_rounds, qp, system.m)
        self._set_rows_per_step(rows_per_step, qp, system.m)
        if not isinstance(fold_one_input_rows, bool):
            raise ValueError(f"fold_one_input_rows must be True or False, got {fold_one_input_rows!r}")
        if not isinstance(compress_sensitivity, bool):
            raise ValueError(f"compress_sensitivity must be True or False, got {compress_sensitivity!r}")
        # the structure both finders read comes from one compiled pass over 64 sampled states, every
        # direction propagated and every row assembled (neither found yet)
        self._colouring = self._separable = None
        self._direct = False
        want_col = compress_sensitivity and self._colouring_applies(system.m)
        want_sep = fold_one_input_rows and self._separable_applies(qp, system.m)
        A, V = self._sample_structure(want_sep, want_col) if want_col or want_sep else (None, None)
        self._colouring = self._find_colouring(V) if want_col else None
        self._separable = self._find_separable(A) if want_sep else None
        self._direct = self._direct_applies()
        if self.interpolate > 1 and not self._direct:  # decompressing V at each interpolated time: measured slower
            self._colouring = None
        # an in-JAX QP (m > 1): many small kernels after the rollout, so the call is one (base.as_one_kernel; the
        # 13-state chain, all rows folded: 288 -> 250 us, interpolate 10: 213 -> 166 us, one process)
        self.one_kernel = not self._fold and get_backend(qp, system.m).in_jax
        self._init_qp(qp, system.m)

    @property
    def _stores_rows(self) -> bool:
        """Whether the rollout stores rows of (21b) for the QP (else all of them fold into intervals)."""
        return not self._fold and (self._separable is None or self._separable[2].size > 0)

    def _colouring_applies(self, m: int) -> bool:
        """Grouped directions: m >= 4 (with fewer, one group and the check save at most one direction), no
        per-call params (the pattern could change with them), not rows_per_step. With interpolation only where
        V is never formed (_direct_applies): decompressing it at each interpolated time was measured slower."""
        return m >= 4 and self.param_spec is None and self.rows_per_step is None

    def _direct_applies(self) -> bool:
        """Grouped directions whose rows are all one-input box rows (the 13-state chain): each row's one entry
        of V(t_k) is an entry of W(t_k), so V is never formed. Needs the pattern P to give those rows no other
        input (then the separable fold's off-pattern check is the grouped directions' check)."""
        sel, sep, col = self._selector, self._separable, self._colouring
        if sel is None or sep is None or col is None or sep[2].size > 0:
            return False
        one, inputs = sep[0], sep[1]
        P = col[1][sel[0][one]].copy()
        P[np.arange(one.size), inputs] = 0.0
        return not np.any(P)

    def _separable_applies(self, qp, m: int) -> bool:
        """The one-input row fold: m > 1 with an in-JAX QP, no relax, rows_per_step or per-call params."""
        return not (self._fold or m == 1 or self.relax is not None or self.rows_per_step is not None
                    or self.param_spec is not None or not get_backend(qp, m).in_jax)

    def _sample_structure(self, rows: bool, directions: bool):
        """(A, V) at 64 states sampled in S (samples with a non-finite value dropped): the rows A of (21)
        (``rows``) and the directions V(t_k) = Q(t_k) g(x0) along each rollout (``directions``), None for
        what is not asked; one compiled pass."""
        X = sample_set(self.problem.samples()[0].safety, 256, domain=self.problem.domain, seed=7)[:64]
        if X.shape[0] == 0:
            return None, None
        m = self.system.m

        def sample(x):
            pb = self.problem.bind(None)
            g0 = pb.system.g(x)
            A = self._assemble(x, jnp.zeros(m)).A if rows else jnp.zeros((0, m))
            V = pb.over_vertices(lambda f_cl: rollout(f_cl, x, g0, self.dt, self.steps, self.integrator).Vs) \
                if directions else jnp.zeros((0, m))
            return A, V

        A, V = (np.asarray(v) for v in jax.jit(jax.vmap(sample))(jnp.asarray(X)))
        ok = lambda a: a[np.all(np.isfinite(a), axis=tuple(range(1, a.ndim)))]  # noqa: E731
        return (ok(A) if rows else None), (ok(V) if directions else None)

    def _find_colouring(self, V):
        """(S, P, r): inputs grouped so that the directions Q(t) g_j(x0) of a group never share a state, or None
        (the groups and the check would not halve the directions).

        The sensitivity is linear in its initial directions, so W(t) = Q(t) g(x0) S (S: m x c, one 1 per
        row, in the column of the input's group) is propagated instead of V(t) = Q(t) g(x0), with c < m
        directions, and V(t) = (W(t) S^T) * P exactly wherever V(t) is zero off the pattern P (n x m): the
        column compression of a sparse Jacobian (Curtis, Powell and Reid 1974). A decoupled closed loop (the
        13-state chain, a point mass per axis: every input drives its own coordinates) needs one direction
        for all m inputs. The pattern is taken from rollouts at 64 states sampled in S; every call also
        propagates Q(t) g(x0) r (r fixed, entries in [1, 2]) and compares it with V(t) r at every constraint
        time: a call whose V leaves the pattern differs there (for all but a measure-zero set of such
        V) and is not solved (``Assembly.exact`` False: FALLBACK_SOLVER), never a wrong answer.
        """
        if V is None or V.shape[0] == 0:
            return None
        m = V.shape[-1]
        P = np.any(V != 0.0, axis=tuple(range(V.ndim - 2)))  # (n, m): the states each direction ever reaches
        group = -np.ones(m, int)
        for j in range(m):  # greedy: the first group none of whose states direction j reaches
            g = 0
            while np.any(P[:, j] & np.any(P[:, group == g], axis=1)):
                g += 1
            group[j] = g
        c = int(group.max()) + 1
        if 2 * (c + 1) > m:  # c directions and the check: worth it only for half of m or fewer (BENCHMARKS.md)
            return None
        S = np.eye(c)[group]  # (m, c)
        r = np.random.default_rng(11).uniform(1.0, 2.0, m)
        return S, P.astype(np.float64), r

    def _find_separable(self, A):
        """Components of S whose rows of (21b) depend on one input only: (components, their inputs, the
        other components, mask of the other inputs), or None (no such component).

        A box on a decoupled system (each input drives its own coordinates: the chain of integrators, the
        double integrators' position and velocity bounds) has rows a u >= l with one nonzero in a. Such a
        row bounds one input: those rows fold into an interval per input inside the rollout, as the
        one-input filter folds all of its rows, and the QP sees 2 m rows for them (plus one for rows no
        input can satisfy). The pattern is taken from rollouts at 64 states sampled in the domain (in the
        safety set, with finite rows); a call whose rows break it (an entry nonzero where every sample had
        0) is not solved: FALLBACK_SOLVER (``Assembly.exact``), never a wrong answer. A backup law whose
        inputs couple only where no sample goes would make such calls fall back: ``fold_one_input_rows=False``.
        Not with per-call params (the pattern could change with them).
        """
        if A is None or A.shape[0] == 0:
            return None
        b = self.problem.samples()[0]
        n_s, n_t = b.safety.num_constraints, self.steps // self.stride + 1
        n_v = 1 if b.vertices is None else b.vertices.shape[0]
        m = self.system.m
        A = A[:, :n_v * n_t * n_s].reshape(-1, n_s, m)
        nz = np.any(A != 0.0, axis=0)  # (n_s, m): which inputs each component's rows ever depend on
        one = np.sum(nz, axis=1) <= 1
        if not np.any(one):
            return None
        inputs = np.argmax(nz[one], axis=1)
        others = np.ones((int(one.sum()), m)) - np.eye(m)[inputs]
        return np.nonzero(one)[0], inputs, np.nonzero(~one)[0], others

    def _step_margin(self) -> np.ndarray:
        """Lemma 1's bound R_u dt / 2 for one step of dt under a constant input: R_u the sampled sup over
        S x U of |grad h_i (f + g u)|, at the vertices of U (the rate is convex in u)."""
        from ..problem import tightening

        s = self.system
        verts = np.array(np.meshgrid(*zip(s.u_min, s.u_max), indexing="ij")).reshape(s.m, -1).T
        out = None
        for b in self.problem.samples():
            for sys_j in b.scenarios():
                for v in verts:
                    const = lambda x, v=jnp.asarray(v): v  # noqa: E731
                    e = tightening(sys_j, b.safety, const, "theorem1", self.dt, self.problem.domain).eps
                    out = e if out is None else np.maximum(out, e)
        return out

    def _verified_fallback(self, pb, x0, u_mid, u_b, fractions=(1.0, 0.5, 0.25)):
        """The first of u_b + lam (u_mid - u_b), lam in ``fractions``, that keeps the guarantee; else u_b.

        A candidate u is kept when, held for one step of dt from x0 to x1 (RK4), h_i(x0) and h_i(x1)
        are at least the step margin R_u dt / 2 (Lemma 1 over that step) and x1 lies in the tightened
        SBI of the shifted rows: h_i(phi_{t_1}(x1)) >= 2 eps_i, h_i(phi_{t_k}(x1)) >= eps_i (k >= 2),
        h_b(phi_T(x1)) >= 0. Then the state after the step is one from which u_b is safe for T and ends
        in S_b, as from x0: the fallback's guarantee, without u's jump to u_b. Returns (u, found).
        """
        from ..flow import rk_step

        s, sm = pb.system, jnp.asarray(self.step_margin)
        h_ok0 = jnp.all(pb.safety.h(x0) >= sm)
        k1 = self.stride

        def check(u):
            x1 = rk_step(lambda x: s.f(x) + matvec(s.g(x), u), x0, self.dt, "rk4")

            def roll(f_cl):
                xs = rollout(f_cl, x1, jnp.zeros((s.n, 0)), self.dt, self.steps, self.integrator).xs
                hs = jax.vmap(pb.safety.h)(xs[k1::self.stride])  # constraint times k = 1..N_b of x1's rollout
                margin = jax.vmap(lambda k: self._eps_at(k, shifted=True))(jnp.arange(1, hs.shape[0] + 1))
                return jnp.all(hs >= margin) & (pb.backup_set.h(xs[-1]).min() >= 0.0)

            ok = pb.over_vertices(roll)
            return jnp.all(ok) & jnp.all(pb.safety.h(x1) >= sm) & jnp.all(jnp.isfinite(x1))

        cands = jnp.stack([u_b + lam * (u_mid - u_b) for lam in fractions])
        cands = jnp.clip(cands, jnp.asarray(s.u_min), jnp.asarray(s.u_max))
        ok = jax.vmap(check)(cands) & h_ok0
        first = jnp.argmax(ok)
        return jnp.where(ok[first], cands[first], u_b), ok[first]

    def _check_profile(self, prof):
        """tightening_profile as a (N_b + 1, N_s) float array (or None); ValueError on a bad shape or value."""
        if prof is None:
            return None
        prof = np.asarray(prof, dtype=np.float64)
        shape = (self.steps // self.stride + 1, self.problem.samples()[0].safety.num_constraints)
        if prof.shape != shape:
            raise ValueError(f"tightening_profile must have shape (N_b + 1, N_s) = {shape}, got {prof.shape}")
        if not (np.all(np.isfinite(prof)) and np.all(prof >= 0)):
            raise ValueError("tightening_profile must be finite and >= 0")
        return prof

    def _eps_at(self, k, shifted: bool | None = None):
        """eps of (21b) at constraint time k (traced int): Theorem 1's eps (``initial_rows='shifted'``: 0 at
        t_0, 2 eps at t_1, see the class docstring) plus the tightening profile's row k."""
        eps = jnp.asarray(self.epsilon)
        if self.initial_rows == "shifted" if shifted is None else shifted:
            if isinstance(k, int):  # t_0 is observed outside the rollout's loop, with a Python int k = 0
                eps = 0.0 * eps if k == 0 else 2.0 * eps if k == 1 else eps
            else:
                eps = jnp.where(k == 0, 0.0, jnp.where(k == 1, 2.0 * eps, eps))
        if self.tightening_profile is not None:
            eps = eps + jnp.asarray(self.tightening_profile)[k]
        return eps

    def _set_rows_per_step(self, k, qp, m: int) -> None:
        """"auto": 1 row per constraint time (and part) for sets of more than 64 components (m > 1, hard QP), else all."""
        n_s = self.problem.samples()[0].safety.num_constraints
        in_jax = not self._fold and get_backend(qp, m).in_jax
        if k == "auto":
            k = 1 if (in_jax and n_s > MANY_COMPONENTS and self.relax is None and self.working_set is None
                      and self.tightening_profile is None) else None
        elif k is not None and self.tightening_profile is not None:
            raise ValueError("rows_per_step cannot be combined with tightening_profile (yet)")
        elif k is not None:
            if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
                raise ValueError(f"rows_per_step must be 'auto', None or a positive integer, got {k!r}")
            if not in_jax:
                raise ValueError("rows_per_step needs an in-JAX QP backend (qp='active_set' or 'qpax') and no "
                                 "one-input fold")
            if self.relax is not None or self.working_set is not None:
                raise ValueError("rows_per_step cannot be combined with relax or working_set (yet)")
        self.rows_per_step = None if k is None else min(int(k), n_s)

    def _set_working_set(self, working_set, rounds, qp, m: int) -> None:
        """'auto': 4 (m + 1) rows per round for qpax with more than 200 rows, else none.

        Measured (benchmarks/multi_input.py, paths.py): an interior point's cost grows with the rows, so
        qpax on 1111 rows took 2.8 ms in full and 0.5 ms on the working set, but on 84 rows the set was
        slower; the active-set method adds the most violated row itself and was slower with it.
        """
        in_jax = not self._fold and get_backend(qp, m).in_jax
        if isinstance(rounds, bool) or not isinstance(rounds, numbers.Integral) or rounds < 0:
            raise ValueError(f"working_set_rounds must be an integer >= 0, got {rounds!r}")
        self.working_set_rounds = int(rounds)
        if working_set == "auto":
            many = in_jax and get_backend(qp, m).name == "qpax" and self.num_constraint_rows > 200
            self.working_set = 4 * (m + 1) if many else None
        elif working_set is None:
            self.working_set = None
        elif isinstance(working_set, bool) or not isinstance(working_set, numbers.Integral) or working_set < 1:
            raise ValueError(f"working_set must be 'auto', None or a positive number of rows, got {working_set!r}")
        elif not in_jax:
            raise ValueError("working_set needs an in-JAX QP backend (qp='active_set' or 'qpax') and no one-input fold")
        else:
            self.working_set = int(working_set)

    @property
    def num_constraint_rows(self) -> int:
        """Rows of (21): N_s (N_b + 1) + N_hb, input bounds not counted."""
        b = self.problem.samples()[0]
        rows = b.safety.num_constraints * (self.steps // self.stride + 1) + b.backup_set.num_constraints
        return rows * (1 if b.vertices is None else b.vertices.shape[0])

    def _assemble(self, x0, u_des, p=None):
        pb = self.problem.bind(p)
        s = pb.system
        g0, ub0 = s.g(x0), pb.backup(x0)
        # Only the m directions g(x0) are propagated: with f(x0) + g(x0) u = f_cl(x0) + g(x0) (u - u_b(x0))
        # and Q(t) f_cl(x0) = f_cl(phi_t(x0)) (differentiate phi_t(phi_s(x0)) = phi_{t+s}(x0) in s),
        #   Q(t) (f(x0) + g(x0) u) = f_cl(x_t) + Q(t) g(x0) (u - u_b(x0)).
        # With disturbance vertices d_j the same holds for each field f_cl + d_j (and f0 + d_j).
        h_fn, J_fn = pb.safety.h, pb.safety.jacobian

        def rows(h, J, dx, V, alpha):
            return constraint_rows(h, J, dx, V, alpha, ub0)

        if self._fold and self._pairs is not None:
            idx, lower, upper, _, _ = self._pairs
            n_lo = idx.size

            def observe_k(x, V, dx, k):  # rows of (21b) at t_k, both bounds of each box coordinate at once
                eps = self._eps_at(k)
                eps_lo, eps_hi = eps[:n_lo], eps[n_lo:]
                xi, a = x[idx], V[idx, 0]
                q = dx[idx] - a * ub0[0]  # grad h (f_cl - V u_b0) for the lower-bound row; negated for the upper
                h_lo, h_hi = xi - lower, upper - xi
                return _paired_interval_rows(h_lo, h_hi, a, -(q + self.alpha(h_lo - eps_lo)),
                                             -(-q + self.alpha(h_hi - eps_hi)))
        elif not self._fold and self._selector is not None:
            cols, coef, offset = self._selector

            def observe_k(x, V, dx, k):  # h = coef x[cols] + offset: grad h Q = coef V[cols], a gather, no product
                h = coef * x[cols] + offset
                a = coef[:, None] * V[cols]
                return h, a, -(coef * dx[cols] - matvec(a, ub0) + self.alpha(h - self._eps_at(k)))
        elif pb.safety.affine() is not None:
            def observe_k(x, V, dx, k):  # one constraint time t_k (dx = f_cl(x_k)): rows of (21b), J constant
                h = h_fn(x)
                r = rows(h, J_fn(x), dx, V, self.alpha(h - self._eps_at(k)))
                return _interval_rows(r) if self._fold else r
        else:
            def observe_k(x, V, dx, k):  # the same from m + 1 directional derivatives (no Jacobian in the loop)
                r = directional_rows(h_fn, x, dx, V, lambda h: self.alpha(h - self._eps_at(k)), ub0)
                return _interval_rows(r) if self._fold else r

        shifted = self.initial_rows == "shifted"

        def observe(x, V, dx, k):
            o = observe_k(x, V, dx, k)
            if shifted and isinstance(k, int) and k == 0:  # t_0 (rollout_observe passes a Python 0)
                o = _drop_input_free(o, self._fold)  # the rows no input can change (class docstring)
            if self._fold:
                return o
            h, a, l = o  # rows [a | l] stored as one array, h folded into its running min (flow.rollout_observe)
            if sep is None:
                return jnp.concatenate([a, l[..., None]], -1), h
            one, inputs, rest, others = sep  # the one-input components' rows folded into intervals (_find_separable)
            _, lo, hi, bad = _interval_rows((h[one], a[one, inputs][:, None], l[one]))
            off = jnp.max(jnp.abs(a[one]) * others, axis=-1)  # what the pattern says is 0
            bad = jnp.where(jnp.isfinite(off), bad, jnp.nan)
            folded = h, lo, hi, bad, off
            return (jnp.concatenate([a[rest], l[rest, None]], -1), folded) if keep else folded
        sep = self._separable
        keep = self._stores_rows
        # (the direct path folds no `off`: its pattern is the grouped directions' check)
        reduce = _interval_fold if self._fold or self._direct else _min_fold if sep is None else _separable_fold

        col = self._colouring
        if col is None:
            D, observe_c, reduce_c = g0, observe, reduce
        else:  # c grouped directions and a check direction (_find_colouring); V decompressed at each time
            S, P, r = col
            group, R = _grouped(S, P, r)
            D = jnp.concatenate([g0 @ S, (g0 @ r)[:, None]], 1)

            if not self._direct:
                def observe_c(x, W, dx, k):
                    V, res = _decompress(W, S, P, r)
                    o = observe(x, V, dx, k)
                    return (o[0], (o[1], res)) if keep else (o, res)
            else:  # every row is a one-input box row: its entry of V read from W, V never formed
                cols, coef, offset = self._selector
                one, inputs = sep[0], sep[1]
                c_one, k_one, g_one = cols[one], coef[one], group[inputs]

                def observe_c(x, W, dx, k):
                    h = coef * x[cols] + offset
                    a = k_one * W[c_one, g_one]  # = coef V[cols, inputs], the row's one nonzero
                    l = -(k_one * dx[c_one] - a * ub0[inputs] + self.alpha(h[one] - self._eps_at(k)[one]))
                    if shifted and isinstance(k, int) and k == 0:
                        l = _drop_input_free((h[one], a[:, None], l), False)[2]
                    return _interval_rows((h[one], a[:, None], l)), _check_residual(W, R)

            def reduce_c(acc, o):
                folded, res = o
                if acc is None:
                    return reduce(None, folded), jnp.max(res)
                return reduce(acc[0], folded), jnp.maximum(acc[1], jnp.max(res))

        def roll(f_cl):  # rows of (21b) along the rollout of f_cl, and of (21a) at its end
            obs, (xT, VT) = rollout_observe(
                f_cl, x0, D, self.dt, self.steps, observe_c, self.stride, self.integrator, reduce_c,
                self.interpolate, indexed=True, keep=keep)
            res = jnp.zeros(())
            if col is not None:  # the check's largest residual over the constraint times and T
                if keep:
                    kept, (acc, res) = obs
                    obs = kept, acc
                else:
                    obs, res = obs
                VT, res_T = _decompress(VT, S, P, r)
                res = jnp.maximum(res, res_T)
            hb = pb.backup_set.h(xT)
            return obs, xT, VT, hb, rows(hb, pb.backup_set.jacobian(xT), f_cl(xT), VT, self.alpha_b(hb)), res

        obs, xT, VT, hb, term, res = pb.over_vertices(roll)  # vertices on a leading axis
        lb, ub = jnp.asarray(s.u_min), jnp.asarray(s.u_max)
        exact = True
        if self._fold:
            folded = [_interval_total(obs), _interval_total(_interval_rows(term))]
            h = folded[0][0]
            _, lo, hi, bad = (op(v, w) for op, v, w in zip(_FOLD_OPS, *folded))
            A, l = _bounds_as_rows(lo[None], hi[None], bad, lb, ub)  # the whole of (21) as three equivalent rows
        else:
            al, h = obs if keep else (jnp.zeros((0, s.m + 1)), obs)
            A = jnp.concatenate([al[..., :-1].reshape(-1, s.m), term[1].reshape(-1, s.m)], 0)
            l = jnp.concatenate([al[..., -1].reshape(-1), term[2].reshape(-1)])
            if sep is not None:  # + the one-input components' rows as an interval per input
                h, lo, hi, bad, off = h if len(h) == 5 else h + (jnp.zeros(()),)  # (no `off` when direct)
                cols = [np.nonzero(sep[1] == j)[0] for j in range(s.m)]
                A_i, l_i = _bounds_as_rows(jnp.stack([jnp.max(lo[..., c], initial=-jnp.inf) for c in cols]),
                                           jnp.stack([jnp.min(hi[..., c], initial=jnp.inf) for c in cols]),
                                           jnp.max(bad), lb, ub)
                A, l = jnp.concatenate([A, A_i], 0), jnp.concatenate([l, l_i])
                exact = ~(jnp.max(off) > 0)
        if col is not None:  # V left the pattern of the grouped directions somewhere (_find_colouring)
            exact = exact & ~(jnp.max(res) > COLOURING_TOL)
        # NaN/inf in a state persists to x_T (each RK step adds to it), so the end of the rollout tells
        finite = jnp.all(jnp.isfinite(xT)) & jnp.all(jnp.isfinite(VT)) & jnp.all(jnp.isfinite(ub0))
        return Assembly(
            H=jnp.eye(s.m), c=-u_des, A=A, l=l, lb=lb, ub=ub,
            u_fallback=s.clip(ub0), h_min=jnp.min(h), h_backup_end=jnp.min(hb), finite=finite, exact=exact,
        )

    def _step(self, x0, u_des, p=None):
        if self.rows_per_step is not None:
            return self._step_reduced(x0, u_des, p)
        if not self._fold:
            return super()._step(x0, u_des, p)
        # One input, folded rows: the exact QP answer is clip(u_des, lo, hi); a
        # dedicated finish keeps the compiled call to a handful of ops.
        asm = self._assemble(x0, u_des, p)
        lo, hi, bad = asm.l[0], -asm.l[1], asm.l[2]
        finite = (jnp.isfinite(lo) & jnp.isfinite(hi) & jnp.isfinite(bad) & asm.finite
                  & ~jnp.isnan(asm.h_min) & ~jnp.isnan(asm.h_backup_end))
        feasible = finite & (bad < 0) & (lo <= hi)
        u_qp = jnp.clip(u_des, lo, hi)
        u = jnp.where(feasible, u_qp, asm.u_fallback)
        status = jnp.where(feasible, FilterStatus.OK,
                           jnp.where(finite, FilterStatus.FALLBACK_INFEASIBLE, FilterStatus.FALLBACK_NONFINITE))
        if self.fallback == "verified":  # infeasible (finite data): try inputs between the rows' compromise and u_b
            # the compromise: u_des clipped where the interval is non-empty (an input-free row failed), else its middle
            u_mid = jnp.where(lo <= hi, u_qp, 0.5 * (lo + hi))
            u_mid = jnp.where(jnp.isfinite(u_mid), u_mid, asm.u_fallback)
            pb = self.problem.bind(p)
            u_v, found = jax.lax.cond(
                finite & ~feasible, lambda: self._verified_fallback(pb, x0, u_mid, asm.u_fallback),
                lambda: (asm.u_fallback, jnp.bool_(False)))
            use = finite & ~feasible & found
            u = jnp.where(use, u_v, u)
            status = jnp.where(use, FilterStatus.FALLBACK_VERIFIED, status)
        u = into_box(jnp, u, asm.lb, asm.ub)
        n_active = jnp.where(feasible, (u_qp[0] == lo).astype(jnp.int32) + (u_qp[0] == hi), 0)
        return u, self._info(jnp, asm, status, 0.0, n_active, 0)

    def _step_reduced(self, x0, u_des, p=None):
        """(21) on ``rows_per_step`` rows per constraint time, verified against every component (reduced.py)."""
        return reduced_step(self, self.problem.bind(p), x0, u_des)

    @property
    def relaxes(self) -> bool:
        return self.relax is not None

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
