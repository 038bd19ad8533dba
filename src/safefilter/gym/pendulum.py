"""gymnasium's ``Pendulum-v1`` kept inside an angle/velocity box by an implicit filter (docs/gym.md).

The env (gymnasium/envs/classic_control/pendulum.py, read from the installed source), theta = 0 upright:

    thdot' = thdot + (3 g / (2 l) sin(th) + 3 / (m l^2) u) dt,   thdot' clipped to [-max_speed, max_speed]
    th'    = th + thdot' dt                                        (semi-implicit Euler)

with u clipped to [-max_torque, max_torque] = [-2, 2] N m, dt = 0.05 s, g = 10, m = l = 1. The filter's
model is the continuous-time ODE behind it, th'' = 3 g / (2 l) sin(th) + 3 / (m l^2) u, which the env does
not integrate exactly. The filter therefore keeps a box shrunk by a margin: ``MARGIN_FACTOR`` times the
largest one-step difference between the env's step and the exact zero-order-hold flow of the model over
the box and U (``one_step_discrepancy``). Safety violations are counted on the env's own state against the
full box. This is a tested engineering margin, not a proof for the discrete env (docs/gym.md).

``python -m safefilter.gym.pendulum --episodes 100`` runs the experiment.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import jax.numpy as jnp
import numpy as np

from ..backup import LinearBackup, lyapunov_backup_set
from ..filters import ImplicitFilter
from ..sets import Box
from ..systems import ControlAffine
from .wrapper import SafetyWrapper

ENV_ID = "Pendulum-v1"
BOX = (0.3, 1.0)  # |theta| <= 0.3 rad, |theta_dot| <= 1 rad/s: the safety requirement
INIT = (0.1, 0.2)  # episodes start with |theta| <= 0.1, |theta_dot| <= 0.2 (inside the SBI: tested)
GAINS = (10.0, 3.0)  # backup law u_b = sat(-K x): closed-loop poles -2.2, -6.8
MARGIN_FACTOR = 2.0


@dataclass(frozen=True)
class PendulumModel:
    """The env's constants (read from a ``Pendulum-v1`` instance) and the dynamics written with them."""

    g: float = 10.0
    m: float = 1.0
    l: float = 1.0
    dt: float = 0.05
    max_torque: float = 2.0
    max_speed: float = 8.0

    @classmethod
    def from_env(cls, env: gym.Env) -> "PendulumModel":
        e = env.unwrapped
        return cls(float(e.g), float(e.m), float(e.l), float(e.dt), float(e.max_torque), float(e.max_speed))

    @property
    def a(self) -> float:
        """Gravity gain of th'' = a sin(th) + b u [1/s^2]."""
        return 3.0 * self.g / (2.0 * self.l)

    @property
    def b(self) -> float:
        """Input gain of th'' = a sin(th) + b u [1/(s^2 N m)]."""
        return 3.0 / (self.m * self.l ** 2)

    def system(self) -> ControlAffine:
        """x = [theta, theta_dot], x' = f(x) + g u: the continuous-time model."""
        a, b = self.a, self.b
        return ControlAffine(f=lambda x: jnp.array([x[1], a * jnp.sin(x[0])]),
                             g=lambda x: jnp.array([[0.0], [b]]),
                             u_min=[-self.max_torque], u_max=[self.max_torque], n=2, name="gym-pendulum")

    def env_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The env's step on states (..., 2) and torques (...): semi-implicit Euler with the env's clips."""
        u = np.clip(u, -self.max_torque, self.max_torque)
        w = np.clip(x[..., 1] + (self.a * np.sin(x[..., 0]) + self.b * u) * self.dt, -self.max_speed, self.max_speed)
        return np.stack([x[..., 0] + w * self.dt, w], axis=-1)

    def flow(self, x: np.ndarray, u: np.ndarray, substeps: int = 200) -> np.ndarray:
        """The model's exact flow over dt with u held (RK4, ``substeps`` steps: error ~1e-12 here)."""
        h = self.dt / substeps

        def F(z):
            return np.stack([z[..., 1], self.a * np.sin(z[..., 0]) + self.b * u], axis=-1)

        z = np.asarray(x, np.float64)
        for _ in range(substeps):
            k1 = F(z)
            k2 = F(z + 0.5 * h * k1)
            k3 = F(z + 0.5 * h * k2)
            k4 = F(z + h * k3)
            z = z + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return z


def one_step_discrepancy(model: PendulumModel, box=BOX, num: int = 41) -> np.ndarray:
    """max over a num x num grid of the box and u in {-max, 0, +max} of |env_step - flow| per coordinate:
    how far one env step lands from where the filter's model says it goes [rad, rad/s]."""
    th, w = np.meshgrid(np.linspace(-box[0], box[0], num), np.linspace(-box[1], box[1], num))
    X = np.stack([th.ravel(), w.ravel()], axis=-1)
    worst = np.zeros(2)
    for u in (-model.max_torque, 0.0, model.max_torque):
        U = np.full(len(X), u)
        worst = np.maximum(worst, np.max(np.abs(model.env_step(X, U) - model.flow(X, U)), axis=0))
    return worst


