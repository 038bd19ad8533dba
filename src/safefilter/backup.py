"""Backup laws u_b (smooth, into U: Assumption 2 / Sec. III-B2) and backup sets."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from .batch import batch_map, h_extent, memoized
from .params import bind, is_parametric
from .sets import Ellipsoid, Set
from .systems import ControlAffine, matvec

Array = jax.Array


def smooth_saturation(v: Array, lo, hi) -> Array:
    """Smooth map of R^m into the open box (lo, hi): c + r tanh((v - c) / r).

    Slope 1 at the box centre c, so a linear law keeps its gain near the
    equilibrium; C-infinity, as the sensitivity ODE (19) needs.

    Args:
        v: Input(s) to saturate, shape ``(m,)`` (or broadcasting against ``lo``/``hi``).
        lo (array_like): Lower bounds, shape ``(m,)``.
        hi (array_like): Upper bounds, shape ``(m,)``; where ``hi == lo`` the output is that bound.

    Returns:
        The saturated input, same shape as ``v``, strictly inside ``(lo, hi)``.
    """
    lo = jnp.asarray(lo)
    hi = jnp.asarray(hi)
    c = 0.5 * (lo + hi)
    r = 0.5 * (hi - lo)
    r_safe = jnp.where(r > 0, r, 1.0)
    return jnp.where(r > 0, c + r * jnp.tanh((v - c) / r_safe), c)


@dataclass(frozen=True)
class LinearBackup:
    """u = u_ref - K (x - x_ref), eq. (27) with an optional operating point.

    Call ``.saturated(system)`` for the smooth, input-bounded version the
    implicit filter needs. ``law(x)`` maps a state ``(n,)`` to an input ``(m,)``.

    Args:
        K: Gain matrix, shape ``(m, n)`` (a 1-D gain is read as ``(1, n)``).
        x_ref: Operating-point state, shape ``(n,)``; default None: zeros.
        u_ref: Operating-point input, shape ``(m,)``; default None: zeros.

    Raises:
        ValueError: ``x_ref`` or ``u_ref`` does not match the shape of ``K``.
    """

    K: np.ndarray
    x_ref: np.ndarray | None = None
    u_ref: np.ndarray | None = None

    def __post_init__(self):
        K = np.atleast_2d(np.asarray(self.K, dtype=np.float64))
        object.__setattr__(self, "K", K)
        m, n = K.shape
        x_ref = np.zeros(n) if self.x_ref is None else np.asarray(self.x_ref, dtype=np.float64)
        u_ref = np.zeros(m) if self.u_ref is None else np.asarray(self.u_ref, dtype=np.float64)
        if x_ref.shape != (n,) or u_ref.shape != (m,):
            raise ValueError(f"LinearBackup: K is {K.shape}, so x_ref must be ({n},) and u_ref ({m},)")
        object.__setattr__(self, "x_ref", x_ref)
        object.__setattr__(self, "u_ref", u_ref)

    def __call__(self, x: Array) -> Array:
        return self.u_ref - matvec(self.K, x - self.x_ref)

    def saturated(self, system: ControlAffine) -> "SaturatedBackup":
        """This law smoothly saturated into ``system``'s input box (see ``saturate``).

        Args:
            system: The system whose ``u_min``/``u_max`` bound the output.

        Returns:
            A SaturatedBackup, ``x (n,) -> u (m,)``.
        """
        return SaturatedBackup(self, system.u_min, system.u_max)


@dataclass(frozen=True)
class SaturatedBackup:
    """smooth_saturation(law(x)) into [lo, hi]: any law made smooth and admissible.

    Args:
        law: ``law(x) -> (m,)`` (or ``law(x, p)``), written in ``jax.numpy``.
        lo: Lower input bounds, shape ``(m,)``.
        hi: Upper input bounds, shape ``(m,)``.
    """

    law: Callable[[Array], Array]
    lo: np.ndarray
    hi: np.ndarray

    def __call__(self, x: Array) -> Array:
        return smooth_saturation(self.law(x), self.lo, self.hi)

    @property
    def parametric(self) -> bool:
        """Whether the wrapped law takes per-call parameters (x, p)."""
        return is_parametric(self.law)

    def bind(self, p) -> "SaturatedBackup":
        return SaturatedBackup(bind(self.law, p), self.lo, self.hi) if self.parametric else self


def saturate(law: Callable[[Array], Array], system: ControlAffine) -> SaturatedBackup:
    """Wrap any smooth callable law(x) into the system's input box, smoothly.

    Args:
        law: ``law(x) -> (m,)`` (or ``law(x, p)``) in ``jax.numpy``.
        system: The system whose ``u_min``/``u_max`` bound the output.

    Returns:
        A SaturatedBackup, callable ``x (n,) -> u (m,)`` with u inside the input box.
    """
    return SaturatedBackup(law, system.u_min, system.u_max)


class UnverifiedBackupSetWarning(UserWarning):
    """``lyapunov_backup_set(..., on_unverified="warn")`` returned a set that its checks did not verify."""


@dataclass(frozen=True)
class LyapunovReport:
    """How a Lyapunov backup set was found and checked.

    ``max_vdot_on_boundary``: the largest dV/dt found on {V = level} (grid plus
    Newton search); ``max_vdot_ratio``: the largest (dV/dt) / V found on the
    shells 0 < V <= level (negative: every sub-level set shrinks);
    ``linear_rate``: its exact limit at x_eq (the largest eigenvalue of
    L^T (A^T P + P A) L, L L^T = P^-1); ``worst_boundary_state``: where
    max_vdot_on_boundary was found; ``rollout_samples``: rollouts from the
    boundary; ``attempts``: levels verified (1 unless a verification found
    what the bisection missed); ``vdot_method``: what was searched, in words.
    """

    P: np.ndarray
    level: float
    level_inside_safety: float
    level_decrease: float
    closed_loop_eigenvalues: np.ndarray
    boundary_samples: int
    max_vdot_on_boundary: float
    rollout_min_hb: float
    verified: bool
    max_vdot_ratio: float = float("nan")
    linear_rate: float = float("nan")
    worst_boundary_state: np.ndarray | None = None
    rollout_samples: int = 0
    attempts: int = 1
    vdot_method: str = ""

    def __str__(self):
        return (
            f"backup set V(x) <= {self.level:.6g} (inside safety up to {self.level_inside_safety:.6g}, "
            f"V decreasing up to {self.level_decrease:.6g}); closed-loop eigenvalues "
            f"{np.round(self.closed_loop_eigenvalues, 4).tolist()}; max dV/dt on the boundary "
            f"{self.max_vdot_on_boundary:.3g} ({self.boundary_samples} samples + gradient ascent), "
            f"max (dV/dt)/V inside {self.max_vdot_ratio:.3g}; min h_b along {self.rollout_samples} rollouts "
            f"{self.rollout_min_hb:.3g}; verified={self.verified}"
        )


def _unit_sphere(n: int, count: int, seed: int, offset: float = 0.0) -> np.ndarray:
    if n == 1:
        return np.where(np.arange(count) % 2 == 0, 1.0, -1.0)[:, None]
    if n == 2:
        a = (np.arange(count) + offset) * (2 * np.pi / count)
        return np.stack([np.cos(a), np.sin(a)], 1)
    z = np.random.default_rng(seed).standard_normal((count, n))
    return z / np.linalg.norm(z, axis=1, keepdims=True)


def _shell_directions(n: int, shells: int, samples: int, seed: int, L: np.ndarray,
                      extra: np.ndarray | None = None) -> np.ndarray:
    """(shells, samples, n) unit directions in the whitened coordinates u (x = x_eq + sqrt(c) r L u).

    Different directions on every shell (interleaved angles for n = 2); the
    first 2n of shell 0 are the ellipsoid's extreme points along each axis
    (where boxes bind): u = +-L^T e_j / |L^T e_j|, followed by +-``extra``
    (rows: unit directions, e.g. where the linearisation decreases V least).
    """
    Z = np.stack([_unit_sphere(n, samples, seed + 7919 * s, s / shells) for s in range(shells)])
    ext = L.T / np.linalg.norm(L.T, axis=0, keepdims=True)  # column j: L^T e_j / |.|
    special = np.vstack([ext.T, -ext.T] + ([] if extra is None else [extra, -extra]))
    k = min(samples, special.shape[0])
    Z[0, :k] = special[:k]
    return Z


def _sphere_maximiser(phi: Callable, Z: np.ndarray, keep: int, steps: int) -> Callable:
    """Multistart Riemannian trust-region Newton ascent of ``phi(u, c, r)`` over |u| = 1, compiled once.

    ``Z``: (S, N, n) unit directions, one group per shell. The returned
    ``run(c, radii, U_warm, r_warm)`` evaluates phi(Z[s, i], c, radii[s]) on the
    grid and starts from the ``keep`` best directions of every shell plus the
    warm starts (U_warm[j], r_warm[j]) (directions found earlier, at their own
    radius). Each start takes ``steps`` regularised Newton steps on its sphere:
    with the Riemannian gradient g_t = (I - u u^T) grad phi and Hessian
    H_t = (I - u u^T) (Hess phi - (u . grad phi) I) (I - u u^T) (jax.grad;
    jax.hessian for n > 6, central differences of the gradient for n <= 6),
    d solves ((lam + mu) (I - u u^T) - H_t + u u^T) d = g_t with lam = 0 where
    that matrix is positive definite, else Gershgorin's bound on
    lambda_max(H_t) (so d ascends), and mu a per-start trust parameter
    (x0.3 after an improving step, x4 after a rejected one);
    u <- (u + d) / |u + d| only if phi increases. Newton, not plain gradient
    ascent, because V's shells can be badly conditioned: for a 16-integrator
    chain with Q = I (cond P ~ 1e8) 1000 gradient steps from 20 000 starts
    stay below the maximum that 10 Newton steps from 16 starts reach.
    c, radii and the warm starts are traced: one compilation serves a whole
    bisection. Returns (u, r, phi(u) for every start, grid max), NaN-propagating.
    """
    S, N, n = Z.shape
    eye = np.eye(n)

    vgrad = jax.vmap(jax.value_and_grad(phi), (0, None, None))
    probe = np.vstack([np.zeros(n), 1e-4 * np.eye(n), -1e-4 * np.eye(n)])

    def fgh(u, c, r):
        if n > 6:  # forward-over-reverse: cheaper to run than 2n + 1 gradients
            f, g = jax.value_and_grad(phi)(u, c, r)
            return f, g, jax.hessian(phi)(u, c, r)
        # small n: central differences of the autodiff gradient (error ~1e-8 relative, ample for a step
        # direction), which compiles like one gradient; jax.hessian through the Segway's rigid-body
        # model doubled the compile time, and compilation dominates there
        f, g = vgrad(u + probe, c, r)
        H = (g[1:n + 1] - g[n + 1:]) / 2e-4
        return f[0], g[0], 0.5 * (H + H.T)

    vfgh = jax.vmap(fgh, (0, None, 0))

    def newton_step(u, g, H, mu):
        Pt = eye - jnp.outer(u, u)
        gt = Pt @ g
        Ht = Pt @ H @ Pt - jnp.dot(u, g) * Pt
        # shift lam = 0 if mu Pt - H_t is positive definite on the tangent space (Cholesky succeeds), else
        # the Gershgorin bound on lambda_max(H_t): either way d ascends (no eigendecomposition: 20x cheaper)
        base = mu * Pt - Ht + jnp.outer(u, u)
        gersh = jnp.maximum(jnp.max(jnp.diag(Ht) + jnp.sum(jnp.abs(Ht), axis=1) - jnp.abs(jnp.diag(Ht))), 0.0)
        c0 = jnp.linalg.cholesky(base)
        c1 = jnp.linalg.cholesky(base + gersh * Pt)
        ch = jnp.where(jnp.all(jnp.isfinite(c0)), c0, c1)
        d = jax.scipy.linalg.cho_solve((ch, True), gt)
        v = u + d
        return v / jnp.sqrt(jnp.sum(v * v))

    @jax.jit
    def run(Zj, c, radii, U_warm, r_warm):  # Z an argument, not a constant: XLA would fold through it
        F = jax.vmap(jax.vmap(phi, (0, None, None)), (0, None, 0))(Zj, c, radii)  # (S, N)
        _, idx = jax.lax.top_k(jnp.where(jnp.isnan(F), jnp.inf, F), keep)  # NaN first: it must be seen
        U0 = jnp.concatenate([jnp.take_along_axis(Zj, idx[..., None], axis=1).reshape(S * keep, n), U_warm])
        r = jnp.concatenate([jnp.repeat(radii, keep), r_warm])
        B = U0.shape[0]

        def body(carry, k):
            u, f, g, H, mu, cand, nan = carry
            fc, gc, Hc = vfgh(cand, c, r)
            nan = nan | (jnp.isnan(fc) & jnp.all(jnp.isfinite(cand), axis=1))  # phi NaN at a real state
            up = fc > f
            mu = jnp.where(k == 0, jnp.sqrt(jnp.sum(gc * gc, axis=1)) + 1e-300, jnp.where(up, 0.3 * mu, 4.0 * mu))
            u, f = jnp.where(up[:, None], cand, u), jnp.where(up, fc, f)
            g, H = jnp.where(up[:, None], gc, g), jnp.where(up[:, None, None], Hc, H)
            return (u, f, g, H, mu, jax.vmap(newton_step)(u, g, H, mu), nan), None

        init = (U0, jnp.full(B, -jnp.inf), jnp.zeros((B, n)), jnp.zeros((B, n, n)), jnp.ones(B), U0,
                jnp.zeros(B, bool))
        (u, f, _, _, _, _, nan), _ = jax.lax.scan(body, init, jnp.arange(steps + 1))
        f = jnp.where(nan, jnp.nan, f)
        grid_max = jnp.where(jnp.any(jnp.isnan(F)), jnp.nan, jnp.max(F))
        return u, r, f, grid_max

    return lambda c, radii, U_warm, r_warm: run(Z, c, radii, U_warm, r_warm)


def _worst(f: np.ndarray, grid_max) -> float:
    """max of the ascent values and the grid maximum; NaN anywhere -> NaN (never verified)."""
    f = np.asarray(f)
    g = float(grid_max)
    if np.isnan(g) or np.any(np.isnan(f)):
        return float("nan")
    return max(float(np.max(f)), g)


def _bisect(ok: Callable[[float], bool], hi: float, rtol: float = 1e-3, max_iter: int = 60) -> float:
    """Largest c in (0, hi] with ok(c) (0.0 if none found), assuming ok is monotone."""
    if ok(hi):
        return hi
    lo = 0.0
    for _ in range(max_iter):
        if hi - lo <= rtol * hi:
            break
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


_ON_UNVERIFIED = ("raise", "warn", "ignore")


def lyapunov_backup_set(
    system: ControlAffine,
    backup: Callable[[Array], Array],
    safety: Set,
    x_eq,
    *,
    Q=None,
    P=None,
    samples: int = 2048,
    shells: int = 8,
    shrink: float = 0.98,
    verify_horizon: float = 5.0,
    verify_dt: float = 0.01,
    seed: int = 0,
    starts: int = 64,
    ascent_steps: int = 20,
    rollout_samples: int = 256,
    max_attempts: int = 6,
    on_unverified: str = "raise",
) -> tuple[Ellipsoid, LyapunovReport]:
    """Largest level set {(x-x_eq)^T P (x-x_eq) <= c} usable as a backup set, verified.

    Procedure (docs/theory.md, "Backup sets"). Write x = x_eq + sqrt(c) r L u
    with |u| = 1, L L^T = P^-1, so V(x) = c r^2 (shells are spheres in u).

    1. A = Df_cl(x_eq) by autodiff; it must be Hurwitz. P solves A^T P + P A = -Q
       (default Q = I; for an LQR backup, Q + K^T R K makes V the cost-to-go and
       usually a much larger set), unless ``P`` is given. The largest
       eigenvalue of L^T (A^T P + P A) L (the limit of (dV/dt)/V at x_eq,
       ``report.linear_rate``) must be < 0, else no small level decreases.
    2. c_safe: the largest c with the ellipsoid inside the safety set: exact
       for affine sets (Box): c_i = (C_i x_eq + d_i)^2 / (C_i P^-1 C_i^T);
       otherwise bisection on the maximum of -min_i h_i over the boundary,
       searched as in step 3.
    3. c_dec: bisection for the largest c <= c_safe with (dV/dt) / V < 0 on the
       ``shells`` shells V = c k / shells under the *nonlinear, saturated*
       backup law (so every sub-level set up to c decreases). The maximum is
       searched: ``samples`` directions per shell, the best starts / shells
       of each shell plus as many warm starts climb ``ascent_steps`` trust-region
       Newton steps on the sphere (``_sphere_maximiser``: jax.grad, vmapped,
       compiled once per call). States where dV/dt >= 0 was found are kept as
       witnesses: no level above them is tried again, and they are the warm
       starts of later searches.
    4. c = shrink * c_dec, verified: the search on the shells, on the shells
       half-way between them and on shells x samples fresh directions on the
       boundary (max dV/dt on V = c and max (dV/dt)/V inside must be < 0),
       and RK4 rollouts of the backup law (``verify_horizon``, ``verify_dt``)
       from ``rollout_samples`` boundary points plus the directions of all
       maximisers: h_b = c - |L^-1 (x - x_eq)|^2 >= -(1e-9 c + its rounding
       bound). If that fails, the bisection restarts below the smallest
       witness (or at shrink * c): ``max_attempts`` levels in all.

    If no level passes step 4: ``on_unverified="raise"`` (default) raises
    ValueError; ``"warn"`` returns the last level tried with
    ``report.verified = False`` and an ``UnverifiedBackupSetWarning``;
    ``"ignore"`` returns it silently. Errors of steps 1-3 (no equilibrium, not
    Hurwitz, P not a Lyapunov matrix, x_eq outside the safety set, no
    decreasing level) always raise. Sampling and local search are evidence,
    not proof; the report says what was searched and checked (``vdot_method``).
    Deterministic for a given ``seed``. Three compiled programs (f_cl and its
    Jacobian at x_eq, the sphere search, the rollouts; plus the safety search
    for a non-affine set), NumPy everywhere else: eager JAX ops would compile
    one program each (72 compiles before, 3 now for the pendulum). Its time
    is mostly compiling them: BENCHMARKS.md, "Construction", has it measured.

    Args:
        system: The control-affine system.
        backup: Smooth, input-bounded backup law ``u_b(x) -> (m,)`` (e.g. ``saturate(...)``).
        safety: The safety set the backup set must lie in.
        x_eq (array_like): Equilibrium of the closed loop f + g u_b, shape ``(n,)``.
        Q (array_like | None): Positive definite ``(n, n)`` right-hand side of A^T P + P A = -Q; default None: identity.
        P (array_like | None): Given Lyapunov matrix ``(n, n)`` (skips the Lyapunov solve); default None.
        samples: Directions sampled per shell (positive). Default 2048.
        shells: Number of shells 0 < V <= c checked for decrease (positive). Default 8.
        shrink: Factor in (0, 1) applied to the decreasing level. Default 0.98.
        verify_horizon: Length of the verification rollouts, in seconds. Default 5.0.
        verify_dt: RK4 step of the verification rollouts, in seconds. Default 0.01.
        seed: Random seed (the result is deterministic for a given seed). Default 0.
        starts: Newton-search starts (positive). Default 64.
        ascent_steps: Trust-region Newton steps per start. Default 20.
        rollout_samples: Boundary points rolled out in step 4. Default 256.
        max_attempts: Levels verified at most (positive). Default 6.
        on_unverified: ``'raise'`` (default), ``'warn'`` or ``'ignore'``: what to do when no level verifies.

    Returns:
        ``(backup_set, report)``: the Ellipsoid {(x - x_eq)^T P (x - x_eq) <= c} and a LyapunovReport.

    Raises:
        ValueError: Invalid options; x_eq not an equilibrium or outside the safety set; A not Hurwitz;
            P not a Lyapunov matrix; no decreasing level; or (``on_unverified='raise'``) no level verified.
    """
    from .flow import integrate

    if on_unverified not in _ON_UNVERIFIED:
        raise ValueError(f"on_unverified must be one of {_ON_UNVERIFIED}, got {on_unverified!r}")
    if not 0.0 < shrink < 1.0:
        raise ValueError(f"shrink must be in (0, 1), got {shrink}")
    for name, v in (("samples", samples), ("shells", shells), ("starts", starts), ("max_attempts", max_attempts)):
        if int(v) < 1:
            raise ValueError(f"{name} must be a positive integer, got {v}")
    if int(ascent_steps) < 0:
        raise ValueError(f"ascent_steps must be >= 0, got {ascent_steps}")
    if rollout_samples < 0:
        raise ValueError(f"rollout_samples must be >= 0, got {rollout_samples}")
    n = system.n
    x_eq = np.asarray(x_eq, dtype=np.float64)  # NumPy: every eager JAX op would compile a program of its own
    if x_eq.shape != (n,):
        raise ValueError(f"x_eq must have shape ({n},), got {x_eq.shape}")
    f_cl = system.closed_loop(backup)
    f_eq, A = map(np.asarray, jax.jit(lambda x: (f_cl(x), jax.jacfwd(f_cl)(x)))(x_eq))  # one compile
    if not np.allclose(f_eq, 0.0, atol=1e-8):
        raise ValueError(f"x_eq is not an equilibrium of the backup closed loop: f_cl(x_eq) = {f_eq}")
    eig = np.linalg.eigvals(A)
    if np.max(eig.real) >= 0:
        raise ValueError(f"backup law does not stabilise x_eq: closed-loop eigenvalues {eig}")
    if P is None:
        Qm = np.eye(n) if Q is None else np.asarray(Q, dtype=np.float64)
        P = scipy.linalg.solve_continuous_lyapunov(A.T, -Qm)
    P = 0.5 * (np.asarray(P, dtype=np.float64) + np.asarray(P, dtype=np.float64).T)
    if np.min(np.linalg.eigvalsh(P)) <= 0:
        raise ValueError("P must be positive definite")
    Pinv = np.linalg.inv(P)
    L = np.linalg.cholesky(Pinv)  # x = x_eq + sqrt(c) L w  =>  V = c |w|^2
    M = L.T @ (A.T @ P + P @ A) @ L
    linear_rate = float(np.max(np.linalg.eigvalsh(0.5 * (M + M.T))))
    if linear_rate >= 0:
        raise ValueError(
            f"P is not a Lyapunov matrix of the linearised backup loop: (dV/dt)/V reaches {linear_rate:.3g} >= 0 "
            "arbitrarily close to x_eq, so no level set of V decreases (pass P=None, or a P with "
            "A^T P + P A negative definite)")

    S = int(shells)
    keep = max(1, min(int(samples), -(-int(starts) // S)))
    W = S * keep  # warm starts per evaluation
    _, evec = np.linalg.eigh(0.5 * (M + M.T))
    Z = _shell_directions(n, S, int(samples), seed, L, evec[:, ::-1][:, :min(n, 4)].T)
    pad = _unit_sphere(n, W, seed + 104729, 0.5)  # extra starts while there are few warm ones
    radii_shells = np.sqrt(np.arange(1, S + 1) / S)  # V = c k / S
    radii_between = np.sqrt((np.arange(1, S + 1) - 0.5) / S)  # V = c (k - 1/2) / S
    radii_boundary = np.ones(S)  # S more groups of directions, all on V = c

    def state(u, c, r):
        return x_eq + (jnp.sqrt(c) * r) * jnp.sum(L * u, axis=1)

    def vdot_ratio(u, c, r):  # (dV/dt) / V at x(u) on the shell V = c r^2
        x = state(u, c, r)
        return 2.0 * jnp.sum((x - x_eq) * jnp.sum(P * f_cl(x), axis=1)) / (c * r * r)

    climb = _sphere_maximiser(vdot_ratio, Z, keep, int(ascent_steps))
    # Witnesses: states (direction u, value V) where the search found dV/dt >= 0 (or NaN). No level
    # >= V can be used, and they (the smallest V first) are warm starts of every later search, so a
    # maximum found once is not lost by the bisection. Hints: further warm starts (rollout exits).
    wit = {"u": np.zeros((0, n)), "v": np.zeros(0)}
    hint = {"u": np.zeros((0, n)), "v": np.zeros(0)}

    def remember(store, u, v):
        u, v = np.vstack([store["u"], u]), np.concatenate([store["v"], v])
        _, first = np.unique(np.round(np.column_stack([u, v / max(np.max(v), 1e-300)]), 10), axis=0,
                             return_index=True)
        first = first[np.argsort(v[first])][:W]
        store["u"], store["v"] = u[first], v[first]

    def warm(c, radii):
        u = np.vstack([wit["u"], hint["u"], pad])[:W]
        v = np.concatenate([wit["v"], hint["v"]])[:W]
        r = np.concatenate([np.minimum(1.0, np.sqrt(v / c)), np.resize(radii, W - v.size)])
        return u, r

    def search(c, radii):
        """Search the shells V = c radii^2 (plus the warm starts): (max of (dV/dt)/V, grid max, u, r, values).

        Records every start that ended with dV/dt >= 0 (or NaN) as a witness.
        """
        u, r, f, g = climb(np.float64(c), radii, *warm(c, radii))
        u, r, f, g = np.asarray(u), np.asarray(r), np.asarray(f), float(g)
        bad = ~(f < 0)
        if bad.any():
            remember(wit, u[bad], c * r[bad] ** 2)
        return _worst(f, g), g, u, r, f

    def decreasing(c):
        if wit["v"].size and wit["v"].min() <= c:
            return False
        return search(c, radii_shells)[0] < 0.0

    aff = safety.affine()
    if aff is not None:
        C, d = aff
        margin = C @ x_eq + d
        c_safe = float(np.min(np.where(margin > 0, margin**2 / np.einsum("ij,jk,ik->i", C, Pinv, C), 0.0)))
    else:
        climb_s = _sphere_maximiser(lambda u, c, r: -jnp.min(safety.h(state(u, c, r))), Z, keep, int(ascent_steps))
        no_warm = (pad, np.ones(W))

        def inside(c):
            _, _, f, g = climb_s(np.float64(c), radii_boundary, *no_warm)
            return _worst(f, g) <= 0.0  # NaN -> False

        c_hi = 1.0
        while inside(c_hi) and c_hi < 1e12:
            c_hi *= 2.0
        c_safe = _bisect(inside, c_hi)
    if c_safe <= 0:
        raise ValueError("x_eq is on or outside the boundary of the safety set")

    steps = int(round(verify_horizon / verify_dt))
    R = min(int(rollout_samples), Z.shape[0] * Z.shape[1])
    Zr = Z.reshape(-1, n)[:R]

    Linv = np.linalg.inv(L)
    # rounding bound of |L^-1 (x - x_eq)|^2, relative to (|L^-1| |x - x_eq|)^2
    floor = 4.0 * (n + 2) * np.finfo(np.float64).eps

    @jax.jit
    def rollouts(c, U):
        """Per rollout from x_eq + sqrt(c) L u: min over time of h_b, of h_b + tol, and the state before the first exit.

        h_b = c - |L^-1 (x - x_eq)|^2 (whitened: x^T P x loses ~cond(P) eps to cancellation) and
        tol = 1e-9 c + its rounding bound.
        """
        xb = x_eq + jnp.sqrt(c) * (U @ L.T)
        traj = integrate(f_cl, xb, verify_dt, steps)  # (B, steps+1, n)
        w = jnp.einsum("ij,btj->bti", Linv, traj - x_eq)
        wa = jnp.einsum("ij,btj->bti", jnp.abs(Linv), jnp.abs(traj - x_eq))
        hb = c - jnp.sum(w * w, axis=-1)
        slack = hb + 1e-9 * c + floor * jnp.sum(wa * wa, axis=-1)
        k = jnp.argmax(slack < 0, axis=1)  # first exit (0 if none)
        return jnp.min(hb, axis=1), jnp.min(slack, axis=1), jnp.take_along_axis(
            traj, jnp.maximum(k - 1, 0)[:, None, None], axis=1)[:, 0]

    hi = c_safe
    for attempt in range(1, int(max_attempts) + 1):
        c_dec = _bisect(decreasing, hi)
        if c_dec <= 0:
            raise ValueError("no level set of V = x^T P x decreases under the saturated backup law"
                             + (f" (dV/dt >= 0 found at V = {wit['v'].min():.3g})" if wit["v"].size else ""))
        level = shrink * c_dec
        # verification: the shells, the shells in between, and S groups of directions on the boundary
        ratio = _worst(np.array([search(level, radii_shells)[0], search(level, radii_between)[0]]), -np.inf)
        vb, gb, ub, rb, fb = search(level, radii_boundary)
        ratio = _worst(np.array([ratio]), vb)
        on_b = rb >= 1.0
        max_vdot = level * _worst(fb[on_b], gb)
        i_worst = int(np.argmax(np.where(on_b, np.nan_to_num(fb, nan=np.inf), -np.inf)))
        worst = x_eq + np.sqrt(level) * (L @ ub[i_worst])
        # rollouts from the boundary: sampled directions and the directions of all maximisers
        hb_min, slack, exits = map(np.asarray, rollouts(np.float64(level), np.concatenate([Zr, ub])))
        min_hb = float(np.min(hb_min))
        verified = bool(ratio < 0 and max_vdot < 0 and np.min(slack) >= 0)
        if verified or attempt == max_attempts:
            break
        out = ~(slack >= 0)
        if out.any():  # where rollouts left: warm starts for the next search
            e = np.linalg.solve(L, (exits[out] - x_eq).T).T
            ne = np.linalg.norm(e, axis=1)
            remember(hint, e / np.maximum(ne, 1e-300)[:, None], level * ne**2)
        w_min = float(wit["v"].min()) if wit["v"].size else np.inf
        hi = w_min if w_min < level else shrink * level  # below the witness found, else just smaller
    n_roll = R + int(ub.shape[0])
    method = (f"max of (dV/dt)/V searched on {S} shells V = c k/{S} for the bisection, on these, the {S} shells "
              f"V = c (k - 1/2)/{S} and {S} x {samples} directions on V = c for the verification: {samples} "
              f"directions per shell, the best {keep} per shell plus {W} warm starts (where dV/dt >= 0 was found "
              f"before) climbed by {ascent_steps} trust-region Newton steps on the sphere (jax.grad; Hessian "
              f"{'jax.hessian' if n > 6 else 'central differences of the gradient'}); RK4 rollouts {steps} x "
              f"{verify_dt:g} s from {n_roll} boundary points incl. the maximisers")
    rep = LyapunovReport(P, float(level), c_safe, c_dec, eig, S * int(samples), float(max_vdot), min_hb, verified,
                         float(ratio), linear_rate, worst, n_roll, attempt, method)
    bset = Ellipsoid(P, float(level), x_eq)
    if not verified:
        msg = (f"lyapunov_backup_set: no level set of V could be verified as a backup set after {attempt} "
               f"level(s) down to {level:.6g} (max dV/dt on the boundary {max_vdot:.3g}, max (dV/dt)/V inside "
               f"{ratio:.3g}, min h_b along rollouts {min_hb:.3g}; needed: < 0, < 0, >= -(1e-9 level + rounding)). "
               + ("Every dV/dt found is negative but rollouts leave the set: verify_dt too coarse for the "
                  "closed loop, or a maximum of dV/dt missed (more samples / starts). "
                  if ratio < 0 and max_vdot < 0 else "")
               + f"Using it would not make the filter safe. [{rep}]")
        if on_unverified == "raise":
            raise ValueError(msg + " Pass on_unverified='warn' or 'ignore' to get the unverified set anyway.")
        if on_unverified == "warn":
            warnings.warn(msg, UnverifiedBackupSetWarning, stacklevel=2)
    return bset, rep


# --------------------------------------------------------------------------- checking a given backup set


def _finite_box(s: Set, domain) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = (np.asarray(b, dtype=np.float64) for b in s.bounds())
    if domain is not None:
        dlo, dhi = (np.broadcast_to(np.asarray(b, dtype=np.float64), (s.n,)) for b in domain)
        lo, hi = np.maximum(lo, dlo), np.minimum(hi, dhi)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        bad = np.nonzero(~(np.isfinite(lo) & np.isfinite(hi)))[0].tolist()
        raise ValueError(f"the set's bounding box is unbounded in dimensions {bad}: pass domain=(lo, hi) to sample it")
    if np.any(hi < lo):
        raise ValueError("the set's bounding box (intersected with domain) is empty")
    return lo, hi


def sample_backup_set(s: Set, boundary: int = 512, interior: int = 128, *, seed: int = 0, domain=None,
                      center=None, candidates: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic points on the boundary and inside a set: (X_boundary (boundary, n), X_interior (<= interior, n)).

    An ``Ellipsoid`` is sampled exactly: uniform directions on its boundary,
    uniform in its volume inside (centre first). Any other set: ``candidates``
    uniform points of its bounding box (``s.bounds()`` intersected with
    ``domain``; it must be finite) are tried (rejection sampling; the ones
    inside are the interior points, ``center`` first when given); boundary
    points lie on rays from an interior point (``center``, else the deepest
    candidate, the one with the largest min_i h_i) in uniform directions
    scaled to the box, at the first sign change of min_i h_i found by 60
    bisection steps (the inside end, so h >= 0 there) or where the ray leaves
    the box if the set reaches it. Star-shaped sets are covered fully; for
    others this finds part of the boundary.

    Args:
        s: The set to sample.
        boundary: Boundary points, >= 0. Default 512.
        interior: Interior points at most, >= 0. Default 128.
        seed: Random seed. Default 0.
        domain (tuple | None): Box ``(lower, upper)`` of two ``(n,)`` arrays intersected with the set's
            bounds; needed when those are infinite. Default None.
        center (array_like | None): A point inside the set, shape ``(n,)``: the first interior point and
            the origin of the rays. Default None.
        candidates: Box points tried (non-Ellipsoid sets). Default 4096.

    Returns:
        ``(X_boundary, X_interior)``, shapes ``(boundary, n)`` and ``(k, n)`` with ``k <= interior``.

    Raises:
        ValueError: Negative counts; ``center`` of the wrong shape or outside the set; an unbounded or
            empty sampling box; or no candidate inside the set.
    """
    n = s.n
    rng = np.random.default_rng(seed)
    if boundary < 0 or interior < 0:
        raise ValueError("boundary and interior sample counts must be >= 0")
    if isinstance(s, Ellipsoid) and center is None:
        L = np.linalg.cholesky(np.linalg.inv(s.P))
        zb = _unit_sphere(n, boundary, seed) if boundary else np.zeros((0, n))
        zi = _unit_sphere(n, interior, seed + 1) * rng.uniform(size=(interior, 1)) ** (1.0 / n) if interior else \
            np.zeros((0, n))
        if interior:
            zi[0] = 0.0
        r = np.sqrt(s.level)
        return s.center + r * zb @ L.T, s.center + r * zi @ L.T
    lo, hi = _finite_box(s, domain)
    X = lo + (hi - lo) * rng.uniform(size=(int(candidates), n))
    v = batch_map(s.value, X)
    inside = X[v >= 0]
    if center is not None:
        x_c = np.asarray(center, dtype=np.float64)
        if x_c.shape != (n,):
            raise ValueError(f"center must have shape ({n},), got {x_c.shape}")
        if not float(s.value(jnp.asarray(x_c))) >= 0:
            raise ValueError(f"center {x_c.tolist()} is not inside the set")
    elif inside.shape[0]:
        x_c = X[int(np.argmax(np.where(v >= 0, v, -np.inf)))]
    else:
        raise ValueError(f"no point of the set among {candidates} samples of its bounding box; pass center=")
    Xi = np.vstack([x_c[None], inside])[:interior] if interior else np.zeros((0, n))
    if boundary == 0:
        return np.zeros((0, n)), Xi
    D = _unit_sphere(n, boundary, seed + 2) * (0.5 * (hi - lo))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(D > 0, (hi - x_c) / D, np.where(D < 0, (lo - x_c) / D, np.inf))
    t_exit = np.min(t_hi, axis=1)
    x_c_j, D_j = jnp.asarray(x_c), jnp.asarray(D)

    @jax.jit
    def push(t_exit):
        def one(d, te):
            at_exit = s.value(x_c_j + te * d) >= 0

            def body(_, ab):
                a, b = ab
                m = 0.5 * (a + b)
                ok = s.value(x_c_j + m * d) >= 0
                return jnp.where(ok, m, a), jnp.where(ok, b, m)

            a, _ = jax.lax.fori_loop(0, 60, body, (jnp.zeros(()), te))
            return x_c_j + jnp.where(at_exit, te, a) * d

        return jax.vmap(one)(D_j, t_exit)

    return np.asarray(push(jnp.asarray(t_exit))), Xi


