"""The swing leg as a planar double pendulum (paper Fig. 22, eq. (63)): hip and knee, ankle locked, torso fixed.

Segment parameters (``LegParams``) come from the anthropometric table of
D. A. Winter, *Biomechanics and Motor Control of Human Movement*, 4th ed.,
2009, Table 4.1 (after Dempster): fractions of body mass M and segment
length, with segment lengths as fractions of the height H (Winter's Fig. 4.1,
after Drillis & Contini):

* thigh: mass 0.100 M, length 0.245 H (hip to knee), centre of mass 0.433 L
  from the hip, radius of gyration about it 0.323 L;
* leg and foot (one rigid body, the ankle being locked): mass 0.061 M, length
  0.246 H (knee to ankle), centre of mass 0.606 L from the knee, radius of
  gyration about it 0.416 L.

The default user is M = 75 kg, H = 1.75 m. The exoskeleton's segments are
an assumption (the paper gives no masses): a 6 kg thigh and a 5 kg shank and
foot module, each a uniform bar over the segment (centre at mid-length,
inertia m L^2 / 12).

Coordinates: q = [q1, q2], q1 hip flexion (thigh forward of the vertical),
q2 knee flexion (shank backwards from the thigh); x forward, y up, hip at
the origin. M(q), the Coriolis vector and gravity come from the kinetic and
potential energies by forward-mode autodiff (Euler-Lagrange), so they match
the energy by construction (a test checks energy conservation).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

GRAVITY = 9.81


@dataclass(frozen=True)
class LegParams:
    """Human (Winter's table) plus exoskeleton segments of the swing leg."""

    body_mass: float = 75.0  # kg
    height: float = 1.75  # m
    exo_thigh_mass: float = 6.0  # kg (assumed)
    exo_shank_mass: float = 5.0  # kg (assumed)

    def __post_init__(self):
        for k in ("body_mass", "height"):
            if not (np.isfinite(getattr(self, k)) and getattr(self, k) > 0):
                raise ValueError(f"LegParams.{k} must be positive, got {getattr(self, k)!r}")
        for k in ("exo_thigh_mass", "exo_shank_mass"):
            if not (np.isfinite(getattr(self, k)) and getattr(self, k) >= 0):
                raise ValueError(f"LegParams.{k} must be >= 0, got {getattr(self, k)!r}")

    @property
    def lengths(self) -> tuple[float, float]:
        """(thigh, shank) lengths [m]: 0.245 H, 0.246 H."""
        return 0.245 * self.height, 0.246 * self.height

    def segment(self, i: int) -> tuple[float, float, float]:
        """(mass kg, centre-of-mass distance from the proximal joint m, inertia about the centre kg m^2) of
        segment i (0 thigh, 1 leg-and-foot), human and exoskeleton combined (parallel-axis theorem)."""
        L = self.lengths[i]
        frac_m, frac_c, frac_r = ((0.100, 0.433, 0.323), (0.061, 0.606, 0.416))[i]
        mh, ch, Ih = frac_m * self.body_mass, frac_c * L, frac_m * self.body_mass * (frac_r * L) ** 2
        me = (self.exo_thigh_mass, self.exo_shank_mass)[i]
        ce, Ie = 0.5 * L, me * L ** 2 / 12.0
        m = mh + me
        c = (mh * ch + me * ce) / m
        I = Ih + mh * (ch - c) ** 2 + Ie + me * (ce - c) ** 2
        return m, c, I


def foot(q, lp: LegParams = LegParams()):
    """Ankle position [x forward, y up] relative to the hip: the 'swing foot' of (64) (ankle locked)."""
    L1, L2 = lp.lengths
    a2 = q[0] - q[1]  # shank angle from the vertical
    return jnp.stack([L1 * jnp.sin(q[0]) + L2 * jnp.sin(a2), -L1 * jnp.cos(q[0]) - L2 * jnp.cos(a2)])


def _com_positions(q, lp: LegParams):
    (_, c1, _), (_, c2, _) = lp.segment(0), lp.segment(1)
    L1, _ = lp.lengths
    a2 = q[0] - q[1]
    p1 = jnp.stack([c1 * jnp.sin(q[0]), -c1 * jnp.cos(q[0])])
    p2 = jnp.stack([L1 * jnp.sin(q[0]) + c2 * jnp.sin(a2), -L1 * jnp.cos(q[0]) - c2 * jnp.cos(a2)])
    return p1, p2


def mass_matrix(q, lp: LegParams = LegParams()):
    """M(q) of (63), 2 x 2: sum of m_i J_i^T J_i + I_i w_i w_i^T over the segments (w: angular-rate map)."""
    (m1, _, I1), (m2, _, I2) = lp.segment(0), lp.segment(1)
    J1, J2 = jax.jacfwd(lambda s: _com_positions(s, lp)[0])(q), jax.jacfwd(lambda s: _com_positions(s, lp)[1])(q)
    w1, w2 = jnp.array([1.0, 0.0]), jnp.array([1.0, -1.0])
    return (m1 * J1.T @ J1 + m2 * J2.T @ J2 + I1 * jnp.outer(w1, w1) + I2 * jnp.outer(w2, w2))


def potential(q, lp: LegParams = LegParams()):
    (m1, _, _), (m2, _, _) = lp.segment(0), lp.segment(1)
    p1, p2 = _com_positions(q, lp)
    return GRAVITY * (m1 * p1[1] + m2 * p2[1])


def gravity(q, lp: LegParams = LegParams()):
    """g(q) of (63): dV/dq."""
    return jax.grad(lambda s: potential(s, lp))(q)


def coriolis(q, qd, lp: LegParams = LegParams()):
    """C(q, q') q' of (63): (dM/dt) q' - 1/2 d(q'^T M q')/dq."""
    dM = jax.jvp(lambda s: mass_matrix(s, lp), (q,), (qd,))[1]
    dT = jax.grad(lambda s: qd @ mass_matrix(s, lp) @ qd)(q)
    return dM @ qd - 0.5 * dT


def energy(q, qd, lp: LegParams = LegParams()):
    """Kinetic plus potential energy (J)."""
    return 0.5 * qd @ mass_matrix(q, lp) @ qd + potential(q, lp)


def forward_dynamics(q, qd, tau, lp: LegParams = LegParams()):
    """q'' from M q'' = tau - C q' - g (63), tau the total joint torque."""
    return jnp.linalg.solve(mass_matrix(q, lp), tau - coriolis(q, qd, lp) - gravity(q, lp))


def joint_inertias(lp: LegParams | None = None, gait=None) -> tuple[float, float]:
    """(J_hip, J_knee) of the joint model (58): the diagonal of M(q) at the mid-swing pose of the gait."""
    from .gait import Gait

    lp = LegParams() if lp is None else lp
    gait = Gait() if gait is None else gait
    q_mid = np.asarray(gait.joints(0.5 * gait.swing))
    M = np.asarray(mass_matrix(jnp.asarray(q_mid), lp))
    return float(M[0, 0]), float(M[1, 1])


# ----------------------------------------------------------------------------- closed forms (the filter's hot path)

def _absolute_terms(lp: LegParams):
    """Constants of the double pendulum in absolute angles (th1 = q1, th2 = q1 - q2)."""
    (m1, c1, I1), (m2, c2, I2) = lp.segment(0), lp.segment(1)
    L1, _ = lp.lengths
    return I1 + m1 * c1 ** 2 + m2 * L1 ** 2, m2 * L1 * c2, I2 + m2 * c2 ** 2, (m1 * c1 + m2 * L1) * GRAVITY, \
        m2 * c2 * GRAVITY


def dynamics_terms(q, qd, lp: LegParams = LegParams()):
    """(M(q), C(q, q') q', g(q)) of (63) in closed form (q = [hip, knee] flexion); equal to mass_matrix,
    coriolis and gravity (the autodiff Euler-Lagrange versions), a test checks it.

    In absolute angles th = T q, T = [[1, 0], [1, -1]]: M_th = [[a, b cos(q2)], [b cos(q2), d]], the
    velocity terms b sin(q2) [th2'^2, -th1'^2], gravity [g1 sin th1, g2 sin th2]; then M = T' M_th T etc.
    """
    a, b, d, g1, g2 = _absolute_terms(lp)
    c2, s2 = jnp.cos(q[1]), jnp.sin(q[1])
    th2 = q[0] - q[1]
    w1, w2 = qd[0], qd[0] - qd[1]
    bc = b * c2
    M = jnp.array([[a + 2 * bc + d, -bc - d], [-bc - d, d]])
    cv = b * s2 * jnp.stack([w2 ** 2, -w1 ** 2])
    gv = jnp.stack([g1 * jnp.sin(q[0]), g2 * jnp.sin(th2)])
    T = jnp.array([[1.0, 0.0], [1.0, -1.0]])
    return M, T.T @ cv, T.T @ gv


def inverse_2x2(M):
    """M^-1 of a 2 x 2 matrix in closed form."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return jnp.array([[M[1, 1], -M[0, 1]], [-M[1, 0], M[0, 0]]]) / det