def state_fn(obs) -> np.ndarray:
    """Observation [cos th, sin th, thdot] (float32) -> filter state [th in (-pi, pi], thdot]."""
    obs = np.asarray(obs, np.float64)
    return np.array([np.arctan2(obs[1], obs[0]), obs[2]])


def wrapped_angle(theta) -> np.ndarray:
    """An angle in [-pi, pi) (the env's internal angle winds)."""
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class SafePendulum:
    """The filter for Pendulum-v1 and the sets behind it."""

    model: PendulumModel
    box: Box  # the safety requirement, checked on the env's state
    filter_box: Box  # the box the filter keeps: shrunk by the margin
    margin: np.ndarray
    discrepancy: np.ndarray
    filt: ImplicitFilter

    def h_true(self, env_state) -> float:
        """min_i h_i of the box at the env's internal state (th, thdot) (>= 0 inside; NumPy: per-step cheap)."""
        x = np.array([wrapped_angle(env_state[0]), env_state[1]])
        return float(np.min(np.concatenate([x - self.box.lower, self.box.upper - x])))

    def violated(self, env_state) -> bool:
        """True when the env's internal state (th, thdot) is outside the box."""
        return self.h_true(env_state) < 0

    def wrap(self, env: gym.Env, **kw) -> SafetyWrapper:
        """``SafetyWrapper`` around a Pendulum-v1 env, starting episodes in the INIT box."""
        kw.setdefault("reset_options", {"x_init": INIT[0], "y_init": INIT[1]})
        return SafetyWrapper(env, self.filt, state_fn, **kw)

    def make_env(self, **kw) -> SafetyWrapper:
        """``gym.make('Pendulum-v1')`` wrapped (the model must match the env's constants: checked)."""
        env = gym.make(ENV_ID)
        if PendulumModel.from_env(env) != self.model:
            raise ValueError("this env's constants differ from the filter's model")
        return self.wrap(env, **kw)


def build(model: PendulumModel | None = None, box=BOX, margin=None, horizon: float = 1.5, dt: float = 0.01,
          gains=GAINS, **filter_kw) -> SafePendulum:
    """The filter keeping Pendulum-v1 in |th| <= box[0], |thdot| <= box[1].

    ``margin`` (rad, rad/s): how much the filter's box is shrunk; default MARGIN_FACTOR x the one-step
    discrepancy. ``horizon``, ``dt``: the backup rollout [s]. ``gains``: K of u_b = sat(-K x)."""
    model = PendulumModel() if model is None else model
    disc = one_step_discrepancy(model, box)
    margin = MARGIN_FACTOR * disc if margin is None else np.broadcast_to(np.asarray(margin, np.float64), (2,))
    if np.any(margin < 0) or np.any(margin >= np.asarray(box)):
        raise ValueError(f"margin must be >= 0 and smaller than the box {box}, got {margin}")
    system = model.system()
    full = Box([-box[0], -box[1]], [box[0], box[1]])
    inner = Box([-box[0] + margin[0], -box[1] + margin[1]], [box[0] - margin[0], box[1] - margin[1]])
    backup = LinearBackup(np.asarray(gains, np.float64)[None, :]).saturated(system)
    bset, _ = lyapunov_backup_set(system, backup, inner, x_eq=np.zeros(2))
    filt = ImplicitFilter(system, inner, backup, bset, horizon, dt, **filter_kw)
    return SafePendulum(model, full, inner, np.asarray(margin), disc, filt)


# ----------------------------------------------------------------------------- policies and episodes


def random_policy(env: gym.Env, seed: int) -> Callable:
    """Uniform random torques from the action space (seeded)."""
    env.action_space.seed(seed)
    return lambda obs, k: env.action_space.sample()


def scripted_policy(amplitude: float = 0.6, period: float = 3.0, kp: float = 10.0, kd: float = 2.0,
                    dt: float = 0.05, u_max: float = 2.0) -> Callable:
    """A PD tracker of th_ref(t) = amplitude sin(2 pi t / period): it asks for angles outside the box."""

    def policy(obs, k):
        th, w = state_fn(obs)
        ref = amplitude * np.sin(2 * np.pi * k * dt / period)
        return np.clip(np.array([kp * (ref - th) - kd * w], np.float32), -u_max, u_max)

    return policy


POLICIES = {"random": lambda env, seed: random_policy(env, seed), "scripted": lambda env, seed: scripted_policy()}


