"""The backup problem (paper Sec. III-B): system, safety set, backup law, backup set and rollout grid,
validated once and shared by every backup-rollout filter; the Theorem 1 tightening that goes with it."""

from __future__ import annotations

import warnings
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .analysis import (Margins, _steps, check_domain, integration_error, sample_set, sampled_map,
                       theorem1_margins)
from .backup import check_backup_set_in_safety, check_backup_set_invariance
from .batch import inside
from .flow import INTEGRATORS
from .params import ParamSpec, bind, param_spec, require_params
from .rollouts import NominalRollout, over_vertices, shifted, vertex_field
from .sets import Set, as_set
from .systems import ControlAffine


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
    U = np.asarray(sampled_map(backup, X))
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

    def curvature(S, step):  # (L, K) line parameters -> (L, K - 2) max second difference over inputs
        pts = starts[:, None, :] + S[:, :, None] * dirs[:, None, :]
        U = sampled_map(law, pts.reshape(-1, X.shape[1])).reshape(pts.shape[:2] + (-1,))  # the law's one compile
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
    X = np.vstack([np.atleast_2d(p) for p in pts])
    both = inside(backup_set, X) & inside(safety, X)  # one compiled program per set, shared with the other checks
    if not both.any():
        raise ValueError(
            "the backup set does not intersect the safety set (no sampled state lies in both); "
            "the backup set must be a subset of the safety set"
        )


def _check_backup_set_sound(system: ControlAffine, backup, backup_set: Set, safety: Set, horizon: float, dt: float,
                            domain, invariant: bool) -> None:
    """ValueError unless sampled points of S_b (boundary included) lie in the safety set and, with
    ``invariant``, rollouts of u_b from them stay in S_b over the horizon (backup.check_backup_set_invariance)."""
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


class Bound(NamedTuple):
    """The backup problem for one value of the per-call parameters p: everything a rollout needs."""

    system: ControlAffine
    safety: Set
    backup: Callable
    backup_set: Set
    f_cl: Callable  # the closed loop the rollout integrates (rollout strategy)
    vertices: np.ndarray | None  # (V, n) disturbance vertices, or (V, k) with ``matrix``, or None
    matrix: Callable | None = None  # E(x), (n, k): the vertex fields are f_cl + E(x) d_j (None: f_cl + d_j)

    def over_vertices(self, fn: Callable):
        """``fn(field)`` for the closed loop, or stacked over the disturbance vertices (rollouts.over_vertices)."""
        return over_vertices(fn, self.f_cl, self.vertices, self.matrix)

    def vertex_field(self, d) -> Callable:
        """The closed loop at one disturbance vertex d: x -> f_cl(x) + d (or + E(x) d)."""
        return vertex_field(self.f_cl, d, self.matrix)

    def scenarios(self) -> list[ControlAffine]:
        """The system at each disturbance vertex (f + d_j or f + E d_j), or the system itself: what the checks cover."""
        if self.vertices is None:
            return [self.system]
        return [shifted(self.system, d, self.matrix) for d in self.vertices]


