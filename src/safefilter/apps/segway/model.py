"""Planar Segway (two-wheeled inverted pendulum), paper Sec. VII-A and Fig. 13.

Model: the identified planar Segway of the authors' public simulator (written
out in plain math in the project's shared notes, segway.md). State
x = [p, v, psi, psi_dot] (position m, velocity m/s, pitch rad, pitch rate
rad/s), input the motor current u (A), |u| <= 20. f and g are jax.numpy, so
every Jacobian (linearisation, filter sensitivities) comes from autodiff.

Choices made here (see docs/segway.md for the numbers):

* pitch psi is the model's, measured from the upright *frame*; the balance
  point is psi_eq = atan2(-a2, c2) ~= 0.13832 (found with brentq on f4). The
  safety set |p| <= 1, |psi| <= pi/6 uses that same psi ("relative to
  upright", as in the paper), so it is asymmetric about psi_eq.
* backup law: LQR about x_eq from the autodiff linearisation with
  Q = diag(1, 10, 100, 10), R = 0.1 (poles -12.6, -3.24, -1.06, -0.33, all
  real: no overshoot), smoothly saturated into |u| <= 20; or the published
  gain (make(backup="published")).
* backup set: safefilter.lyapunov_backup_set with P the ARE solution
  (Lyapunov right-hand side Q + K^T R K), which gives a far larger level set
  than Q = I; the level is capped by the exact box bound (support function).
* the safety box is unbounded in v and psi_dot, so the filter's sampled
  checks (Theorem 1 margin, u_b in U) run on a domain with |v| <= 3 m/s,
  |psi_dot| <= 5 rad/s (``Segway.domain``).
* Fig. 13 nominal controller: the published gain (stiffer than the backup
  law), tracking a piecewise-constant position command.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ...backup import LinearBackup, LyapunovReport, lyapunov_backup_set
from ...filters import ImplicitFilter
from ...sets import Box, Ellipsoid
from ...systems import ControlAffine

U_MAX = 20.0


@dataclass(frozen=True)
class Params:
    """Identified parameters (segway.md)."""

    mb: float = 44.798
    mw: float = 2.485
    Jw: float = 0.055936595310797
    a2: float = -0.02322718759275
    c2: float = 0.166845864363019
    B2: float = 3.836289730154863
    K: float = 1.261650363363571
    r: float = 0.195
    grav: float = 9.81
    mu_c: float = 0.0
    eps_v: float = 1e-3
    mu_v: float = 1.225479467549329


def params(**overrides) -> Params:
    """The identified parameters, optionally with some replaced (e.g. for model mismatch)."""
    return Params(**overrides)


def _pitch_terms(psi, P: Params) -> tuple:
    """cos, sin, cos 2psi, sin 2psi and the mass-matrix denominator D(psi) shared by f and g."""
    mb, mw, Jw, a2, c2, B2, r = P.mb, P.mw, P.Jw, P.a2, P.c2, P.B2, P.r
    S = a2 ** 2 + c2 ** 2
    c, s = jnp.cos(psi), jnp.sin(psi)
    c2p, s2p = c * c - s * s, 2 * s * c  # double-angle identities: two transcendentals fewer
    D = (4 * B2 * Jw + 4 * S * Jw * mb + 2 * B2 * mb * r ** 2 + S * mb ** 2 * r ** 2 + 4 * B2 * mw * r ** 2
         + 4 * S * mb * mw * r ** 2 + (a2 ** 2 - c2 ** 2) * mb ** 2 * r ** 2 * c2p
         + 2 * a2 * c2 * mb ** 2 * r ** 2 * s2p)
    return c, s, c2p, s2p, D


def drift(x, P: Params = Params()):
    """f(x) of x' = f(x) + g(x) u (segway.md), in jax.numpy."""
    mb, mw, Jw, a2, c2, B2, r, grav = P.mb, P.mw, P.Jw, P.a2, P.c2, P.B2, P.r, P.grav
    v, psi, w = x[1], x[2], x[3]
    S = a2 ** 2 + c2 ** 2
    F = P.mu_v * (v - r * w)
    if P.mu_c != 0:  # the identified model has mu_c = 0: skip a tanh per evaluation
        F = F + P.mu_c * jnp.tanh((v - r * w) / P.eps_v)
    c, s, c2p, s2p, D = _pitch_terms(psi, P)
    f2 = (r / 2) * (-8 * B2 * F - 8 * S * F * mb
                    + mb * r * c * (-8 * c2 * F + 4 * a2 * B2 * w ** 2 + 4 * a2 * S * mb * w ** 2)
                    - 4 * a2 * c2 * grav * mb ** 2 * r * c2p
                    + 8 * a2 * F * mb * r * s
                    + 4 * c2 * (B2 + S * mb) * mb * w ** 2 * r * s
                    + 2 * (a2 ** 2 - c2 ** 2) * grav * mb ** 2 * r * s2p) / D
    f4 = (8 * F * Jw + 4 * F * mb * r ** 2 + 8 * F * mw * r ** 2
          + 2 * mb * (2 * c2 * F * r + a2 * grav * (2 * Jw + (mb + 2 * mw) * r ** 2)) * c
          - 2 * a2 * c2 * mb ** 2 * w ** 2 * r ** 2 * c2p
          + 4 * c2 * grav * Jw * mb * s - 4 * a2 * F * mb * r * s
          + 2 * c2 * grav * mb ** 2 * r ** 2 * s + 4 * c2 * grav * mb * mw * r ** 2 * s
          + (a2 ** 2 - c2 ** 2) * mb ** 2 * w ** 2 * r ** 2 * s2p) / D
    return jnp.stack([v, f2, w, f4])