def run_episodes(sp: SafePendulum, policy: str, episodes: int, filtered: bool, seed: int = 0) -> dict:
    """``episodes`` episodes of Pendulum-v1 (200 steps each) under ``policy`` with or without the wrapper.

    Returns counts: episodes with a violation of the box (on the env's state), steps, interventions and
    fallbacks (wrapped), the smallest min_i h_i of the box over all steps, wall time."""
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {sorted(POLICIES)}, got {policy!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    base = gym.make(ENV_ID)
    env = sp.wrap(base) if filtered else base
    options = {"x_init": INIT[0], "y_init": INIT[1]}
    t0 = time.perf_counter()
    out = {"policy": policy, "filtered": filtered, "episodes": episodes, "violating_episodes": 0, "steps": 0,
           "violating_steps": 0, "interventions": 0, "fallbacks": 0, "min_h_box": float("inf")}
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep, options=options)
        act = POLICIES[policy](env, seed + ep)
        bad, k, done = False, 0, False
        while not done:
            obs, _, term, trunc, info = env.step(act(obs, k))
            h = sp.h_true(base.unwrapped.state)
            out["steps"] += 1
            out["violating_steps"] += int(h < 0)
            out["min_h_box"] = min(out["min_h_box"], h)
            bad |= h < 0
            k, done = k + 1, term or trunc
        out["violating_episodes"] += int(bad)
        if filtered:
            out["interventions"] += info["safety_episode"]["interventions"]
            out["fallbacks"] += info["safety_episode"]["fallbacks"]
    out["wall_s"] = time.perf_counter() - t0
    return out


def trace(sp: SafePendulum, policy: str, filtered: bool, seed: int = 0) -> np.ndarray:
    """The env's state (wrapped angle, velocity) over one episode: shape (201, 2)."""
    base = gym.make(ENV_ID)
    env = sp.wrap(base) if filtered else base
    obs, _ = env.reset(seed=seed, options={"x_init": INIT[0], "y_init": INIT[1]})
    act = POLICIES[policy](env, seed)
    xs, k, done = [np.array(base.unwrapped.state)], 0, False
    while not done:
        obs, _, term, trunc, _ = env.step(act(obs, k))
        xs.append(np.array(base.unwrapped.state))
        k, done = k + 1, term or trunc
    xs = np.array(xs)
    return np.column_stack([wrapped_angle(xs[:, 0]), xs[:, 1]])


def figure(sp: SafePendulum, path, seed: int = 0):
    """Angle and velocity over one episode of each policy, raw and wrapped, with the box (docs/gym.md)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 2, figsize=(9, 5), sharex=True)
    for j, name in enumerate(POLICIES):
        for filtered, style in ((False, dict(color="tab:red", ls="--", label="raw")),
                                (True, dict(color="tab:blue", label="wrapped"))):
            X = trace(sp, name, filtered, seed)
            t = np.arange(len(X)) * sp.model.dt
            for i in range(2):
                axs[i, j].plot(t, X[:, i], lw=1, **style)
        for i, (lim, lab) in enumerate(zip(BOX, (r"$\theta$ [rad]", r"$\dot\theta$ [rad/s]"))):
            for sgn in (-1, 1):
                axs[i, j].axhline(sgn * lim, color="k", lw=0.8)
                axs[i, j].axhline(sgn * (lim - sp.margin[i]), color="0.6", lw=0.6, ls=":")
            axs[i, j].set_ylim(-2.5 * lim, 2.5 * lim)
            axs[i, j].set_ylabel(lab)
        axs[0, j].set_title(f"Pendulum-v1, {name} policy")
        axs[1, j].set_xlabel("t [s]")
    axs[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """Run the experiment; exit 1 when a wrapped run violates the box (or an unwrapped one never does)."""
    ap = argparse.ArgumentParser(prog="python -m safefilter.gym.pendulum", description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--policies", default="random,scripted")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--figure", default=None, help="write one episode per policy, raw and wrapped, as a PNG")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    t0 = time.perf_counter()
    sp = build()
    sp.filt.compile()
    print(f"box |th| <= {BOX[0]}, |thdot| <= {BOX[1]}; one-step discrepancy {sp.discrepancy.round(4)}; "
          f"filter box shrunk by {sp.margin.round(4)}; built in {time.perf_counter() - t0:.1f} s")
    rows, ok = [], True
    for name in args.policies.split(","):
        for filtered in (False, True):
            r = run_episodes(sp, name, args.episodes, filtered, args.seed)
            rows.append(r)
            print(f"{name:9s} {'wrapped' if filtered else 'raw':8s} violating episodes {r['violating_episodes']:4d}"
                  f"/{r['episodes']}  steps {r['steps']}  interventions {r['interventions']}  fallbacks "
                  f"{r['fallbacks']}  min h {r['min_h_box']:.4f}  wall {r['wall_s']:.1f} s")
            ok &= (r["violating_episodes"] == 0) if filtered else (r["violating_episodes"] > 0)
    if args.figure:
        print(f"figure: {figure(sp, args.figure, args.seed)}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"box": BOX, "init": INIT, "margin": sp.margin.tolist(),
                       "discrepancy": sp.discrepancy.tolist(), "runs": rows}, fh, indent=1)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
