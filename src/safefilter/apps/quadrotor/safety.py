"""The UAV's safety filter (Sec. VII-D, Figs. 27-31): velocity-loop model, backup law, performance filter,
blending (66)-(67) over the point-cloud safety set (65).

* Model of the closed vehicle (what the backup is rolled out on): the cascade
  of vehicle.py tracks a world-frame velocity command V, modelled as first
  order, x = [p, v], p' = v, v' = (V - v) / tau_v (tau_v = 1 / k_v = 0.25 s),
  |V_i| <= V_MAX.
* Safety set (65): h_i = |p - p_i|^2 - Delta_h^2 over the current cloud
  (``sf.PointCloud`` with the points as per-call parameters: a new scan every
  call, no recompile), Delta_h = 0.2 m.
* Backup law (Fig. 29): V_bak = 0 unless the vehicle is between the soft and
  hard margins of some point, then pointed away from the nearest points:
  a = sum_i w(d_i) (p - p_i) / d_i over the K nearest points (a k-d tree
  refreshed at sensor rate), w a smoothstep from 0 at Delta_s to 1 at
  Delta_h, V_bak = V_away a / sqrt(1 + |a|^2): smooth, |V_bak| < V_away. The
  nearest points may be approximate: safety comes from the exact check over
  all points along the rollout.
* Backup set: stopped, |v|^2 <= v_b^2 (v_b > V_away).
* Blending (66)-(67): v_safe = lambda v_perf + (1 - lambda) V_bak with lambda
  = 1 - exp(-3 h / (Delta_s^2 - Delta_h^2)) (``sf.BlendingFilter`` with
  ``switching="exp"``); h the SBI value min over the rollout of min_i h_i
  (its units are m^2, so the printed (Delta_s - Delta_h) of (67) is read as
  Delta_s^2 - Delta_h^2: lambda reaches 1 - e^-3 = 0.95 once the whole backup
  trajectory stays Delta_s from every point). Where h <= 0 (outside the SBI,
  e.g. right after a map update, Fig. 31) the output is V_bak exactly: the
  vehicle follows the backup law until feasible again.
* Performance filter (Fig. 30): V_des is shaped by the closest point to the
  backup trajectory (not to the vehicle): the approach speed towards it is
  limited to a ramp from 0 at Delta_h to v_max at Delta_p and, past the soft
  margin, a push away is added.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

import safefilter as sf

V_MAX = 5.0  # m/s, the planner's cap (paper)
VZ_MAX = 2.0  # m/s vertical command limit


@dataclass(frozen=True)
class FilterConfig:
    """Margins (m), model and backup constants, rollout grid."""

    delta_h: float = 0.2  # hard margin (65)
    delta_s: float = 1.0  # soft margin (67), Fig. 28
    delta_p: float = 2.5  # performance filter: distance at which the approach speed starts to be limited
    tau_v: float = 0.25  # s, velocity-loop time constant (1 / k_v of the cascade)
    v_away: float = 0.3  # m/s, backup push-away speed (Fig. 29)
    v_b: float = 0.4  # m/s, backup set: |v| <= v_b
    k_push: float = 1.5  # 1/s, performance filter push past the soft margin
    horizon: float = 1.0  # s
    dt: float = 0.01  # s
    near: int = 64  # nearest points used by the backup law and the performance filter
    margin: float = 0.0  # m, tracking margin: the filter keeps the points delta_h + margin away (model mismatch)


def velocity_model(cfg: FilterConfig) -> sf.ControlAffine:
    """x = [p, v]; p' = v, v' = (V - v) / tau_v; |V| within (V_MAX, V_MAX, VZ_MAX)."""
    tau = cfg.tau_v
    umax = np.array([V_MAX, V_MAX, VZ_MAX])
    return sf.ControlAffine(lambda x: jnp.concatenate([x[3:], -x[3:] / tau]),
                            lambda x: jnp.concatenate([jnp.zeros((3, 3)), jnp.eye(3) / tau]), -umax, umax, n=6)


def _smoothstep(u):
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def backup_velocity(x, near, cfg: FilterConfig):
    """V_bak (Fig. 29) at state x from the nearest points ``near`` (K, 3)."""
    d_vec = x[:3] - near
    d = jnp.sqrt(jnp.sum(d_vec * d_vec, axis=1) + 1e-12)
    w = _smoothstep((cfg.delta_s - d) / (cfg.delta_s - cfg.delta_h))
    a = jnp.sum((w / d)[:, None] * d_vec, axis=0)
    return cfg.v_away * a / jnp.sqrt(1.0 + jnp.sum(a * a))


def make_filter(cfg: FilterConfig, n_points: int) -> sf.BlendingFilter:
    """The blending filter (66)-(67) for clouds of ``n_points`` points (pad smaller scans by repetition)."""
    system = velocity_model(cfg)
    lo = np.r_[-1e4 * np.ones(3), -V_MAX * np.ones(3)]
    dh = cfg.delta_h + cfg.margin
    cloud = sf.PointCloud(lambda p: p["points"], dh, range(3), 6, bounds=(lo, -lo))
    vb2 = cfg.v_b ** 2
    backup_set = sf.FunctionSet(lambda x: jnp.array([vb2 - jnp.sum(x[3:] ** 2)]), 6, bounds=(lo, -lo))
    example = {"points": _example_points(n_points), "near": _example_points(cfg.near)}
    return sf.BlendingFilter(system, cloud, lambda x, p: backup_velocity(x, p["near"], cfg), backup_set,
                             cfg.horizon, cfg.dt, switching="exp", delta=cfg.delta_s ** 2 - dh ** 2,
                             scale=1.0, scale_b=vb2 / 3.0, params=example, check_backup_set=False,
                             domain=(np.r_[-5.0 * np.ones(3), -V_MAX * np.ones(3)],
                                     np.r_[5.0 * np.ones(3), V_MAX * np.ones(3)]))


def _example_points(n: int) -> np.ndarray:
    """n points on a sphere of radius 6 m around the origin (only the shape matters: the construction's
    sampled checks run on states within 5 m of the origin)."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))
    return 6.0 * d / np.linalg.norm(d, axis=1, keepdims=True)


