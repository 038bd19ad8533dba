"""Backup laws u_b (smooth, into U: Assumption 2 / Sec. III-B2) and backup sets."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from .sets import Ellipsoid, Set
from .systems import ControlAffine, matvec

Array = jax.Array


def smooth_saturation(v: Array, lo, hi) -> Array:
    """Smooth map of R^m into the open box (lo, hi): c + r tanh((v - c) / r).

    Slope 1 at the box centre c, so a linear law keeps its gain near the
    equilibrium; C-infinity, as the sensitivity ODE (19) needs.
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
    implicit filter needs.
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
        return SaturatedBackup(self, system.u_min, system.u_max)


@dataclass(frozen=True)
class SaturatedBackup:
    """smooth_saturation(law(x)) into [lo, hi]: any law made smooth and admissible."""

    law: Callable[[Array], Array]
    lo: np.ndarray
    hi: np.ndarray

    def __call__(self, x: Array) -> Array:
        return smooth_saturation(self.law(x), self.lo, self.hi)


def saturate(law: Callable[[Array], Array], system: ControlAffine) -> SaturatedBackup:
    """Wrap any smooth callable law(x) into the system's input box, smoothly."""
    return SaturatedBackup(law, system.u_min, system.u_max)


@dataclass(frozen=True)
class LyapunovReport:
    """How a Lyapunov backup set was found and checked."""

    P: np.ndarray
    level: float
    level_inside_safety: float
    level_decrease: float
    closed_loop_eigenvalues: np.ndarray
    boundary_samples: int
    max_vdot_on_boundary: float
    rollout_min_hb: float
    verified: bool

    def __str__(self):
        return (
            f"backup set V(x) <= {self.level:.6g} (inside safety up to {self.level_inside_safety:.6g}, "
            f"V decreasing up to {self.level_decrease:.6g}); closed-loop eigenvalues "
            f"{np.round(self.closed_loop_eigenvalues, 4).tolist()}; max dV/dt on {self.boundary_samples} "
            f"boundary samples {self.max_vdot_on_boundary:.3g}; min h_b along rollouts "
            f"{self.rollout_min_hb:.3g}; verified={self.verified}"
        )


def _unit_sphere(n: int, count: int, seed: int) -> np.ndarray:
    if n == 2:
        a = np.linspace(0.0, 2 * np.pi, count, endpoint=False)
        return np.stack([np.cos(a), np.sin(a)], 1)
    z = np.random.default_rng(seed).standard_normal((count, n))
    return z / np.linalg.norm(z, axis=1, keepdims=True)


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
) -> tuple[Ellipsoid, LyapunovReport]:
    """Largest level set {(x-x_eq)^T P (x-x_eq) <= c} usable as a backup set.

    Procedure (documented in docs/theory.md):
    1. A = Df_cl(x_eq) by autodiff; it must be Hurwitz. P solves A^T P + P A = -Q
       (default Q = I; for an LQR backup, Q + K^T R K makes V the cost-to-go and
       usually a much larger set), unless ``P`` is given.
    2. c_safe: the largest c with the ellipsoid inside the safety set: exact
       for affine sets (Box): c_i = (C_i x_eq + d_i)^2 / (C_i P^-1 C_i^T);
       otherwise bisection on sampled boundary points (``samples`` plus the
       2n axis extremes).
    3. c_dec: bisection for the largest c <= c_safe with dV/dt < 0 under the
       *nonlinear, saturated* backup law on ``shells`` level-set boundaries
       between 0 and c (so every sub-level set up to c is invariant).
    4. c = shrink * c_dec; verified by rolling the backup law out from the
       boundary samples for ``verify_horizon`` seconds (RK4) and checking h_b
       never drops below -1e-9 * c.
    Sampling is evidence, not proof; the report says what was checked.
    """
    from .flow import integrate

    x_eq = jnp.asarray(x_eq, dtype=jnp.float64)
    f_cl = system.closed_loop(backup)
    A = np.asarray(jax.jacfwd(f_cl)(x_eq))
    if not np.allclose(np.asarray(f_cl(x_eq)), 0.0, atol=1e-8):
        raise ValueError(f"x_eq is not an equilibrium of the backup closed loop: f_cl(x_eq) = {f_cl(x_eq)}")
    eig = np.linalg.eigvals(A)
    if np.max(eig.real) >= 0:
        raise ValueError(f"backup law does not stabilise x_eq: closed-loop eigenvalues {eig}")
    if P is None:
        Qm = np.eye(system.n) if Q is None else np.asarray(Q, dtype=np.float64)
        P = scipy.linalg.solve_continuous_lyapunov(A.T, -Qm)
    P = 0.5 * (np.asarray(P, dtype=np.float64) + np.asarray(P, dtype=np.float64).T)
    if np.min(np.linalg.eigvalsh(P)) <= 0:
        raise ValueError("P must be positive definite")
    Pinv = np.linalg.inv(P)
    L = np.linalg.cholesky(Pinv)  # x = x_eq + sqrt(c) L z, |z| = 1  => V = c
    # boundary samples: the sphere plus the extremes along each axis (where boxes bind)
    ext = np.vstack([Pinv / np.sqrt(np.diag(Pinv))[:, None], -Pinv / np.sqrt(np.diag(Pinv))[:, None]])
    Z = np.vstack([_unit_sphere(system.n, samples, seed) @ L.T, ext])
    Zj = jnp.asarray(Z)

    h_s = jax.jit(jax.vmap(lambda x: jnp.min(safety.h(x))))
    vdot = jax.jit(jax.vmap(lambda x: 2.0 * (x - x_eq) @ (P @ f_cl(x))))

    def boundary(c):
        return x_eq + jnp.sqrt(c) * Zj

    def bisect(ok, hi):
        lo = 0.0
        if ok(hi):
            return hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        return lo

    aff = safety.affine()
    if aff is not None:
        C, d = aff
        margin = C @ np.asarray(x_eq) + d
        c_safe = float(np.min(np.where(margin > 0, margin**2 / np.einsum("ij,jk,ik->i", C, Pinv, C), 0.0)))
    else:
        c_hi = 1.0
        while bool(np.all(np.asarray(h_s(boundary(c_hi))) >= 0)) and c_hi < 1e12:
            c_hi *= 2.0
        c_safe = bisect(lambda c: bool(np.all(np.asarray(h_s(boundary(c))) >= 0)), c_hi)
    if c_safe <= 0:
        raise ValueError("x_eq is on or outside the boundary of the safety set")
    fracs = np.linspace(1.0 / shells, 1.0, shells)
    c_dec = bisect(lambda c: all(float(np.max(np.asarray(vdot(boundary(c * s))))) < 0 for s in fracs), c_safe)
    if c_dec <= 0:
        raise ValueError("no level set of V = x^T P x decreases under the saturated backup law")
    level = shrink * c_dec
    xb = boundary(level)
    max_vdot = float(np.max(np.asarray(vdot(xb))))
    steps = int(round(verify_horizon / verify_dt))
    traj = integrate(f_cl, xb, verify_dt, steps)  # (B, steps+1, n)
    d = traj - x_eq
    hb = level - jnp.einsum("bti,ij,btj->bt", d, P, d)
    min_hb = float(jnp.min(hb))
    verified = bool(max_vdot < 0 and min_hb >= -1e-9 * level)
    rep = LyapunovReport(P, level, c_safe, c_dec, eig, Z.shape[0], max_vdot, min_hb, verified)
    return Ellipsoid(P, level, np.asarray(x_eq)), rep
