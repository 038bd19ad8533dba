"""The Sec. VII-B scenario (Fig. 16's loop): plant, task giver, computed-torque controller, human, filter.

* Plant: x' = f(x) + g(x) tau of the arm, integrated over every 5 ms step (zero-order hold) by
  scipy's adaptive Dormand-Prince (solve_ivp 'RK45', rtol = atol = 1e-9), as the paper's ODEint dopri5.
* Task giver: a cycle of end-effector targets; the next one once the tool is within ``reach`` m and slow.
* Controller (CONT): computed torque, tau_des = RNEA(q, qd, k_p (q* - q) - k_d qd) with q* from a
  damped least-squares inverse kinematics of the target (wrist held at the home angles), clipped into U.
* Human: a scripted path (``crossing_path``: walks into the work area in front of the arm and back) or
  a random walk at v_max (campaigns); measured every ``measure_every`` s; the filter's clock restarts
  at each measurement (x[12] = time since it).
* Filter (ASIF): ManipulatorFilter.make() at 200 Hz, or none.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

from ...robots import forward_dynamics, points, rnea
from .model import Arm
from .safety import N_Q, Human, ManipulatorFilter

CONTROL_DT = 0.005  # 200 Hz (paper)


def inverse_kinematics(arm: Arm, target: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Joint angles putting the tool at ``target`` (position only; joints 1-3 move, the wrist stays at q0).

    scipy's bounded least squares on the forward kinematics (Jacobian by autodiff), started with joint 1
    facing the target and joints 2, 3 a little out of the backup box; ValueError when the residual stays above 1 cm.
    """
    from scipy.optimize import least_squares

    link, off = np.array([arm.tool[0]]), arm.tool[1][None]
    q_full = np.array(q0, float)

    def fk3(q3):
        return points(arm.chain, jnp.concatenate([q3, jnp.asarray(q_full[3:])]), link, off)[0]

    fk, jac = jax.jit(fk3), jax.jit(jax.jacfwd(fk3))
    start = np.array([np.arctan2(target[1], target[0]), arm.backup_q[0] + 0.4, arm.backup_q[1] + 0.5])
    sol = least_squares(lambda v: np.asarray(fk(v)) - target, start, jac=lambda v: np.asarray(jac(v)),
                        bounds=(arm.q_lo[:3], arm.q_hi[:3]))
    if np.linalg.norm(sol.fun) > 0.01:
        raise ValueError(f"target {target.tolist()} is out of reach (residual {np.linalg.norm(sol.fun):.3f} m)")
    q_full[:3] = sol.x
    return q_full


def crossing_path(duration: float, v: float = 0.9, closest: float = 1.6) -> np.ndarray:
    """Waypoints (W, 3) of [time, a, b]: from (5, -3.5) into the work area in front of the arm and out to (5, 3.5).

    Walks at speed ``v`` <= v_max; it comes no closer than ``closest`` m to the base axis (outside the
    closed-off backup tube)."""
    pts = np.array([[5.0, -3.5], [closest + 0.6, -0.6], [closest, 0.0], [closest + 0.6, 0.6], [5.0, 3.5],
                    [5.0, -3.5]])
    t = [0.0]
    for a, b in zip(pts[:-1], pts[1:]):
        t.append(t[-1] + np.linalg.norm(b - a) / v)
    reps = int(np.ceil(duration / t[-1])) + 1
    T = np.concatenate([np.array(t[:-1]) + k * t[-1] for k in range(reps)] + [[reps * t[-1]]])
    P = np.concatenate([pts[:-1]] * reps + [pts[-1:]])
    return np.column_stack([T, P])


def random_walk(rng: np.random.Generator, duration: float, v_max: float, keep_out: float = 1.4,
                box: float = 5.0, leg: float = 1.0, speed: tuple = (0.3, 1.0),
                start: tuple | None = None) -> np.ndarray:
    """A random walk of straight legs of ``leg`` s at speeds ``speed`` (fractions of v_max) in [-box, box]^2,
    every leg (not only its end) at least ``keep_out`` from the base axis; ``start``: the range of the first
    point's distance from the axis (default: keep_out + 1 to the box)."""
    r_lo, r_hi = (keep_out + 1.0, np.inf) if start is None else start
    p = rng.uniform(-box, box, 2)
    while not r_lo <= np.linalg.norm(p) <= r_hi:
        p = rng.uniform(-box, box, 2)
    T, P = [0.0], [p.copy()]
    while T[-1] < duration:
        for _ in range(50):
            ang, v = rng.uniform(0, 2 * np.pi), rng.uniform(*speed) * v_max
            q = p + v * leg * np.array([np.cos(ang), np.sin(ang)])
            if _segment_distance(p, q) >= keep_out and np.all(np.abs(q) <= box):
                break
        else:
            q = p
        T.append(T[-1] + leg)
        P.append(q)
        p = q
    return np.column_stack([T, np.array(P)])