@dataclass(frozen=True)
class ContainmentReport:
    """Whether sampled points of a backup set (boundary included) lie in a safety set."""

    min_h: float  # min over the points of min_i h_i (safety)
    tol: float
    inside: bool  # min_h >= -tol
    worst_state: np.ndarray
    samples: int

    def __str__(self):
        return (f"min safety h over {self.samples} points of the backup set {self.min_h:.3g} "
                f"(tol {self.tol:.2g}): {'inside' if self.inside else 'NOT inside'}")


def _ellipsoid_rounding(s: Set):
    """x -> rounding bound of s.h(x) for an Ellipsoid ((n + 2) eps |d|^T |P| |d|, times 4), else None."""
    if not isinstance(s, Ellipsoid):
        return None
    Pa, c0, k = np.abs(s.P), s.center, 4.0 * (s.n + 2) * np.finfo(np.float64).eps
    return memoized("ellipsoid_rounding", (s,),
                    lambda: lambda x: k * jnp.sum(jnp.abs(x - c0) * jnp.sum(Pa * jnp.abs(x - c0), axis=1)))


def check_backup_set_in_safety(backup_set: Set, safety: Set, *, samples: int = 512, interior: int = 128,
                               seed: int = 0, rtol: float = 1e-9, domain=None, center=None,
                               points: tuple[np.ndarray, np.ndarray] | None = None) -> ContainmentReport:
    """Sample S_b (``sample_backup_set``: boundary and interior) and check that h_safety >= -tol at every point.

    tol = rtol * max over the points of max_i |h_safety_i| (plus the rounding
    of an Ellipsoid's h). ``points``: already sampled (X_boundary, X_interior).
    Sampled: evidence, not proof (for a Box safety set and an Ellipsoid S_b the
    exact support-function test is what ``lyapunov_backup_set`` uses).

    Args:
        backup_set: The backup set S_b (sampled).
        safety: The safety set S, of the same state dimension.
        samples: Boundary points of S_b. Default 512.
        interior: Interior points of S_b. Default 128.
        seed: Random seed. Default 0.
        rtol: Relative tolerance on h_safety. Default 1e-9.
        domain (tuple | None): Sampling box ``(lower, upper)`` of two ``(n,)`` arrays for an unbounded S_b; default
            None.
        center (array_like | None): A point inside S_b, shape ``(n,)``, for the ray bisection; default None.
        points: Already sampled ``(X_boundary, X_interior)``, shapes ``(B1, n)``, ``(B2, n)``; default None.

    Returns:
        A ContainmentReport (least h_safety, tolerance, inside, worst point, number of points).

    Raises:
        ValueError: The two sets have different state dimensions, or S_b cannot be sampled.
    """
    n = backup_set.n
    if safety.n != n:
        raise ValueError(f"safety set has state dimension {safety.n}, the backup set {n}")
    Xb, Xi = sample_backup_set(backup_set, samples, interior, seed=seed, domain=domain, center=center) \
        if points is None else points
    X = np.vstack([Xb, Xi])
    m, size = batch_map(h_extent(safety), X)  # per point: min_i h_i and max_i |h_i| (the safety set's one program)
    scale = float(np.max(size))
    rnd = _ellipsoid_rounding(safety)
    tol = rtol * scale + (float(np.max(batch_map(rnd, X))) if rnd is not None else 0.0)
    i = int(np.argmin(m))
    return ContainmentReport(float(m[i]), tol, bool(m[i] >= -tol), X[i].copy(), int(X.shape[0]))


