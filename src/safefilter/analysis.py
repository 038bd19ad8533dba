"""Set-level analysis: the safe backward image on grids (eqs. (14), (17)) and
the Theorem 1 tightening margins from Lipschitz bounds."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._config import ensure_x64
from .batch import CHUNK, batch_map, batch_max, closed_loop, inside, memoized
from .flow import check_interpolate, dense_step, integrate, rollout_observe, time_to_safety
from .sets import Intersection, PointCloud, Set, as_set
from .systems import ControlAffine

Array = jax.Array

#: Factor applied to sampled suprema (speed, gradient norms). Sampling a
#: continuous function on a compact set under-estimates its supremum; on the
#: low-dimensional sets used here 20000 samples come within a few percent,
#: and the factor covers that gap. It is an engineering margin, not a proof.
SAMPLED_SUP_FACTOR = 1.2


def check_domain(safety: Set, domain):
    """Validate a sampling domain (lower, upper) for ``safety``: None, or two (n,) arrays with lower < upper.

    A domain that does not cover the safety set's bounding box samples only
    part of the set, and Theorem 1's margins are suprema over all of it: that
    is warned about (the margins may be under-estimated).

    Args:
        safety: The safety set the domain is for.
        domain (tuple | None): ``(lower, upper)``, two ``(n,)`` arrays, or None.

    Returns:
        (tuple | None): ``(lower, upper)`` as float64 arrays, or None.

    Raises:
        ValueError: Not a pair of ``(n,)`` arrays, not finite, or not ``lower < upper``.
    """
    if domain is None:
        return None
    try:
        lo, hi = (np.asarray(d, dtype=np.float64) for d in domain)
    except (TypeError, ValueError) as e:
        raise ValueError(f"domain must be a pair (lower, upper) of arrays of shape ({safety.n},): {e}") from None
    if lo.shape != (safety.n,) or hi.shape != (safety.n,):
        raise ValueError(f"domain must be (lower, upper) with shapes ({safety.n},), got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise ValueError(f"domain must be finite with lower < upper, got lower={lo}, upper={hi}")
    slo, shi = safety.bounds()
    short = (np.isfinite(slo) & (lo > slo)) | (np.isfinite(shi) & (hi < shi))
    if short.any():
        import warnings

        warnings.warn(
            f"domain {lo.tolist()}..{hi.tolist()} does not cover the safety set's bounding box "
            f"{slo.tolist()}..{shi.tolist()} (coordinates {np.nonzero(short)[0].tolist()}): Theorem 1 margins "
            "sampled on it may be under-estimated", stacklevel=3)
    return lo, hi


def _sampling_box(safety: Set, domain) -> tuple[np.ndarray, np.ndarray]:
    if domain is not None:
        lo, hi = (np.asarray(d, dtype=np.float64) for d in domain)
        if lo.shape != (safety.n,) or hi.shape != (safety.n,):
            raise ValueError(f"domain must be (lower, upper) with shapes ({safety.n},), got {lo.shape}, {hi.shape}")
    else:
        lo, hi = safety.bounds()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(
            "the safety set is unbounded in some direction, so it cannot be sampled: pass "
            "domain=(lower, upper), a box containing the states of interest"
        )
    return lo, hi


def sample_set(safety: Set, count: int, *, domain=None, seed: int = 0) -> np.ndarray:
    """Uniform samples of the set: rejection from its sampling box (the domain, else its bounding box).

    Args:
        safety: The set to sample.
        count: Candidate points drawn in the box (those inside the set are kept).
        domain (tuple | None): Sampling box ``(lower, upper)`` of two ``(n,)`` arrays; default None:
            the set's bounding box.
        seed: Random seed. Default 0.

    Returns:
        The samples inside the set, shape ``(k, n)`` with ``k <= count``.

    Raises:
        ValueError: The box is unbounded (pass ``domain``), or no sample lies in the set.
    """
    lo, hi = _sampling_box(safety, domain)
    rng = np.random.default_rng(seed)
    X = lo + (hi - lo) * rng.random((count, lo.shape[0]))
    keep = inside(safety, X)
    if not keep.any():
        raise ValueError("no sample of the sampling box lies in the set: is the set empty?")
    return X[keep]


#: Sets with more components than this are evaluated after a rollout, vectorised over its states (inside
#: XLA CPU's fused rollout loop thousands of components per step run ~5x slower: benchmarks/point_cloud.py).
MANY_COMPONENTS = 64


def sampled_map(fn: Callable, X, chunk: int = CHUNK):
    """fn at every row of X, stacked (batch.batch_map: one compiled chunk program per fn, reused)."""
    return batch_map(fn, X, chunk)


def sampled_max(fn: Callable, X, chunk: int = CHUNK):
    """max over the rows x of X of fn(x) (a pytree of arrays); memory of one chunk (batch.batch_max)."""
    return batch_max(fn, X, chunk)


class Margins(NamedTuple):
    """Theorem 1 tightening eps_i = R_i eta / 2 and the bounds behind it.

    Lemma 1 bounds |h_i(phi_t) - h_i(phi_s)| by sup |d/dt h_i(phi_t)| |t - s|;
    the paper bounds that rate by L_{h_i} L_phi. The rate itself,
    R_i = sup over the safety set of |grad h_i . f_cl|, is a bound just as valid
    (mean value theorem along the trajectory, which stays in the safety set)
    and often much smaller (a box face only sees one coordinate's speed).
    ``kind`` says which one eps uses: 'rate' (default) or 'lipschitz' (L_h L_phi).
    """

    eps: np.ndarray  # (N_s,) tightening per safety function
    L_h: np.ndarray  # (N_s,) Lipschitz constants of h_i
    L_phi: float  # max backup speed over the safety set, eq. (22)
    eta: float  # spacing of the constraint times
    lipschitz_exact: bool  # True if L_h is exact (e.g. a Box), False if sampled
    samples: int
    rate: np.ndarray | None = None  # (N_s,) R_i = sup |grad h_i . f_cl| (sampled x factor)
    kind: str = "given"
    integration: np.ndarray | None = None  # (N_s,) rollout error of h_i included in eps (integration_error)

    def __str__(self):
        def show(v, digits):  # a few values in full; many (a point cloud's) as their range
            v = np.asarray(v, float)
            if v.size <= 12:
                return str(np.round(v, digits).tolist())
            return f"{v.size} values in [{np.nanmin(v):.{digits}g}, {np.nanmax(v):.{digits}g}]"

        extra = ("" if self.integration is None else
                 f"; includes the rollout's integration error {np.format_float_scientific(np.max(self.integration), 2)}")
        if self.kind == "given":
            return f"tightening eps = {show(self.eps, 6)} (given){extra}"
        kind = "exact" if self.lipschitz_exact else f"sampled x{SAMPLED_SUP_FACTOR}"
        return (f"Theorem 1 margins ({self.kind}): eps = {show(self.eps, 6)}; rate bound "
                f"sup|grad h_i . f_cl| = {show(self.rate, 4)} (sampled x{SAMPLED_SUP_FACTOR}); "
                f"paper's bound L_h L_phi with L_h {kind} = {show(self.L_h, 4)}, "
                f"L_phi = {self.L_phi:.4f} (sampled x{SAMPLED_SUP_FACTOR}); {self.samples} states, "
                f"eta = {self.eta:g}{extra}")


def _speed_and_rate(system: ControlAffine, safety: Set, backup: Callable) -> Callable:
    """x -> (|f_cl(x)|_2, |grad h_i(x) . f_cl(x)|): L_phi's and the rate bound's integrands, one compile for both."""
    def make():
        f_cl = closed_loop(system, backup)

        def fn(x):
            dx = f_cl(x)
            return jnp.linalg.norm(dx), jnp.abs(safety.jacobian(x) @ dx)

        return fn

    return memoized("speed_rate", (system, safety, backup), make)


def _speed(system: ControlAffine, backup: Callable) -> Callable:
    """x -> |f_cl(x)|_2, L_phi's integrand (no Jacobian of h: a point cloud has thousands of rows)."""
    return memoized("speed", (system, backup), lambda: lambda x: jnp.linalg.norm(closed_loop(system, backup)(x)))


def max_backup_speed(system: ControlAffine, backup: Callable, safety: Set, *, samples: int = 20000,
                     domain=None, seed: int = 0) -> tuple[float, int]:
    """L_phi = sup over the safety set of |f(x) + g(x) u_b(x)|_2, eq. (22), by sampling x factor.

    Args:
        system: The control-affine system.
        backup: Backup law ``u_b(x) -> (m,)``.
        safety: The safety set sampled.
        samples: Candidate states. Default 20000.
        domain (tuple | None): Sampling box ``(lower, upper)``; default None: the set's bounding box.
        seed: Random seed. Default 0.

    Returns:
        ``(L_phi, count)``: the speed bound (state units per second) and the number of states used.
    """
    X = sample_set(safety, samples, domain=domain, seed=seed)
    return float(SAMPLED_SUP_FACTOR * sampled_max(_speed(system, backup), X)), X.shape[0]


def lipschitz_constants(safety: Set, *, samples: int = 20000, domain=None, seed: int = 0) -> tuple[np.ndarray, bool]:
    """Per-component Lipschitz constants of h_i: exact if the set knows them, else sampled |grad h_i| x factor.

    Args:
        safety: The set.
        samples: Candidate states when sampling. Default 20000.
        domain (tuple | None): Sampling box ``(lower, upper)``; default None: the set's bounding box.
        seed: Random seed. Default 0.

    Returns:
        ``(L_h, exact)``: constants of shape ``(N,)`` and whether they are exact.
    """
    exact = safety.lipschitz()
    if exact is not None:
        return np.asarray(exact, float), True
    X = sample_set(safety, samples, domain=domain, seed=seed + 1)
    grad_norms = memoized("grad_norms", (safety,), lambda: lambda x: jnp.linalg.norm(safety.jacobian(x), axis=1))
    return SAMPLED_SUP_FACTOR * sampled_max(grad_norms, X), False


def theorem1_margins(system: ControlAffine, safety: Set, backup: Callable, eta: float, *, kind: str = "rate",
                     samples: int = 20000, domain=None, seed: int = 0) -> Margins:
    """The smallest tightening eps_i that Theorem 1 allows: R_i eta / 2 ('rate') or L_hi L_phi eta / 2 ('lipschitz').

    ``eta``: the spacing of the constraint times [s]; the rates and Lipschitz constants are sampled at
    ``samples`` states of the safety set (``domain=(lower, upper)`` when it is unbounded), seeded by ``seed``.
    L_phi (max_backup_speed) and the rates R_i are suprema over the same samples: one pass computes both.
    Returns Margins (eps: one entry per component of the safety set's h, in h's units).

    Args:
        system: The control-affine system.
        safety: The safety set (a Set or callable ``h(x)``).
        backup: Backup law ``u_b(x) -> (m,)``.
        eta: Spacing of the constraint times, in seconds.
        kind: ``'rate'`` (default: R_i) or ``'lipschitz'`` (the paper's L_{h_i} L_phi).
        samples: States sampled in the safety set. Default 20000.
        domain (tuple | None): Sampling box ``(lower, upper)`` of two ``(n,)`` arrays; needed when the
            safety set is unbounded. Default None: its bounding box.
        seed: Random seed. Default 0.

    Returns:
        Margins: ``eps`` of shape ``(N_s,)`` and the bounds behind it.

    Raises:
        ValueError: ``kind`` is unknown, or the safety set is unbounded and no ``domain`` is given.
    """
    ensure_x64()
    if kind not in ("rate", "lipschitz"):
        raise ValueError(f"kind must be 'rate' or 'lipschitz', got {kind!r}")
    safety = as_set(safety, system.n)
    parts = list(safety.sets) if isinstance(safety, Intersection) else [safety]
    if any(isinstance(q, PointCloud) for q in parts):
        return _cloud_margins(system, parts, safety, backup, eta, kind, samples, domain, seed)
    L_h, exact = lipschitz_constants(safety, samples=samples, domain=domain, seed=seed)
    X = sample_set(safety, samples, domain=domain, seed=seed)
    speed, rate = sampled_max(_speed_and_rate(system, safety, backup), X)
    L_phi, count = float(SAMPLED_SUP_FACTOR * speed), X.shape[0]
    rate = np.minimum(SAMPLED_SUP_FACTOR * rate, L_h * L_phi)  # never looser than the paper's bound
    bound = rate if kind == "rate" else L_h * L_phi
    return Margins(bound * eta / 2.0, L_h, L_phi, float(eta), exact, count, rate, kind)


def _cloud_margins(system, parts, safety, backup, eta, kind, samples, domain, seed) -> Margins:
    """theorem1_margins for a safety set with PointCloud parts, part by part (no N x n Jacobians sampled).

    A point cloud's margin inflates the radius by delta = v eta / 2, v the
    sampled sup of the speed of its coordinates under the backup law: a
    point at distance >= r + delta at a constraint time t_k is >= r away over
    [t_k - eta / 2, t_k + eta / 2], i.e. eps_i = 2 r delta + delta^2 for all
    i. Its rate is reported as 2 eps / eta, its Lipschitz constant as NaN
    (unbounded; the rule needs none). Other parts get the usual margins.
    """
    X = sample_set(safety, samples, domain=domain, seed=seed)  # max_backup_speed's samples: sampled once
    L_phi, count = float(SAMPLED_SUP_FACTOR * sampled_max(_speed(system, backup), X)), X.shape[0]
    f_cl = closed_loop(system, backup)
    L_h, rate, exact = [], [], True
    for part in parts:
        if isinstance(part, PointCloud):
            v = SAMPLED_SUP_FACTOR * float(sampled_max(lambda x: jnp.linalg.norm(f_cl(x)[part.coords]), X))
            delta = v * eta / 2.0
            N = part.num_constraints
            L_h.append(np.full(N, np.nan))
            rate.append(np.full(N, (2.0 * part.radius + delta) * v))  # eps = rate eta / 2 = 2 r delta + delta^2
            continue
        lip, ex = lipschitz_constants(part, samples=samples, domain=domain, seed=seed)
        exact &= ex
        r = SAMPLED_SUP_FACTOR * sampled_max(lambda x: jnp.abs(part.jacobian(x) @ f_cl(x)), X)
        L_h.append(lip)
        rate.append(np.minimum(r, lip * L_phi))  # never looser than the paper's bound
    L_h, rate = np.concatenate(L_h), np.concatenate(rate)
    bound = rate if kind == "rate" else np.where(np.isnan(L_h), rate, L_h * L_phi)
    return Margins(bound * eta / 2.0, L_h, L_phi, float(eta), exact, count, rate, kind)


def integration_error(system: ControlAffine, safety: Set, backup: Callable, horizon: float, dt: float,
                      method: str = "rk4", interpolate: int = 1, *, samples: int = 2048, domain=None,
                      seed: int = 0) -> np.ndarray:
    """Sampled sup of |h_i(x_k) - h_i(x_ref(t_k))| over the constraint times, x SAMPLED_SUP_FACTOR.

    x_k is the filter's rollout (``method``, steps of ``interpolate`` * dt,
    Hermite-interpolated at every dt), x_ref RK4 at dt / 4. Initial states
    are sampled in the safety set; those whose reference trajectory leaves it
    are dropped (the filter's guarantee concerns trajectories that stay).
    Theorem 1 is stated for the exact flow; adding this to eps covers the
    difference between the exact and the computed flow at the constraint
    times (as far as sampling shows).

    Args:
        system: The control-affine system.
        safety: The safety set (sampled for initial states).
        backup: Backup law ``u_b(x) -> (m,)``.
        horizon: Horizon T, in seconds.
        dt: Constraint-time spacing, in seconds.
        method: The filter's integrator. Default ``'rk4'``.
        interpolate: The filter's dense-output factor. Default 1.
        samples: Candidate initial states. Default 2048.
        domain (tuple | None): Sampling box ``(lower, upper)``; default None: the set's bounding box.
        seed: Random seed. Default 0.

    Returns:
        The error bound of each h_i, shape ``(N_s,)``, in h's units.
    """
    ensure_x64()
    f_cl = system.closed_loop(backup)
    steps = _steps(horizon, dt)
    X = sample_set(safety, samples, domain=domain, seed=seed)
    D = np.zeros((system.n, 1))

    def error(x):  # (|h_i(x_k) - h_i(x_ref(t_k))| max over k, whether the reference stays in the safety set)
        ref = jax.vmap(safety.h)(integrate(f_cl, x, dt / 4, 4 * steps, "rk4")[::4])
        got = jax.vmap(safety.h)(rollout_observe(f_cl, x, D, dt, steps, lambda x, V, dx: x, 1, method,
                                                 interpolate=interpolate)[0])
        stays = jnp.all(jnp.isfinite(ref)) & (jnp.min(ref) >= 0)
        return jnp.where(stays, jnp.max(jnp.abs(got - ref), axis=0), 0.0), stays

    err, any_stays = sampled_max(error, X, chunk=256)
    if not any_stays:
        raise ValueError("no sampled state's backup trajectory stays in the safety set: is the SBI empty?")
    return SAMPLED_SUP_FACTOR * np.where(np.isfinite(err), err, np.inf)


class SBIValues(NamedTuple):
    """Safe backward image on a batch of states."""

    h_trajectory: Array  # h_{S_T}(x) = min_{t,i} h_i(phi_t(x)), eq. (17)
    h_backup_end: Array  # h_b(phi_T(x)), reachability (14)

    @property
    def value(self) -> Array:
        """min of both: >= 0 exactly on the (sampled) SBI S_T."""
        return jnp.minimum(self.h_trajectory, self.h_backup_end)

    @property
    def inside(self) -> Array:
        return self.value >= 0


def _steps(horizon: float, dt: float) -> int:
    if not (np.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be positive and finite, got {horizon}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive and finite, got {dt}")
    if dt > horizon:
        raise ValueError(f"dt = {dt} is larger than the horizon {horizon}")
    steps = int(round(horizon / dt))
    if abs(steps * dt - horizon) > 1e-9 * max(1.0, horizon):
        raise ValueError(f"horizon {horizon} is not a whole number of steps dt = {dt}")
    return steps


def sbi_value_fn(f_cl: Callable, safety: Set, backup_set: Set, dt: float, steps: int, method: str = "rk4",
                 interpolate: int = 1):
    """x0 -> (h_{S_T}(x0) (17), h_b(phi_T(x0)) (14)) from one rollout carrying the running min of h.

    h is checked every ``dt``; with ``interpolate = c`` the integrator steps
    c dt and the times in between come from the cubic Hermite interpolant
    (flow.dense_step). Nothing is stored per step; used by
    ``safe_backward_image`` and the blending filter.

    Args:
        f_cl: Closed-loop field ``f_cl(x) -> (n,)``.
        safety: Safety set S.
        backup_set: Backup set S_b.
        dt: Step at which h is checked, in seconds.
        steps: Number of dt steps (the horizon is ``steps * dt``).
        method: Integrator. Default ``'rk4'``.
        interpolate: Dense-output factor, dividing ``steps``. Default 1.

    Returns:
        (Callable): ``x0 (n,) -> (h_S_T, h_b_end)``, two scalars (NaN where the rollout is not finite).
    """
    c = check_interpolate(interpolate, steps)
    if safety.num_constraints > MANY_COMPONENTS:  # store the states, evaluate every h_i after the loop
        def values_many(x0):
            def body(carry, _):
                x, fx = carry
                x, fx, xs, _ = dense_step(f_cl, x, fx, c * dt, c, method)
                return (x, fx), xs

            (xT, _), xs = jax.lax.scan(body, (x0, f_cl(x0)), None, length=steps // c)
            hmin = jnp.min(safety.h_batch(jnp.concatenate([x0[None], xs.reshape(-1, x0.shape[0])])))
            ok = jnp.all(jnp.isfinite(xT))
            return jnp.where(ok, hmin, jnp.nan), jnp.where(ok, jnp.min(backup_set.h(xT)), jnp.nan)

        return values_many

    def values(x0):
        def body(carry, _):
            x, fx, hmin = carry
            x, fx, xs, _ = dense_step(f_cl, x, fx, c * dt, c, method)
            return (x, fx, jnp.minimum(hmin, jnp.min(jax.vmap(safety.h)(xs)))), None

        carry0 = (x0, f_cl(x0), jnp.min(safety.h(x0)))
        (xT, _, hmin), _ = jax.lax.scan(body, carry0, None, length=steps // c)
        # NaN/inf in any rollout state persists to x_T: report NaN rather than a value a set's h may mask
        ok = jnp.all(jnp.isfinite(xT))
        return jnp.where(ok, hmin, jnp.nan), jnp.where(ok, jnp.min(backup_set.h(xT)), jnp.nan)

    return values


class SafeBackwardImage:
    """The SBI S_T = R_T cap Omega_T (Def. 3) as a compiled batch evaluator: ``sbi(grid) -> SBIValues``.

    Build once, call on many grids (the compile, ~0.3-1 s, happens on the first
    call). Each state's rollout uses ``method`` with step ``dt`` (or
    ``interpolate`` * dt, Hermite-interpolated at every dt: see sbi_value_fn)
    and h is evaluated every dt. States are vmapped in chunks of ``chunk``:
    small chunks keep the scan's working set in cache (256 was fastest on the
    benchmark machine, 4x faster than 4096).

    Args:
        system: The control-affine system.
        safety: Safety set S (a Set or callable ``h(x)``).
        backup: Backup law ``u_b(x) -> (m,)``.
        backup_set: Backup set S_b (a Set or callable ``h_b(x)``).
        horizon: Horizon T, in seconds; a whole number of ``dt`` steps.
        dt: Rollout step, in seconds (h evaluated every dt).
        method: Integrator, ``'rk4'`` (default), ``'heun'`` or ``'euler'``.
        interpolate: Dense-output factor (RK steps of interpolate * dt). Default 1.
        chunk: States per vmapped chunk. Default 256.
    """

    def __init__(self, system: ControlAffine, safety: Set | Callable, backup: Callable, backup_set: Set | Callable,
                 horizon: float, dt: float, *, method: str = "rk4", interpolate: int = 1, chunk: int = 256):
        ensure_x64()
        self.n = system.n
        safety, backup_set = as_set(safety, system.n), as_set(backup_set, system.n)
        one = sbi_value_fn(system.closed_loop(backup), safety, backup_set, dt, _steps(horizon, dt), method,
                           interpolate)
        self._values = jax.jit(jax.vmap(one))
        self.chunk = max(1, int(chunk))

    def __call__(self, grid, progress: bool = False) -> SBIValues:
        """h_{S_T} (17) and h_b o phi_T (14) at every state of ``grid`` (shape (..., n)), each shaped grid.shape[:-1].

        Args:
            grid (array_like): States, shape ``(..., n)``.
            progress: Show a tqdm progress bar over the chunks. Default False.

        Returns:
            SBIValues with ``h_trajectory`` and ``h_backup_end``, each of shape ``grid.shape[:-1]``.

        Raises:
            ValueError: The last axis of ``grid`` is not of size n.
        """
        grid = jnp.asarray(grid, dtype=jnp.float64)
        if grid.shape[-1] != self.n:
            raise ValueError(f"grid must have last axis of size n = {self.n}, got shape {grid.shape}")
        X = grid.reshape(-1, self.n)
        total = X.shape[0]
        chunk = min(self.chunk, total)
        pad = (-total) % chunk  # pad the last chunk: one compiled shape for every chunk
        X = jnp.concatenate([X, jnp.broadcast_to(X[:1], (pad, self.n))]) if pad else X
        chunks = range(0, X.shape[0], chunk)
        if progress:
            from tqdm import tqdm

            chunks = tqdm(chunks, desc="SBI", unit="chunk")
        out = [self._values(X[i:i + chunk]) for i in chunks]
        h_traj = jnp.concatenate([o[0] for o in out])[:total].reshape(grid.shape[:-1])
        h_end = jnp.concatenate([o[1] for o in out])[:total].reshape(grid.shape[:-1])
        return SBIValues(h_traj, h_end)


def safe_backward_image(system: ControlAffine, safety: Set | Callable, backup: Callable, backup_set: Set | Callable,
                        horizon: float, dt: float, grid, *, method: str = "rk4", interpolate: int = 1,
                        chunk: int = 256, progress: bool = False) -> SBIValues:
    """Evaluate the SBI at every state of ``grid`` once (see SafeBackwardImage, to reuse the compiled evaluator).

    Returns h_{S_T} (17) and h_b o phi_T (14), each shaped grid.shape[:-1];
    a state is in the SBI where both are >= 0.

    Args:
        system: The control-affine system.
        safety: Safety set S (a Set or callable ``h(x)``).
        backup: Backup law ``u_b(x) -> (m,)``.
        backup_set: Backup set S_b (a Set or callable ``h_b(x)``).
        horizon: Horizon T, in seconds; a whole number of ``dt`` steps.
        dt: Rollout step, in seconds.
        grid (array_like): States, shape ``(..., n)``.
        method: Integrator, ``'rk4'`` (default), ``'heun'`` or ``'euler'``.
        interpolate: Dense-output factor. Default 1.
        chunk: States per vmapped chunk. Default 256.
        progress: Show a tqdm progress bar. Default False.

    Returns:
        SBIValues, each field of shape ``grid.shape[:-1]`` (``.inside``: membership).

    Raises:
        ValueError: The last axis of ``grid`` is not of size n, or ``horizon``/``dt`` are invalid.
    """
    return SafeBackwardImage(system, safety, backup, backup_set, horizon, dt, method=method,
                             interpolate=interpolate, chunk=chunk)(grid, progress)


def grid_2d(lower, upper, num: int | tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, Y, states) for a num x num grid over the box [lower, upper] in 2-D.

    ``num``: points per axis (or (nx, ny)). X, Y: (ny, nx) meshgrid; states: (ny, nx, 2).

    Args:
        lower (array_like): Lower corner ``(x_lo, y_lo)``, shape ``(2,)``.
        upper (array_like): Upper corner ``(x_hi, y_hi)``, shape ``(2,)``.
        num: Points per axis, or ``(nx, ny)``.

    Returns:
        ``(X, Y, states)`` with X, Y of shape ``(ny, nx)`` and states of shape ``(ny, nx, 2)``.
    """
    nx, ny = (num, num) if np.isscalar(num) else num
    xs = np.linspace(lower[0], upper[0], nx)
    ys = np.linspace(lower[1], upper[1], ny)
    X, Y = np.meshgrid(xs, ys)
    return X, Y, np.stack([X, Y], -1)


class SBRSValues(NamedTuple):
    """Safe backward reachable set (32) on a batch of states."""

    time_to_safety: Array  # T_b(x) (28): 0 in S_b, inf if S_b is not reached within T
    h_trajectory: Array  # min over [0, T] and i of h_i(phi_t(x)) (Omega_T, (13))
    cos_transversality: Array  # cos~(x) (34) at the crossing (1 in S_b)
    eps_b: float

    @property
    def inside(self) -> Array:
        """In (32) (reached within T, safe, transversal), or already in S_b and safe."""
        reach = jnp.isfinite(self.time_to_safety)
        crossing_ok = (self.time_to_safety == 0) | (self.cos_transversality >= self.eps_b)
        return reach & crossing_ok & (self.h_trajectory >= 0)


def safe_backward_reachable_set(system: ControlAffine, safety, backup: Callable, backup_set, horizon: float,
                                dt: float, grid, *, eps_b: float = 0.05, method: str = "rk4", chunk: int = 256,
                                bisect_iters: int = 40, progress: bool = False) -> SBRSValues:
    """Evaluate the safe backward reachable set (32) of Sec. IV at every state of ``grid`` (..., n).

    Rollouts of the backup law for ``horizon`` [s] in steps of ``dt`` (``method``); ``eps_b``: the
    transversality margin of (34); the crossing time of S_b's boundary is bisected ``bisect_iters`` times.
    Returns SBRSValues, each field shaped grid.shape[:-1] (``.inside``: membership).

    Args:
        system: The control-affine system.
        safety (Set | Callable): Safety set S.
        backup: Backup law ``u_b(x) -> (m,)``.
        backup_set (Set | Callable): Backup set S_b, given by one function h_b.
        horizon: Horizon T, in seconds.
        dt: Rollout step, in seconds.
        grid (array_like): States, shape ``(..., n)``.
        eps_b: Transversality margin of (34). Default 0.05.
        method: Integrator. Default ``'rk4'``.
        chunk: States per vmapped chunk. Default 256.
        bisect_iters: Bisection steps of the crossing time. Default 40.
        progress: Show a tqdm progress bar. Default False.

    Returns:
        SBRSValues, each array field of shape ``grid.shape[:-1]``.
    """

    ensure_x64()
    safety = as_set(safety, system.n)
    backup_set = as_set(backup_set, system.n)
    steps = _steps(horizon, dt)
    grid = jnp.asarray(grid, dtype=jnp.float64)
    f_cl = system.closed_loop(backup)
    h_b = backup_set.h

    def cos_at(y):
        gh = jax.grad(lambda z: jnp.min(h_b(z)))(y)
        fy = f_cl(y)
        return jnp.sum(gh * fy) / (jnp.linalg.norm(gh) * jnp.linalg.norm(fy) + 1e-300)

    @jax.jit
    def values(X):
        def one(x):
            xs, _, hb, T_b, reached, x_bar, _, _ = time_to_safety(
                f_cl, h_b, x, jnp.zeros((system.n, 1)), dt, steps, method, bisect_iters)
            in_bs = hb[0] >= 0
            T = jnp.where(in_bs, 0.0, jnp.where(reached, T_b, jnp.inf))
            return T, jnp.min(jax.vmap(safety.h)(xs)), jnp.where(in_bs, 1.0, cos_at(x_bar))

        return jax.vmap(one)(X)

    X = grid.reshape(-1, system.n)
    total = X.shape[0]
    chunk = max(1, min(int(chunk), total))
    pad = (-total) % chunk
    X = jnp.concatenate([X, jnp.broadcast_to(X[:1], (pad, system.n))]) if pad else X
    chunks = range(0, X.shape[0], chunk)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc="SBRS", unit="chunk")
    out = [values(X[i:i + chunk]) for i in chunks]
    T, hmin, cos = (jnp.concatenate([o[j] for o in out])[:total].reshape(grid.shape[:-1]) for j in range(3))
    return SBRSValues(T, hmin, cos, float(eps_b))