def _segment_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Distance from the origin (the base axis) to the segment [p, q] in the plane."""
    d = q - p
    s = np.clip(-p @ d / max(d @ d, 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(p + s * d))


def human_at(path: np.ndarray, t: float) -> np.ndarray:
    """The human's position (2,) at time t on a waypoint path (linear interpolation)."""
    return np.array([np.interp(t, path[:, 0], path[:, 1]), np.interp(t, path[:, 0], path[:, 2])])


@dataclass
class Run:
    """A logged run (arrays over the K control steps)."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    u_des: np.ndarray
    human: np.ndarray  # true positions (K, 2)
    measured: np.ndarray  # measured positions the filter saw (K, 2)
    clearance: np.ndarray  # min over spheres of the distance to the human's body (true position), m
    h: np.ndarray  # the filter's safety value min_i h_i(x) (with the measured human), or NaN without filter
    status: np.ndarray
    reached: int
    backup_traj: list  # (time, (N, 13) states) snapshots of the backup trajectory
    filtered: bool


class Scenario:
    """The closed loop of Fig. 16 for one arm.

    Args:
        arm: The arm.
        human: Human model (its v_max bounds the scripted and random paths).
        horizon: Backup horizon T, s.
        dt: Rollout step, s.
        measure_every: Human measurement period, s (a multiple of the 5 ms control step).
        filter_kw: Passed to ManipulatorFilter.make.
    """

    def __init__(self, arm: Arm, human: Human = Human(), horizon: float = 1.5, dt: float = 0.01,
                 measure_every: float = 0.05, **filter_kw):
        self.arm, self.human = arm, human
        self.mf = ManipulatorFilter(arm, human)
        self.horizon, self.dt = horizon, dt
        self.measure_every = measure_every
        self._filter_kw = filter_kw
        self._filt = None
        chain = arm.chain
        self._fd = jax.jit(lambda q, qd, tau: forward_dynamics(chain, q, qd, tau))
        self._rnea = jax.jit(lambda q, qd, a: rnea(chain, q, qd, a))
        link, off = np.array([arm.tool[0]]), arm.tool[1][None]
        self._tool = jax.jit(lambda q: points(chain, q, link, off)[0])
        rho = jnp.asarray(arm.sphere_radius)
        body = Human(human.r0, human.height, 0.0, "capsule")
        self._clear = jax.jit(lambda q, c: jnp.min(body.clearance(self.mf.sphere_centres(q), rho, c, 0.0)))
        safety = self.mf.safety_set()
        self._h = jax.jit(lambda x, c: jnp.min(safety.bind({"human": c}).h(x)))
        self.q_targets = [inverse_kinematics(arm, tg, arm.home) for tg in arm.targets]

    @property
    def filt(self):
        """The filter, built on first use (construction samples its checks: tens of seconds)."""
        if self._filt is None:
            self._filt = self.mf.make(self.horizon, self.dt, **self._filter_kw)
        return self._filt

    def controller(self, x: np.ndarray, q_star: np.ndarray, kp: float = 4.0, kd: float = 4.0) -> np.ndarray:
        """Computed torque toward q* (accelerations capped at 3 rad/s^2), clipped into U."""
        q, qd = x[:N_Q], x[N_Q:2 * N_Q]
        a = np.clip(kp * (q_star - q) - kd * qd, -3.0, 3.0)
        return np.clip(np.asarray(self._rnea(q, qd, a)), -self.arm.tau_max, self.arm.tau_max)

    def plant_step(self, x: np.ndarray, tau: np.ndarray, h: float = CONTROL_DT) -> np.ndarray:
        """The true x after h seconds of constant torque (adaptive Dormand-Prince)."""
        def rhs(_, z):
            return np.concatenate([z[N_Q:], np.asarray(self._fd(z[:N_Q], z[N_Q:], tau))])

        sol = solve_ivp(rhs, (0.0, h), x[:2 * N_Q], method="RK45", rtol=1e-9, atol=1e-9)
        return sol.y[:, -1]

    def run(self, duration: float, path: np.ndarray, *, filtered: bool = True, snapshots: tuple = (),
            progress: bool = False, reach: float = 0.1) -> Run:
        """Simulate ``duration`` s with the human on ``path`` ([time, a, b] waypoints).

        Args:
            duration: Seconds simulated.
            path: Human waypoints, (W, 3).
            filtered: With the safety filter (else the nominal torques go straight to the plant).
            snapshots: Times (s) at which the backup trajectory is stored (for the 3D figure).
            progress: Show a tqdm bar.
            reach: Target tolerance of the tool, m.

        Returns:
            The Run.
        """
        from tqdm import tqdm

        K = int(round(duration / CONTROL_DT))
        every = max(1, int(round(self.measure_every / CONTROL_DT)))
        z = np.concatenate([self.arm.home, np.zeros(N_Q)])
        log = {k: [] for k in ("x", "u", "ud", "hum", "meas", "clear", "h", "st")}
        target, reached, snaps = 0, 0, []
        snap_steps = {int(round(s / CONTROL_DT)) for s in snapshots}
        filt = self.filt if filtered else None
        c_meas, t_meas = human_at(path, 0.0), 0.0
        for k in tqdm(range(K), disable=not progress, desc="manipulator" + (" (filtered)" if filtered else "")):
            t = k * CONTROL_DT
            if k % every == 0:
                c_meas, t_meas = human_at(path, t), t
            x = np.concatenate([z, [t - t_meas]])
            q_star = self.q_targets[target]
            u_des = self.controller(x, q_star)
            if filt is not None:
                u, info = filt(x, u_des, params={"human": c_meas})
                st = int(info.status)
                hval = float(self._h(x, c_meas))
            else:
                u, st, hval = u_des, 0, float(self._h(x, c_meas))
            if k in snap_steps and filt is not None:
                snaps.append((t, self.backup_rollout(x), c_meas.copy(), t - t_meas))
            for key, v in zip(("x", "u", "ud", "hum", "meas", "clear", "h", "st"),
                              (x, u, u_des, human_at(path, t), c_meas, float(self._clear(z[:N_Q], human_at(path, t))),
                               hval, st)):
                log[key].append(v)
            tool = np.asarray(self._tool(z[:N_Q]))
            if np.linalg.norm(tool - self.arm.targets[target]) < reach and np.linalg.norm(z[N_Q:]) < 0.2:
                reached += 1
                target = (target + 1) % len(self.q_targets)
            z = self.plant_step(z, np.asarray(u, float))
        arr = {k: np.array(v) for k, v in log.items()}
        return Run(np.arange(K) * CONTROL_DT, arr["x"], arr["u"], arr["ud"], arr["hum"], arr["meas"],
                   arr["clear"], arr["h"], arr["st"], reached, snaps, filtered)

    def backup_rollout(self, x: np.ndarray) -> np.ndarray:
        """The backup trajectory from x (RK4 of the exact closed loop at dt), (N + 1, 13)."""
        f = jax.jit(self.mf.closed_loop)
        out = [np.asarray(x, float)]
        y = out[0]
        for _ in range(int(round(self.horizon / self.dt))):
            k1 = np.asarray(f(y))
            k2 = np.asarray(f(y + 0.5 * self.dt * k1))
            k3 = np.asarray(f(y + 0.5 * self.dt * k2))
            k4 = np.asarray(f(y + self.dt * k3))
            y = y + self.dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out.append(y)
        return np.array(out)


def summary(run: Run) -> dict:
    """min h, time in contact, targets reached per minute, intervention rate of a run."""
    minutes = run.t[-1] / 60.0 if len(run.t) > 1 else 1.0
    moved = np.any(np.abs(run.u - run.u_des) > 1e-6 * np.maximum(np.abs(run.u_des), 1.0), axis=1)
    return {
        "filtered": run.filtered,
        "min_h": float(np.nanmin(run.h)),
        "min_clearance_m": float(np.min(run.clearance)),
        "time_in_contact_s": float(np.sum(run.clearance < 0) * CONTROL_DT),
        "targets_per_minute": run.reached / minutes,
        "intervention_rate": float(np.mean(moved)),
        "fallback_steps": int(np.sum((run.status != 0) & (run.status != 1))) if run.filtered else 0,
    }
