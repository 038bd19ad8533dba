"""Feature-based virtual guide, paper Sec. VII-C3, eqs. (63)-(64): the swing foot must move forward at least
as fast as the nominal one.

Model (63) on z = [q1, q2, q1', q2', t] (leg.py, Winter's segments plus an
assumed exoskeleton): M(q) q'' = u_v + u_id(q) + u_f(t) + u_ext - C(q, q') q' - g(q),
with the joint idealisation u_id = g(q) (gravity compensated exactly in the
model) and the gait feed-forward u_f(t) = alpha (M(q_des) q_des'' + C(q_des, q_des') q_des').
Both joint torques u_v = [hip, knee] are filtered together by the damped
blending law (62) (power 3, u_des = 0); the backup law is the same PD
tracking of the nominal joint trajectory as for the joint guides (61).

Guide (64): h = (p_x(q) - p_x(q_des(t)) + eps_x) / eps_x >= 0 over the step,
p_x the ankle's forward position relative to the hip (ankle locked);
optional ground clearance: (p_y(q) - p_y(q_des(t)) + eps_y) / eps_y >= 0
(the foot not lower than nominal by more than eps_y). Torque rows
1 - (u_b,i / u_max,i)^2 keep the PD clip inactive along the backup rollouts.

Robustness to the human torque u_ext in the box [w_min, w_max] (both joints):
the SBI is the least over the four rollouts at the box's corners (vertex
rollouts, ``DisturbanceVertices(..., matrix=E)`` with E = [0; M^-1; 0]).
**This is not a proof for the nonlinear leg**: a time-varying torque may
push the foot further back than every constant corner. What is relied on is
the assumption that the corners bound the foot's backward excursion under
the backup law over the step; ``vertex_gap`` measures it against Monte-Carlo
disturbance signals (random piecewise-constant, bang-bang), and the margins
``eps_x`` and ``margin`` must absorb what it finds (docs/exoskeleton.md has
the numbers).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..._config import ensure_x64
from ...filters import BlendingFilter
from ...rollouts import DisturbanceVertices
from ...sets import Box, FunctionSet
from ...systems import ControlAffine
from .gait import Gait
from .joint import DT, EXTRA, JointParams, default_horizon, default_joints
from .leg import LegParams, dynamics_terms, foot, inverse_2x2


@dataclass(frozen=True)
class FootPD:
    """u_b = clip(Kp (q_des - q) + Kd (q_des' - q'), -u_max, u_max) on both joints (61)."""

    Kp: np.ndarray
    Kd: np.ndarray
    u_max: np.ndarray
    gait: Gait

    def raw(self, z):
        t = z[4]
        return (jnp.asarray(self.Kp) * (self.gait.joints(t) - z[:2])
                + jnp.asarray(self.Kd) * (self.gait.joints(t, 1) - z[2:4]))

    def __call__(self, z):
        u = jnp.asarray(self.u_max)
        return jnp.clip(self.raw(z), -u, u)


def feedforward_coefficients(lp: LegParams, gait: Gait, harmonics: int = 12, points: int = 400) -> np.ndarray:
    """Fourier coefficients (2, 2K + 1) of the gait's inverse-dynamics torque M(q_des) q_des'' + C(q_des, q_des')
    over one cycle: u_f is this series (a precomputed table, as the paper's PHZD feed-forward is), so the rollout
    evaluates one cos/sin pair per stage instead of the leg's dynamics at the reference."""
    c = np.arange(points) / points
    t = (c - gait.toe_off) * gait.cycle
    qs, qds, qdds = (np.asarray(gait.joints(jnp.asarray(t), k)) for k in (0, 1, 2))
    tau = np.stack([np.asarray(dynamics_terms(jnp.asarray(a), jnp.asarray(b), lp)[0] @ jnp.asarray(d)
                               + dynamics_terms(jnp.asarray(a), jnp.asarray(b), lp)[1]) for a, b, d in zip(qs, qds, qdds)])
    cols = [np.ones_like(c)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(2 * np.pi * k * c), np.sin(2 * np.pi * k * c)]
    coef, *_ = np.linalg.lstsq(np.stack(cols, 1), tau, rcond=None)
    return coef.T


def leg_system(lp: LegParams, gait: Gait, u_max, alpha: float = 1.0) -> ControlAffine:
    """(63) with gravity compensation and feed-forward, z = [q, q', t]; input u_v (2,)."""
    from .gait import _series

    ff_coef = alpha * feedforward_coefficients(lp, gait)

    def accel_free(z):
        q, qd, t = z[:2], z[2:4], z[4]
        M, cv, _ = dynamics_terms(q, qd, lp)
        c = gait.toe_off + t / gait.cycle
        ff = jnp.stack([_series(ff_coef[0], c, 0), _series(ff_coef[1], c, 0)])
        return inverse_2x2(M) @ (ff - cv)  # u_id = g(q) cancels gravity

    f = lambda z: jnp.concatenate([z[2:4], accel_free(z), jnp.ones(1)])  # noqa: E731
    g = lambda z: input_matrix(z, lp)  # noqa: E731
    u_max = np.asarray(u_max, dtype=np.float64)
    return ControlAffine(f, g, -u_max, u_max, n=5, name="exoskeleton swing leg")


def input_matrix(z, lp: LegParams):
    """[0; M(q)^-1; 0], shape (5, 2): how a joint torque (u_v or u_ext) enters z'."""
    M, _, _ = dynamics_terms(z[:2], z[2:4], lp)
    return jnp.concatenate([jnp.zeros((2, 2)), inverse_2x2(M), jnp.zeros((1, 2))])


class FootGuide:
    """The feature-based guide filter (63)-(64): ``filt(z)`` -> (u_v (2,), info), z = [q1, q2, q1', q2', t]."""

    def __init__(self, joints: tuple[JointParams, JointParams] | None = None, *, leg: LegParams | None = None,
                 gait: Gait | None = None, eps_x: float = 0.15, clearance: float | None = None,
                 power: float = 3.0, zeta: float = 0.05, margin: float = 0.1, dt: float = DT,
                 horizon: float | None = None, alpha: float | None = None):
        ensure_x64()  # before any jax.numpy evaluation of the gait and the leg
        self.gait = Gait() if gait is None else gait
        self.leg = LegParams() if leg is None else leg
        hip, knee = default_joints(self.leg, self.gait) if joints is None else joints
        self.joints = (hip, knee)
        if not (np.isfinite(eps_x) and eps_x > 0):
            raise ValueError(f"eps_x must be a positive distance [m], got {eps_x!r}")
        if clearance is not None and not (np.isfinite(clearance) and clearance > 0):
            raise ValueError(f"clearance must be None or a positive distance [m], got {clearance!r}")
        if not 0 <= margin < 1:
            raise ValueError(f"margin must be a fraction of eps in [0, 1), got {margin!r}")
        self.eps_x, self.clearance, self.margin = float(eps_x), clearance, float(margin)
        self.t_end = T_end = self.gait.swing
        horizon = default_horizon(T_end, dt) if horizon is None else float(horizon)
        if horizon + 1e-9 < T_end + dt:
            raise ValueError(f"horizon {horizon:g} s must exceed the step ({T_end:g} s) by at least dt = {dt:g}")
        u_max = np.array([hip.u_max, knee.u_max])
        self.law = FootPD(np.array([hip.Kp, knee.Kp]), np.array([hip.Kd, knee.Kd]), u_max, self.gait)
        self.alpha = hip.alpha if alpha is None else float(alpha)
        self.system = leg_system(self.leg, self.gait, u_max, self.alpha)
        box = self._box(horizon)
        self.guide = FunctionSet(self._rows(1.0, torque=False), 5, bounds=box)
        self.safety = FunctionSet(self._rows(1.0 - margin), 5, bounds=box)
        lo, hi = np.array([hip.w_min, knee.w_min]), np.array([hip.w_max, knee.w_max])
        self.corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
        inf = np.inf
        # S_b = {t >= T_swing}: invariant (t' = 1) and inside the safety set (every row is 1 there) by
        # construction, so the library's sampled backup-set checks (~30 s here) are skipped
        self.backup_set = Box([-inf] * 4 + [T_end], [inf] * 5)
        lp = self.leg
        with warnings.catch_warnings():  # the clip kinks u_b; the blending filter uses no derivative of u_b
            warnings.filterwarnings("ignore", message="the backup law is not smooth")
            self.filter = BlendingFilter(
                self.system, self.safety, self.law, self.backup_set, horizon, dt, switching="damped", power=power,
                zeta=zeta, scale=1.0, scale_b=EXTRA, domain=box, check_backup_set=False,
                rollout=DisturbanceVertices(self.corners, matrix=lambda z: input_matrix(z, lp)))

    def _box(self, horizon):
        ts = np.linspace(0.0, self.t_end, 200)
        qs, qds = np.asarray(self.gait.joints(ts)), np.asarray(self.gait.joints(ts, 1))
        w = np.array([3.0 * j.width for j in self.joints])
        return (np.concatenate([qs.min(0) - w, qds.min(0) - 6.0, [0.0]]),
                np.concatenate([qs.max(0) + w, qds.max(0) + 6.0, [self.t_end + horizon]]))

    def _rows(self, narrow: float, torque: bool = True):
        """z -> rows: forward guide (64) [and clearance], torque rows; 1 once the step is over."""
        T_end, lp, gait, law = self.t_end, self.leg, self.gait, self.law
        ex, ey, u_max = self.eps_x, self.clearance, jnp.asarray(self.law.u_max)

        def rows(z):
            t = z[4]
            p, p_des = foot(z[:2], lp), foot(gait.joints(t), lp)
            out = [(p[0] - p_des[0] + narrow * ex) / ex]  # (64)
            if ey is not None:
                out.append((p[1] - p_des[1] + narrow * ey) / ey)
            rs = jnp.stack(out)
            if torque:
                rs = jnp.concatenate([rs, 1.0 - (law.raw(z) / u_max) ** 2])
            return jnp.where(t < T_end, rs, 1.0)

        return rows

    def __call__(self, z, u_des=(0.0, 0.0)):
        return self.filter(np.asarray(z, dtype=np.float64), np.asarray(u_des, dtype=np.float64).reshape(2))

    @property
    def step(self):
        return self.filter.step

    def start(self, e0=(0.0, 0.0), de0=(0.0, 0.0)) -> np.ndarray:
        """The state at toe-off with joint tracking errors e0, de0 (rad, rad/s)."""
        q0, qd0 = np.asarray(self.gait.joints(0.0)), np.asarray(self.gait.joints(0.0, 1))
        return np.concatenate([q0 + np.asarray(e0), qd0 + np.asarray(de0), [0.0]])

    def plant(self, z, u, w):
        """z' of the leg under the exoskeleton torque u and the human torque w (both (2,)): the model (63)."""
        return self.system.f(z) + input_matrix(z, self.leg) @ (u + w)


def vertex_gap(guide: FootGuide, states: np.ndarray, *, signals: int = 64, seed: int = 0, hold=(0.02, 0.2)):
    """How far Monte-Carlo human torques push the guide below the vertex rollouts' worst case, under the backup law.

    For each state, the backup closed loop is rolled out (RK4, the filter's dt) under the four constant
    corners and under ``signals`` random piecewise-constant signals in the box (half of them bang-bang
    between the corners' values, random hold times in ``hold`` s). Returns (vertex min h, signal min h)
    per state, h the guide rows (64) un-narrowed: the assumption holds on these samples where
    signal min >= vertex min.
    """
    from ...flow import rk_step

    rng = np.random.default_rng(seed)
    dt, steps = guide.filter.dt, guide.filter.steps
    lo, hi = guide.corners.min(0), guide.corners.max(0)
    W = np.empty((signals, steps, 2))
    for i in range(signals):
        for j in range(2):
            k = 0
            while k < steps:
                d = max(1, int(round(rng.uniform(*hold) / dt)))
                W[i, k:k + d, j] = (hi[j] if rng.random() < 0.5 else lo[j]) if i % 2 == 0 else rng.uniform(lo[j], hi[j])
                k += d
    W = np.concatenate([np.broadcast_to(guide.corners[:, None, :], (4, steps, 2)), W])
    h_fn = guide.guide.h
    f_cl = guide.system.closed_loop(guide.law)
    lp = guide.leg

    def roll(z0, ws):
        def body(z, w):
            z = rk_step(lambda s: f_cl(s) + input_matrix(s, lp) @ w, z, dt, "rk4")
            return z, jnp.min(h_fn(z))
        return jnp.minimum(jnp.min(h_fn(z0)), jnp.min(jax.lax.scan(body, z0, ws)[1]))

    H = np.asarray(jax.jit(jax.vmap(lambda z0: jax.vmap(lambda ws: roll(z0, ws))(jnp.asarray(W))))(
        jnp.asarray(states)))
    return H[:, :4].min(1), H[:, 4:].min(1)