def input_matrix(x, P: Params = Params()):
    """g(x), shape (4, 1) (segway.md)."""
    mb, mw, Jw, a2, c2, B2, r, K = P.mb, P.mw, P.Jw, P.a2, P.c2, P.B2, P.r, P.K
    psi = x[2]
    S = a2 ** 2 + c2 ** 2
    c, s, c2p, s2p, D = _pitch_terms(psi, P)
    D2 = (2 * B2 * Jw + 2 * S * Jw * mb + B2 * mb * r ** 2 + S * mb ** 2 * r ** 2 + 2 * B2 * mw * r ** 2
          + 2 * S * mb * mw * r ** 2 - c2 ** 2 * mb ** 2 * r ** 2 * c ** 2 - a2 ** 2 * mb ** 2 * r ** 2 * s ** 2
          + a2 * c2 * mb ** 2 * r ** 2 * s2p)
    g2 = 2 * K * r * (B2 + S * mb + c2 * mb * r * c - a2 * mb * r * s) / D2
    g4 = -4 * K * (2 * Jw + mb * r ** 2 + 2 * mw * r ** 2 + c2 * mb * r * c - a2 * mb * r * s) / D
    z = jnp.zeros_like(psi)
    return jnp.stack([z, g2, z, g4])[:, None]


def rhs(x, u, P: Params = Params()):
    """x' = f(x) + g(x) u for parameters P (the campaign's mismatched plant uses scaled P)."""
    return drift(x, P) + input_matrix(x, P)[:, 0] * u[0]


def system(P: Params | None = None, u_max: float = U_MAX) -> ControlAffine:
    P = Params() if P is None else P
    return ControlAffine(f=lambda x: drift(x, P), g=lambda x: input_matrix(x, P),
                         u_min=[-u_max], u_max=[u_max], n=4, name="segway")


# ----------------------------------------------------------------------------- equilibrium, LQR

