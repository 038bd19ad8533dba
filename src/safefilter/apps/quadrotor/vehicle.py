"""The quadrotor: rigid-body plant and the velocity -> attitude -> rate cascade PID of Fig. 27 (NumPy).

Plant (world frame, z up; body rates omega in the body frame):

    p' = v,   m v' = f R e3 - m g e3 - c_d v,   R' = R [omega]_x,   J omega' = tau - omega x J omega

with collective thrust f in [0, f_max] (thrust-to-weight ``twr``) and body
torques |tau_i| <= tau_max. Cascade at the control rate (300 Hz, the paper's
simulation rate):

* velocity PI: a_cmd = k_v (V - v) + k_i int (V - v), horizontal part limited
  by the tilt limit; thrust vector F = m (a_cmd + g e3) + c_d v;
* attitude P (geometric, on SO(3)): desired body axis b3 = F / |F| and yaw
  psi_d; omega_d = -k_R vee(R_d^T R - R^T R_d) / 2 (+ yaw feed-forward 0);
* rate P: tau = J k_w (omega_d - omega) + omega x J omega; f = F . R e3.

The closed velocity loop is then close to v' = (V - v) / tau_v with tau_v =
1 / k_v (the filter's model, model.py); the attitude lag and the tilt and
thrust limits are the model mismatch the true-surface distance measures.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

G = 9.81


@dataclass(frozen=True)
class QuadParams:
    """Mass (kg), inertia diagonal (kg m^2), drag (kg/s), thrust-to-weight, max tilt (rad), torque limit (N m),
    and the cascade gains (velocity P and I, attitude P, rate P)."""

    mass: float = 1.0
    inertia: tuple = (0.0082, 0.0082, 0.0149)
    drag: float = 0.1
    twr: float = 2.5
    tilt_max: float = np.deg2rad(60.0)
    tau_max: float = 2.0
    k_v: float = 4.0
    k_i: float = 0.5
    k_R: float = 25.0
    k_w: float = 80.0
    k_z: float = 4.0


@dataclass
class QuadState:
    """Position, velocity (world), rotation matrix (body to world), body rates, velocity-error integral."""

    p: np.ndarray
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    w: np.ndarray = field(default_factory=lambda: np.zeros(3))
    integral: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> "QuadState":
        return QuadState(self.p.copy(), self.v.copy(), self.R.copy(), self.w.copy(), self.integral.copy())

    @property
    def yaw(self) -> float:
        return float(np.arctan2(self.R[1, 0], self.R[0, 0]))


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def _expm_so3(w, dt):
    """exp([w dt]_x) by Rodrigues."""
    th = np.linalg.norm(w) * dt
    K = _hat(w * dt)
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * (K @ K)


def controller(s: QuadState, V: np.ndarray, yaw_d: float, dt: float, q: QuadParams):
    """Cascade PID: (thrust f, torques tau) tracking the world-frame velocity V with yaw yaw_d; updates the
    integral in place."""
    J = np.asarray(q.inertia)
    e = V - s.v
    s.integral = np.clip(s.integral + e * dt, -2.0, 2.0)
    a = q.k_v * e + q.k_i * s.integral
    F = q.mass * (a + np.array([0, 0, G])) + q.drag * s.v
    F[2] = max(F[2], 0.2 * q.mass * G)
    horiz = np.hypot(F[0], F[1])
    lim = F[2] * np.tan(q.tilt_max)
    if horiz > lim:
        F[:2] *= lim / horiz
    fmax = q.twr * q.mass * G
    nF = np.linalg.norm(F)
    if nF > fmax:
        F *= fmax / nF
        nF = fmax
    b3 = F / nF
    c = np.array([np.cos(yaw_d), np.sin(yaw_d), 0.0])
    b2 = np.cross(b3, c)
    b2 /= np.linalg.norm(b2)
    Rd = np.c_[np.cross(b2, b3), b2, b3]
    E = Rd.T @ s.R - s.R.T @ Rd
    eR = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
    wd = -q.k_R * eR
    tau = J * (q.k_w * (wd - s.w)) + np.cross(s.w, J * s.w)
    tau = np.clip(tau, -q.tau_max, q.tau_max)
    f = float(np.clip(F @ s.R[:, 2], 0.0, fmax))
    return f, tau


def plant_step(s: QuadState, f: float, tau: np.ndarray, dt: float, q: QuadParams, substeps: int = 2) -> QuadState:
    """Integrate the rigid body for dt (semi-implicit Euler, ``substeps`` steps, rotation by the exponential)."""
    J = np.asarray(q.inertia)
    h = dt / substeps
    for _ in range(substeps):
        acc = f / q.mass * s.R[:, 2] - np.array([0, 0, G]) - q.drag / q.mass * s.v
        s.v = s.v + h * acc
        s.p = s.p + h * s.v
        s.w = s.w + h * (tau - np.cross(s.w, J * s.w)) / J
        s.R = s.R @ _expm_so3(s.w, h)
    return s


def hover(p: np.ndarray) -> QuadState:
    """Hovering at p, level, yaw 0."""
    return QuadState(np.asarray(p, float).copy())