def backup_rollout(x, near, cfg: FilterConfig):
    """Positions (steps + 1, 3) of the backup trajectory from x on the velocity model (Euler, step cfg.dt)
    with the backup law looking at ``near``: what Figs. 28 and 30 draw."""
    steps = int(round(cfg.horizon / cfg.dt))

    def body(y, _):
        V = backup_velocity(y, near, cfg)
        y = y + cfg.dt * jnp.concatenate([y[3:], (V - y[3:]) / cfg.tau_v])
        return y, y[:3]

    _, traj = jax.lax.scan(body, x, None, length=steps)
    return jnp.concatenate([x[None, :3], traj])


@partial(jax.jit, static_argnames=("cfg",))
def performance_filter(x, v_des, near, cfg: FilterConfig):
    """(V_perf, d_star, closest rollout position) of Fig. 30: V_des shaped by the closest point to the backup
    trajectory (backup_rollout; among the ``near`` points)."""
    traj = backup_rollout(x, near, cfg)
    D = jnp.sum((traj[:, None, :] - near[None]) ** 2, axis=-1)  # (steps + 1, K)
    k = jnp.argmin(D)
    i, j = k // near.shape[0], k % near.shape[0]
    diff = traj[i] - near[j]
    d_star = jnp.sqrt(D[i, j] + 1e-12)
    n = diff / d_star  # away from the closest point
    approach = -jnp.dot(v_des, n)  # speed towards it
    allowed = V_MAX * jnp.clip((d_star - cfg.delta_h) / (cfg.delta_p - cfg.delta_h), 0.0, 1.0)
    cut = jnp.maximum(approach - allowed, 0.0)
    push = cfg.k_push * jnp.maximum(cfg.delta_s - d_star, 0.0)
    return v_des + (cut + push) * n, d_star, traj[i]


class NearestPoints:
    """The K nearest points of the current cloud to a position: a k-d tree built at every scan."""

    def __init__(self, points: np.ndarray, k: int):
        self.points, self.k = points, int(k)
        self.tree = cKDTree(points)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        _, idx = self.tree.query(p, k=min(self.k, len(self.points)))
        idx = np.atleast_1d(idx)
        if len(idx) < self.k:
            idx = np.r_[idx, np.full(self.k - len(idx), idx[0])]
        return self.points[idx]