class BackupProblem:
    """What every backup-rollout filter needs, validated once: paper Sec. III-B.

    The system (1), the safety set S (4), the backup law u_b (smooth, into U:
    Assumption 2), the backup set S_b, the horizon T and the step dt of the
    rollout grid (``steps`` = T / dt), the integrator, the ``rollout``
    strategy (rollouts.py: nominal f + g u_b, an exact closed loop, or
    disturbance vertices), and the sampling ``domain`` of the margins.

    ``params``: an example pytree of per-call parameters (params.py); any of
    f, g, the sets, the backup law and an exact closed loop may take (x, p).
    Every check and margin is computed for the example and, with
    ``param_range=(lower, upper)`` (pytrees like the example), for its corners
    and for random values in between; calls with p outside that range are
    refused (the margins were not computed for them).

    Construction checks the backup law (shape, finite and inside U on S,
    smooth: a kink is warned about) and, with ``check_backup_set``, samples
    S_b: it must lie in S and (``invariant``; the finite-time filter's S_b need
    only be reached, Sec. IV) stay invariant under u_b over the horizon, at
    every disturbance vertex and every parameter sample. Shared by the
    implicit, finite-time and blending filters (``filt.problem``).

    Args:
        system: The control-affine system (1).
        safety: Safety set S: a Set, or a callable ``h(x) -> (N_s,)`` (or ``h(x, p)``).
        backup: Backup law ``u_b(x) -> (m,)`` (or ``u_b(x, p)``), smooth and into U.
        backup_set: Backup set S_b: a Set or a callable ``h_b(x)``.
        horizon: Horizon T, in seconds, > 0.
        dt: Rollout step, in seconds; ``0 < dt <= horizon`` and ``horizon / dt`` a whole number.
        integrator: ``'rk4'`` (default), ``'heun'`` or ``'euler'``.
        domain (tuple | None): Sampling box ``(lower, upper)`` of two ``(n,)`` arrays; default None: the
            safety set's bounding box (required when S is unbounded).
        check_backup_set: Sample S_b (in S; invariant when ``invariant``). Default True.
        invariant: Require S_b to be invariant under u_b (False: only reached, Sec. IV). Default True.
        params (Any): Example pytree of per-call parameters; default None: none.
        param_range (tuple | None): ``(lower, upper)`` pytrees like ``params``; default None.
        rollout: NominalRollout (default), ExactClosedLoop or DisturbanceVertices.

    Raises:
        ValueError: Unknown ``integrator``; bad ``horizon``/``dt``/``domain``; a part takes parameters
            without ``params``; a backup law that is not finite or leaves U on S; a backup set outside S or
            not invariant (with ``check_backup_set``); or an exact closed loop / disturbance vertices that
            do not fit the system.
        TypeError: ``rollout`` is not a rollout strategy, or a set is neither a Set nor callable.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, backup: Callable, backup_set: Set | Callable,
                 horizon: float, dt: float, *, integrator: str = "rk4", domain=None, check_backup_set: bool = True,
                 invariant: bool = True, params=None, param_range=None, rollout: NominalRollout | None = None):
        if integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {integrator!r}; choose one of {INTEGRATORS}")
        if rollout is None:
            rollout = NominalRollout()
        if not isinstance(rollout, NominalRollout):
            raise TypeError(f"rollout must be a safefilter rollout strategy (NominalRollout, ExactClosedLoop, "
                            f"DisturbanceVertices), got {type(rollout).__name__}")
        self.system = system
        self.safety = as_set(safety, system.n)
        self.backup_set = as_set(backup_set, system.n)
        self.backup = backup
        self.rollout = rollout
        self.params = param_spec(params)
        self.param_range = None if param_range is None else ParamRange(self.params, param_range)
        base_fcl = getattr(getattr(rollout, "base", rollout), "f_cl", None)
        require_params({"the system": system, "the safety set": self.safety, "the backup law": backup,
                        "the backup set": self.backup_set, "the exact closed loop": base_fcl}, self.params)
        self.steps = _steps(horizon, dt)
        self.horizon, self.dt = float(horizon), float(dt)
        self.integrator = integrator
        self.domain = check_domain(self.safety, domain)
        self._fixed = None if self.params else self._bind(None)
        for b in self.samples():
            if b.system is not system:
                b.system.check()
            _check_backup_law(b.system, b.backup, b.safety, self.domain)
            _check_backup_set(b.backup_set, b.safety, system.n, self.domain)
            states = sample_set(b.safety, 256, domain=self.domain, seed=5)
            rollout.check(b.system, b.backup, b.f_cl, states)
            if check_backup_set:
                for sys_j in b.scenarios():
                    _check_backup_set_sound(sys_j, b.backup, b.backup_set, b.safety, self.horizon, self.dt,
                                            self.domain, invariant)

    @property
    def vertices(self) -> np.ndarray | None:
        """(V, n) disturbance vertices of the rollout strategy, or None."""
        return self.rollout.vertices

    def _bind(self, p) -> Bound:
        system, backup = bind(self.system, p), bind(self.backup, p)
        return Bound(system, self.safety.bind(p), backup, self.backup_set.bind(p),
                     self.rollout.closed_loop(system, backup, p), self.rollout.vertices,
                     getattr(self.rollout, "matrix", None))

    def bind(self, p=None) -> Bound:
        """The problem for parameters p (traced inside a filter call; None without parameters).

        Args:
            p (Any): Per-call parameters, or None.

        Returns:
            Bound: the parameter-free system, sets, backup law and closed loop.
        """
        return self._fixed if self._fixed is not None else self._bind(p)

    def samples(self) -> list[Bound]:
        """The problem at each parameter value the checks and margins cover (the example, the range's samples)."""
        if self.params is None:
            return [self._fixed]
        values = [self.params.example] + ([] if self.param_range is None else self.param_range.samples())
        return [self._bind(p) for p in values]

    def check_params(self, p):
        """p checked against the example (structure, shapes) and the declared range; as NumPy leaves.

        Args:
            p (Any): Parameters with the example's structure.

        Returns:
            (Any): ``p`` as NumPy leaves of the example's dtypes.

        Raises:
            ValueError: Structure, shape or dtype differs, NaN/inf, or ``p`` is outside ``param_range``.
        """
        p = self.params.check(p)
        if self.param_range is not None:
            self.param_range.check(p)
        return p

    def margins(self, epsilon, eta: float) -> Margins:
        """Theorem 1 tightening for constraint times eta apart (see ``tightening``): the largest over every
        parameter sample and disturbance vertex.

        Args:
            epsilon (str | float | array_like): ``'theorem1'``, ``'theorem1-lipschitz'``, or given numbers
                (scalar or ``(N_s,)``).
            eta: Spacing of the constraint times, in seconds.

        Returns:
            Margins with ``eps`` of shape ``(N_s,)``.
        """
        out = None
        for b in self.samples():
            for sys_j in b.scenarios():
                m = tightening(sys_j, b.safety, b.backup, epsilon, eta, self.domain)
                out = m if out is None else _worst_margins(out, m)
        return out

    def integration_error(self, interpolate: int) -> np.ndarray:
        """analysis.integration_error, the largest over parameter samples and disturbance vertices.

        Args:
            interpolate: The filter's dense-output factor.

        Returns:
            The sampled integration error of each h_i, shape ``(N_s,)``.
        """
        return np.max([integration_error(sys_j, b.safety, b.backup, self.horizon, self.dt, self.integrator,
                                         interpolate, domain=self.domain)
                       for b in self.samples() for sys_j in b.scenarios()], axis=0)


def _worst_margins(a: Margins, b: Margins) -> Margins:
    """Elementwise the larger of two tightenings (and of the bounds behind them)."""
    mx = lambda u, v: None if u is None else np.maximum(u, v)  # noqa: E731
    return a._replace(eps=np.maximum(a.eps, b.eps), L_h=mx(a.L_h, b.L_h), L_phi=max(a.L_phi, b.L_phi),
                      rate=mx(a.rate, b.rate), samples=a.samples + b.samples,
                      lipschitz_exact=a.lipschitz_exact and b.lipschitz_exact)


class ParamRange:
    """A declared box of parameter values (lower, upper pytrees like the example), sampled and enforced."""

    def __init__(self, spec: ParamSpec | None, bounds, samples: int = 6, seed: int = 0):
        if spec is None:
            raise ValueError("param_range needs params=<an example> too")
        try:
            lo, hi = bounds
        except (TypeError, ValueError):
            raise ValueError("param_range must be a pair (lower, upper) of pytrees like params") from None
        self.lo, self.hi = spec.check(lo), spec.check(hi)
        pairs = list(zip(jax.tree.leaves(self.lo), jax.tree.leaves(self.hi)))
        if any(np.any(a > b) for a, b in pairs):
            raise ValueError("param_range: lower > upper in some entry")
        ex = jax.tree.leaves(spec.example)
        if any(np.any(e < a) or np.any(e > b) for e, (a, b) in zip(ex, pairs)):
            raise ValueError("the params example lies outside param_range")
        self.spec, self.count, self.seed = spec, int(samples), seed

    def samples(self) -> list:
        """lower, upper and ``samples`` uniform draws in between (leaves of integer dtype rounded)."""
        rng = np.random.default_rng(self.seed)
        out = [self.lo, self.hi]
        for _ in range(self.count):
            out.append(jax.tree.map(lambda a, b: (a + (b - a) * rng.random(np.shape(a))).astype(np.asarray(a).dtype),
                                    self.lo, self.hi))
        return out

    def check(self, p) -> None:
        for i, (v, a, b) in enumerate(zip(jax.tree.leaves(p), jax.tree.leaves(self.lo), jax.tree.leaves(self.hi))):
            if np.any(v < a) or np.any(v > b):
                raise ValueError(f"params leaf {i} lies outside the declared param_range (the margins and checks "
                                 f"cover [{np.min(a)}, {np.max(b)}] there): got {v}")


class UsesBackupProblem:
    """The backup problem's parts as read-only attributes of a filter (``filt.safety``, ``filt.steps``, ...)."""

    problem: BackupProblem
    system = property(lambda self: self.problem.system)
    safety = property(lambda self: self.problem.safety)
    backup = property(lambda self: self.problem.backup)
    backup_set = property(lambda self: self.problem.backup_set)
    horizon = property(lambda self: self.problem.horizon)
    dt = property(lambda self: self.problem.dt)
    steps = property(lambda self: self.problem.steps)
    integrator = property(lambda self: self.problem.integrator)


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