@dataclass(frozen=True)
class InvarianceReport:
    """Sampled forward invariance of a backup set S_b under the backup law (and S_b inside safety)."""

    min_hb: float  # min over rollouts and times of min_i h_b_i
    tol: float
    invariant: bool  # min_hb >= -tol
    worst_state: np.ndarray  # initial state of the worst rollout
    worst_time: float  # when it reached min_hb
    boundary_samples: int
    interior_samples: int
    horizon: float
    dt: float
    safety: ContainmentReport | None = None  # sampled points of S_b inside the safety set (with safety=)
    min_safety_along_rollouts: float | None = None

    @property
    def ok(self) -> bool:
        """Invariant, and inside the safety set where that was checked."""
        return self.invariant and (self.safety is None or self.safety.inside)

    def __str__(self):
        s = (f"rollouts of the backup law ({self.horizon:g} s, dt {self.dt:g}) from {self.boundary_samples} boundary "
             f"and {self.interior_samples} interior points of S_b: min h_b {self.min_hb:.3g} (tol {self.tol:.2g}, "
             f"worst from {np.round(self.worst_state, 6).tolist()} at t = {self.worst_time:g}): "
             f"{'invariant' if self.invariant else 'NOT invariant'}")
        if self.safety is not None:
            s += f"; {self.safety}; min safety h along the rollouts {self.min_safety_along_rollouts:.3g}"
        return s


