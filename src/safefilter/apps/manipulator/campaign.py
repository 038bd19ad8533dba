"""The manipulator's verification campaign (``safefilter verify manipulator``): random human walks and task cycles.

Each trial: the arm starts at rest in its backup set S_b (random joint 1, joints 2, 3 anywhere in the box
(53), wrist near home); a human walks a random path at v_max (straight legs in random directions, starting
within 1.5 m of the keep-out circle, never closer to the base axis than ``keep_out``) and is measured at
every filter step, which restarts the filter's clock x[12] (``HumanTaskScene.jump``); the nominal
controller (adversary ``"nominal"``) is the scenario's computed-torque law toward a task cycle (the arm's
targets in a random order, each held a random 1-2 s). Any of the generic adversaries (max, min, bangbang,
cem: open-loop torques) can be run with the same human walks instead.

A violation is the **true** h below -tol at any plant substep: every collision sphere against the human's
body (capsule of radius r0 and height H, clock 0) at its true position (linear between measurements),
and the backup-torque rows 1 - (tau_b,i / tau_max,i)^2. ``keep_out`` defaults to the radius of the
backup tube (largest horizontal reach of the spheres with joints 2, 3 in the box, sampled) plus r0 and
0.1 m: the human never reaches the folded arm, so the filter's union safety set (backup box or clear of
the reachable set) implies the physical clearance counted here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ...filters.base import FilterInfo
from ...robots import forward_dynamics, rnea
from ...verify.campaign import CampaignSetup, Scene
from .model import ARMS
from .safety import N_Q, N_X, Human, ManipulatorFilter
from .scenario import inverse_kinematics, random_walk

HORIZON, DT, STRIDE = 1.5, 0.01, 5


def tube_radius(mf: ManipulatorFilter, samples: int = 20000, seed: int = 0) -> float:
    """Largest horizontal distance from the base axis of any sphere's surface with joints 2, 3 in the box (53)
    (sampled over the box and the other joints; joint 1 does not change it)."""
    arm = mf.arm
    rng = np.random.default_rng(seed)
    Q = rng.uniform(-np.pi, np.pi, (samples, N_Q))
    Q[:, 1:3] = arm.backup_q + arm.backup_half * rng.choice([-1.0, 1.0], (samples, 2)) * rng.random((samples, 2)) ** 0.3
    P = np.asarray(jax.jit(jax.vmap(mf.sphere_centres))(jnp.asarray(Q)))
    return float(np.max(np.linalg.norm(P[:, :, :2], axis=2) + arm.sphere_radius))


class HumanTaskScene(Scene):
    """Per-step rows [c_k (2), c_k+1 (2), q*_k (6)]: the human measured now and at the next step, the task target.

    Args:
        mf: The manipulator problem (arm, human, backup law, sets).
        q_targets: ``(J, 6)`` joint targets of the task cycle.
        keep_out: The human's least distance from the base axis, m.
        box: The walk stays in [-box, box]^2, m.
        leg: Duration of one straight leg of the walk, s.
        hold: (min, max) seconds each target is held.
        kp: Position gain of the computed-torque nominal controller (accelerations capped at 3 rad/s^2).
        kd: Its velocity gain.
    """

    width = 4 + N_Q

    def __init__(self, mf: ManipulatorFilter, q_targets: np.ndarray, keep_out: float, box: float = 3.5,
                 leg: float = 0.5, hold: tuple = (1.0, 2.0), kp: float = 4.0, kd: float = 4.0):
        self.mf, self.q_targets = mf, np.asarray(q_targets, float)
        self.keep_out, self.box, self.leg, self.hold, self.kp, self.kd = keep_out, box, leg, hold, kp, kd
        hum = mf.human
        self._body = Human(hum.r0, hum.height, 0.0, "capsule")  # the body itself: no growth
        self._rho = jnp.asarray(mf.arm.sphere_radius)
        self._torque = mf.torque_set()
        self._tau = jnp.asarray(mf.arm.tau_max)

    def __repr__(self) -> str:
        return (f"HumanTaskScene({self.mf.arm.name}, v_max={self.mf.human.v_max}, keep_out={self.keep_out:.4f}, "
                f"box={self.box}, leg={self.leg}, hold={self.hold}, kp={self.kp}, kd={self.kd}, "
                f"targets={np.round(self.q_targets, 6).tolist()})")

    def draw(self, rng: np.random.Generator, steps: int, dt: float) -> np.ndarray:
        """A walk at v_max (legs of ``leg`` s) and a task cycle (random first target, random hold times)."""
        t = np.arange(steps + 1) * dt
        path = random_walk(rng, t[-1] + self.leg, self.mf.human.v_max, self.keep_out, self.box, self.leg,
                           speed=(1.0, 1.0), start=(self.keep_out, self.keep_out + 1.5))
        C = np.column_stack([np.interp(t, path[:, 0], path[:, 1]), np.interp(t, path[:, 0], path[:, 2])])
        J = len(self.q_targets)
        j, switch, idx = int(rng.integers(J)), 0.0, np.empty(steps, int)
        for k in range(steps):
            while t[k] >= switch:
                j, switch = (j + 1) % J, switch + rng.uniform(*self.hold)
            idx[k] = j
        return np.column_stack([C[:-1], C[1:], self.q_targets[idx]])

    def params(self, w):
        return {"human": w[:2]}

    def jump(self, x, w):
        """A new measurement at every step: the clock x[12] restarts."""
        return x.at[2 * N_Q].set(0.0)

    def h(self, x, w, frac):
        """Every sphere against the body at the true position (clock 0), and the backup-torque rows."""
        c = w[:2] + frac * (w[2:4] - w[:2])
        clear = self._body.clearance(self.mf.sphere_centres(x[:N_Q]), self._rho, c, 0.0)
        return jnp.concatenate([clear, self._torque.h(x)])

    def nominal(self, x, w):
        """Computed torque toward the step's target q* (the scenario's controller), clipped into U."""
        q, qd = x[:N_Q], x[N_Q:2 * N_Q]
        a = jnp.clip(self.kp * (w[4:] - q) - self.kd * qd, -3.0, 3.0)
        return jnp.clip(rnea(self.mf.chain, q, qd, a), -self._tau, self._tau)


class Unfiltered:
    """The campaign's comparison run without a filter: u = u_des clipped into U, the backup law reported as
    u_backup (filter-like: ``step(x, u_des, p)``, ``safety``, ``dt``, ``horizon``)."""

    def __init__(self, mf: ManipulatorFilter, horizon: float, dt: float):
        self.mf, self.safety, self.dt, self.horizon = mf, mf.safety_set(), dt, horizon
        self._lo, self._hi = jnp.asarray(-mf.arm.tau_max), jnp.asarray(mf.arm.tau_max)

    def step(self, x, u_des, p=None):
        u = jnp.clip(u_des, self._lo, self._hi)
        z = jnp.zeros(())
        return u, FilterInfo(status=jnp.int32(0), slack=z, h_min=z, h_backup_end=z, n_active=jnp.int32(0),
                             qp_iterations=jnp.int32(0), u_backup=self.mf.backup(x))


def _sampler(mf: ManipulatorFilter, margin: float = 1e-3):
    """Initial states at rest in S_b: joint 1 in [-1, 1] rad, joints 2, 3 in the box (53), wrist within 0.3 rad
    of home, clock 0; kept where every row of S_b exceeds ``margin``."""
    arm, S_b = mf.arm, mf.backup_set()
    hb = jax.jit(jax.vmap(S_b.h))

    def sample(rng: np.random.Generator, count: int) -> np.ndarray:
        out, got = [], 0
        while got < count:
            X = np.zeros((1024, N_X))
            X[:, 0] = rng.uniform(-1.0, 1.0, 1024)
            X[:, 1:3] = arm.backup_q + arm.backup_half * rng.uniform(-1.0, 1.0, (1024, 2))
            X[:, 3:N_Q] = arm.home[3:] + rng.uniform(-0.3, 0.3, (1024, 3))
            ok = np.min(np.asarray(hb(jnp.asarray(X))), axis=1) > margin
            out.append(X[ok])
            got += int(ok.sum())
        return np.concatenate(out)[:count]

    return sample


def setup(horizon: float = HORIZON, dt: float = DT, arm: str = "irb6640", stride: int = STRIDE,
          working_set_rounds: int = 1, keep_out: float | None = None, box: float = 3.5, interpolate: int = 1,
          filtered: bool = True, **filter_kw) -> CampaignSetup:
    """The campaign setup: the ManipulatorFilter's implicit filter (T = ``horizon``, rollout step ``dt``,
    constraint times every ``stride`` steps, Theorem 1 margins), the rigid-body plant, the human/task scene.

    Args:
        horizon: Backup horizon T, s.
        dt: Rollout step, s.
        arm: 'irb6640' or 'ur10'.
        stride: Constraint times every ``stride`` rollout steps.
        working_set_rounds: Growth rounds of the reduced QP path.
        keep_out: The human's least distance from the base axis, m; default: tube_radius + r0 + 0.1.
        box: The walk's square half-width, m.
        interpolate: Passed to the filter (Hermite interpolation between rollout steps).
        filtered: False: the comparison without a filter (``Unfiltered``; same scene, nominal and true h;
            no filter is built).
        **filter_kw (Any): Passed to ManipulatorFilter.make.

    Returns:
        The CampaignSetup (plant without mismatch parameters).
    """
    if arm not in ARMS:
        raise ValueError(f"arm must be one of {tuple(ARMS)}, got {arm!r}")
    a = ARMS[arm]()
    mf = ManipulatorFilter(a)
    if keep_out is None:
        keep_out = tube_radius(mf) + mf.human.r0 + 0.1
    if interpolate != 1:
        filter_kw["interpolate"] = interpolate
    if filtered:
        filt = mf.make(horizon, dt, stride=stride, working_set_rounds=working_set_rounds, **filter_kw)
    else:
        filt = Unfiltered(mf, horizon, dt)
    q_targets = np.array([inverse_kinematics(a, tg, a.home) for tg in a.targets])
    scene = HumanTaskScene(mf, q_targets, keep_out, box)
    chain = a.chain

    def plant(x, u, theta):
        q, qd = x[:N_Q], x[N_Q:2 * N_Q]
        return jnp.concatenate([qd, forward_dynamics(chain, q, qd, u), jnp.ones(1)])

    return CampaignSetup("manipulator" if arm == "irb6640" else f"manipulator-{arm}", mf.system, filt, plant, 0,
                         _sampler(mf), (), {"horizon": horizon, "dt": dt, "stride": stride, "arm": arm,
                                            "keep_out": keep_out}, scene)