def equilibrium_pitch(P: Params | None = None) -> float:
    """psi_eq: f(x) = 0 at u = 0, v = psi_dot = 0 (brentq on f4 around the upright frame)."""
    import scipy.optimize

    P = Params() if P is None else P
    f4 = jax.jit(lambda psi: drift(jnp.array([0.0, 0.0, psi, 0.0]), P)[3])  # one compile, not one per eager op
    return float(scipy.optimize.brentq(lambda psi: float(f4(np.float64(psi))), -1.0, 1.0, xtol=1e-15,
                                       rtol=4 * np.finfo(float).eps))


def equilibrium(P: Params | None = None) -> np.ndarray:
    """x_eq = [0, 0, psi_eq, 0]."""
    return np.array([0.0, 0.0, equilibrium_pitch(P), 0.0])


def lqr(sys: ControlAffine, x_eq, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """LQR about (x_eq, u = 0) from the autodiff linearisation: (K (m, n), P) with u = -K (x - x_eq)."""
    import scipy.linalg

    A, B = sys.linearize(np.asarray(x_eq, float), np.zeros(sys.m))
    Q = np.atleast_2d(np.asarray(Q, float))
    R = np.atleast_2d(np.asarray(R, float))
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K = np.linalg.solve(R, B.T @ P)
    return K, 0.5 * (P + P.T)


# ----------------------------------------------------------------------------- safety set, backup

#: The published backup gain of the authors' simulator: u = K_b (x - x_eq).
PUBLISHED_K = (44.7214, 44.6528, 150.1612, 37.6492)
#: LQR weights of the library-computed backup law (see make()).
Q_BACKUP = (1.0, 10.0, 100.0, 10.0)
R_BACKUP = 0.1
P_MAX = 1.0  # |p| <= 1 m
PSI_MAX = np.pi / 6  # |psi| <= pi/6, psi measured from the upright frame (model coordinates)
V_MAX = 3.0  # |v| <= 3 m/s: sampling domain only (not a constraint)
W_MAX = 5.0  # |psi_dot| <= 5 rad/s: sampling domain only
#: Class-K gains of (21b) and (21a) (1/s), Segway.filter's defaults (docs/segway.md, "Fallbacks"): with
#: alpha = alpha_b = 1 the t_1 position rows (input coefficient ~ g2 dt) act as the state condition
#: v <= alpha (1 - |p|) and conflict with the terminal row on the approach (310 of 2600 steps of Fig. 13
#: fell back); alpha = 3 loosens that cap, alpha_b = 0.25 lets the terminal row (the row with the most
#: input authority) brake the approach first. Any class-K functions keep Theorem 1's guarantee.
ALPHA = 3.0
ALPHA_B = 0.25


def safety_set(p_max: float = P_MAX, psi_max: float = PSI_MAX) -> Box:
    """|p| <= p_max, |psi| <= psi_max, velocities free.

    psi is the model's pitch, measured from the upright *frame* (the paper's
    "relative to upright"), not from the equilibrium pitch psi_eq ~= 0.138:
    the set is asymmetric about the balance point (0.385 rad of margin
    forward, 0.662 rad backward).
    """
    inf = np.inf
    return Box([-p_max, -inf, -psi_max, -inf], [p_max, inf, psi_max, inf])


def sampling_domain(safety: Box, v_max: float = V_MAX, w_max: float = W_MAX) -> tuple[np.ndarray, np.ndarray]:
    """The safety box with finite velocity bounds, for the filter's sampled checks (Theorem 1 margin, u_b in U)."""
    lo, hi = safety.bounds()
    lo, hi = lo.copy(), hi.copy()
    lo[1], hi[1], lo[3], hi[3] = -v_max, v_max, -w_max, w_max
    return lo, hi


def exact_inside_level(P: np.ndarray, center: np.ndarray, box: Box) -> float:
    """Largest c with {(x-c0)^T P (x-c0) <= c} inside the box, exactly (support function of the ellipsoid)."""
    Pi = np.linalg.inv(P)
    out = np.inf
    for j in range(box.n):
        for b, sgn in ((box.lower[j], -1.0), (box.upper[j], 1.0)):
            if np.isfinite(b):
                d = sgn * (b - center[j])
                out = min(out, max(d, 0.0) ** 2 / Pi[j, j])
    return float(out)


@dataclass(frozen=True)
class Segway:
    """Everything the Segway example needs, built consistently (see make())."""

    system: ControlAffine
    params: Params
    x_eq: np.ndarray
    safety: Box
    domain: tuple
    backup: object  # saturated linear law
    K: np.ndarray  # backup gain, u_b = sat(-K (x - x_eq))
    backup_set: Ellipsoid
    report: LyapunovReport
    lyapunov_Q: np.ndarray
    level_clipped: bool  # True if the sampled level exceeded the exact box bound and was reduced

    @property
    def psi_eq(self) -> float:
        return float(self.x_eq[2])

    def filter(self, horizon: float = 1.0, dt: float = 0.01, **kw) -> ImplicitFilter:
        """The implicit filter (21) with the sampling domain and the class-K gains ALPHA, ALPHA_B (kw override)."""
        kw.setdefault("domain", self.domain)
        kw.setdefault("alpha", ALPHA)
        kw.setdefault("alpha_b", ALPHA_B)
        return ImplicitFilter(self.system, self.safety, self.backup, self.backup_set, horizon, dt, **kw)


def make(backup: str = "lqr", Q=Q_BACKUP, R: float = R_BACKUP, *, model: Params | None = None,
         p_max: float = P_MAX, psi_max: float = PSI_MAX, v_max: float = V_MAX, w_max: float = W_MAX,
         lyapunov_Q=None, samples: int = 2048, seed: int = 0) -> Segway:
    """Segway with a saturated LQR backup law and a Lyapunov backup set.

    backup="lqr": K from the ARE of the autodiff linearisation at x_eq with
    weights Q = diag(Q), R (default Q = diag(1, 10, 100, 10), R = 0.1:
    closed-loop poles -12.6, -3.24, -1.06, -0.33, all real).
    backup="published": the authors' gain, u = K_b (x - x_eq), i.e. K = -K_b.

    The backup set is safefilter.lyapunov_backup_set with the Lyapunov
    equation's right-hand side ``lyapunov_Q``; default Q + K^T R K, for which
    P is the ARE solution (the LQR cost-to-go; with the published gain the
    same expression with the default Q, R is used). Its level sets are far
    larger than those of Q = I here (level p-extent at rest ~0.85 m vs ~0.15 m).
    ``model``: other parameters (e.g. params(mb=50.0)) for the filter's model.
    """
    P = Params() if model is None else model
    sys = system(P)
    x_eq = equilibrium(P)
    safety = safety_set(p_max, psi_max)
    Qm = np.diag(np.asarray(Q, float)) if np.ndim(Q) == 1 else np.asarray(Q, float)
    Rm = np.atleast_2d(float(R))
    if backup == "lqr":
        K, _ = lqr(sys, x_eq, Qm, Rm)
    elif backup == "published":
        K = -np.asarray(PUBLISHED_K, float)[None, :]
    else:
        raise ValueError(f"backup must be 'lqr' or 'published', got {backup!r}")
    law = LinearBackup(K, x_ref=x_eq).saturated(sys)
    LQ = Qm + K.T @ Rm @ K if lyapunov_Q is None else np.asarray(lyapunov_Q, float)
    bset, rep = lyapunov_backup_set(sys, law, safety, x_eq, Q=LQ, samples=samples, seed=seed)
    # The library finds the safety-limited level by sampling the boundary (2048 points on S^3
    # here), which can miss the extreme points by ~1%; for a box it is known exactly.
    c_box = exact_inside_level(bset.P, x_eq, safety)
    clipped = bset.level > 0.999 * c_box
    if clipped:
        bset = Ellipsoid(bset.P, 0.999 * c_box, x_eq)
    return Segway(sys, P, x_eq, safety, sampling_domain(safety, v_max, w_max), law, K, bset, rep, LQ, clipped)