def check_backup_set_invariance(system: ControlAffine, backup: Callable[[Array], Array], backup_set: Set,
                                horizon: float, dt: float, *, safety: Set | None = None, samples: int = 512,
                                interior: int = 128, seed: int = 0, rtol: float = 1e-9, domain=None, center=None,
                                method: str = "rk4") -> InvarianceReport:
    """Roll ``system.closed_loop(backup)`` out from points on and inside S_b; report the least min_i h_b_i.

    Points: ``sample_backup_set(backup_set, samples, interior, seed=, domain=, center=)``
    (exact for an Ellipsoid; otherwise rejection sampling in the bounding box,
    which must be finite, possibly via ``domain``, plus bisection along rays).
    Rollouts: ``flow.integrate`` (``method``, default RK4) for
    round(horizon / dt) steps, all batched in one compiled call. Invariant
    when min over rollouts and times of min_i h_b_i >= -tol, tol = rtol *
    max over the sampled points of |min_i h_b_i| (the set's depth: the level
    of an Ellipsoid, whose centre is the first interior point) plus, for an
    Ellipsoid, the rounding bound of its h along the rollouts (for an
    ill-conditioned P that is ~cond(P) eps, not negligible).
    With ``safety``, also checks that the sampled points (boundary included)
    satisfy it (``check_backup_set_in_safety``) and reports min safety h
    along the rollouts. Deterministic for a given seed. Sampling is evidence,
    not proof: a set that fails is certainly not invariant (up to the
    integration error); one that passes was not caught.

    Args:
        system: The control-affine system.
        backup: Backup law ``u_b(x) -> (m,)``.
        backup_set: The backup set S_b (a Set or callable ``h_b(x)``).
        horizon: Rollout length, in seconds, > 0.
        dt: Integration step, in seconds, ``0 < dt <= horizon``.
        safety: Optional safety set, also checked (containment and min h along rollouts); default None.
        samples: Boundary points of S_b. Default 512.
        interior: Interior points of S_b. Default 128.
        seed: Random seed. Default 0.
        rtol: Relative tolerance on h_b. Default 1e-9.
        domain (tuple | None): Sampling box ``(lower, upper)`` of two ``(n,)`` arrays; default None: S_b's bounds.
        center (array_like | None): A point inside S_b, shape ``(n,)``; default None.
        method: Integrator, ``'rk4'`` (default), ``'heun'`` or ``'euler'``.

    Returns:
        An InvarianceReport (``report.ok``: invariant, and inside ``safety`` where checked).

    Raises:
        ValueError: ``horizon``/``dt`` not positive and finite, ``dt > horizon``, or nothing to sample.
    """
    from .flow import integrate
    from .sets import as_set

    n = system.n
    backup_set = as_set(backup_set, n)
    if safety is not None:
        safety = as_set(safety, n)
    horizon, dt = float(horizon), float(dt)
    if not (np.isfinite(horizon) and np.isfinite(dt) and horizon > 0 and dt > 0):
        raise ValueError(f"horizon and dt must be positive and finite, got {horizon}, {dt}")
    if dt > horizon:
        raise ValueError(f"dt = {dt} is longer than the horizon {horizon}")
    steps = max(1, int(round(horizon / dt)))
    Xb, Xi = sample_backup_set(backup_set, samples, interior, seed=seed, domain=domain, center=center)
    X = np.vstack([Xb, Xi])
    if X.shape[0] == 0:
        raise ValueError("no points to roll out from (samples = interior = 0?)")
    f_cl = system.closed_loop(backup)
    hb = lambda x: jnp.min(backup_set.h(x))  # noqa: E731
    rnd = _ellipsoid_rounding(backup_set)
    hs = (lambda x: jnp.min(safety.h(x))) if safety is not None else (lambda x: jnp.zeros(()))  # noqa: E731

    @jax.jit
    def run(X):
        traj = integrate(f_cl, X, dt, steps, method)  # (B, steps + 1, n)
        vb = jax.vmap(jax.vmap(hb))(traj)
        noise = jnp.max(jax.vmap(jax.vmap(rnd))(traj)) if rnd is not None else jnp.zeros(())
        return jnp.min(vb, axis=1), jnp.argmin(vb, axis=1), jnp.min(jax.vmap(jax.vmap(hs))(traj)), \
            jnp.max(jnp.abs(vb[:, 0])), noise

    vmin, kmin, smin, scale, noise = (np.asarray(a) for a in run(X))
    tol = rtol * float(scale) + float(noise)
    i = int(np.argmin(vmin))
    cont = None
    if safety is not None:
        cont = check_backup_set_in_safety(backup_set, safety, rtol=rtol, points=(Xb, Xi))
    return InvarianceReport(float(vmin[i]), tol, bool(vmin[i] >= -tol), X[i].copy(), float(kmin[i]) * dt,
                            int(Xb.shape[0]), int(Xi.shape[0]), steps * dt, dt, cont,
                            float(smin) if safety is not None else None)
