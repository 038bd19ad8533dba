"""Simulated steps with the virtual guides (Figs. 20, 21, 23-25 analogues): users, batches of steps, summaries.

A step is one swing (t from 0 to T_swing), started at toe-off from the nominal state plus a small random
tracking error (inside the robust SBI). The controller runs every ``CONTROL_DT`` (zero-order hold on the
exoskeleton torque u_v and on the human torque u_ext), the plant is integrated with RK4 substeps. All
steps of a batch are one vmapped ``lax.scan`` over the filters' pure ``step`` functions.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...filters.base import FilterStatus
from ...flow import rk_step
from .foot import FootGuide
from .gait import Gait
from .joint import CONTROL_DT, JointGuide, make_joint_guides
from .users import THETA, USERS, make_user, random_torques

#: |u_v| above this counts as "assisted" in the summaries [N m]
ASSIST_THRESHOLD = 0.5
VIOLATION_TOL = 1e-6


class Steps(NamedTuple):
    """A batch of simulated steps (B steps, K control periods)."""

    t: np.ndarray  # (K + 1,)
    z: np.ndarray  # (B, K + 1, 5)
    u: np.ndarray  # (B, K, 2) exoskeleton torque u_v
    w: np.ndarray  # (B, K, 2) human torque applied (clipped into the bounds)
    w_raw: np.ndarray  # (B, K, 2) human torque the user model asked for
    weight: np.ndarray  # (B, K, F) blending weight lambda of each filter
    status: np.ndarray  # (B, K, F)
    h: np.ndarray  # (B, K + 1, R) the true guide rows along the step
    h0: np.ndarray  # (B,) the least normalised SBI value of the filters at the start


class Loop(NamedTuple):
    """What a batch simulation needs: the pure pieces of one guide setup."""

    step: Callable  # z -> (u (2,), weight (F,), status (F,), sbi h (F,))
    plant: Callable  # (z, u, w) -> z'
    guide: Callable  # z -> (R,) true guide rows
    q: Callable  # z -> (q (2,), qd (2,))
    start: Callable  # (e0 (2,), de0 (2,)) -> z0
    lo: np.ndarray  # human torque bounds (2,)
    hi: np.ndarray
    J: tuple  # joint inertias for the users' models
    alpha: float
    widths: tuple  # guide widths the deviating user aims beyond (rad)
    t_end: float


def joint_loop(hip: JointGuide, knee: JointGuide) -> Loop:
    """The joint guides (58)-(62): hip and knee filtered independently, z = [q_h, q_h', q_k, q_k', t]."""
    ph, pk = hip.params, knee.params
    gait = hip.gait
    Jv = jnp.array([ph.J, pk.J])
    al = jnp.array([ph.alpha, pk.alpha])

    def step(z):
        uh, ih = hip.step(z[jnp.array([0, 1, 4])], jnp.zeros(1))
        uk, ik = knee.step(z[jnp.array([2, 3, 4])], jnp.zeros(1))
        return (jnp.concatenate([uh, uk]), jnp.stack([ih.extra.weight, ik.extra.weight]),
                jnp.stack([ih.status, ik.status]), jnp.stack([ih.extra.h, ik.extra.h]))

    def plant(z, u, w):  # (58) per joint, with the feed-forward alpha J q_des''
        qdd = (u + al * Jv * gait.joints(z[4], 2) + w) / Jv
        return jnp.stack([z[1], qdd[0], z[3], qdd[1], jnp.ones(())])

    def guide(z):
        return jnp.stack([hip.guide.h(z[jnp.array([0, 1, 4])])[0], knee.guide.h(z[jnp.array([2, 3, 4])])[0]])

    def start(e0, de0):
        return np.array([*hip.start(e0[0], de0[0])[:2], *knee.start(e0[1], de0[1])[:2], 0.0])

    return Loop(step, plant, guide, lambda z: (z[jnp.array([0, 2])], z[jnp.array([1, 3])]), start,
                np.array([ph.w_min, pk.w_min]), np.array([ph.w_max, pk.w_max]), (ph.J, pk.J), ph.alpha,
                (ph.width, pk.width), hip.t_end)


def foot_loop(fg: FootGuide) -> Loop:
    """The feature guide (63)-(64): both joints filtered together, z = [q1, q2, q1', q2', t]."""

    def step(z):
        u, info = fg.step(z, jnp.zeros(2))
        return u, info.extra.weight[None], info.status[None], info.extra.h[None]

    hip, knee = fg.joints
    from .leg import mass_matrix

    M = np.asarray(mass_matrix(jnp.asarray(np.asarray(fg.gait.joints(0.5 * fg.gait.swing))), fg.leg))
    return Loop(step, fg.plant, fg.guide.h, lambda z: (z[:2], z[2:4]), lambda e0, de0: fg.start(e0, de0),
                np.array([hip.w_min, knee.w_min]), np.array([hip.w_max, knee.w_max]), (M[0, 0], M[1, 1]),
                fg.alpha, (hip.width, knee.width), fg.t_end)


class Simulator:
    """Compiled batch simulation of a Loop for every user type (one compile: the user is a ``lax.switch``)."""

    def __init__(self, loop: Loop, *, dt: float = CONTROL_DT, substeps: int = 2, gait: Gait | None = None):
        self.loop, self.dt, self.substeps = loop, float(dt), int(substeps)
        self.gait = Gait() if gait is None else gait
        self.K = int(round(loop.t_end / dt))
        users = [make_user(k, self.gait, loop.J, loop.alpha, loop.widths) for k in USERS]
        lo, hi = jnp.asarray(loop.lo), jnp.asarray(loop.hi)
        hs = self.dt / self.substeps

        def one(kind, z0, W_open, theta):
            def body(z, wo):
                u, lam, st, _ = loop.step(z)
                q, qd = loop.q(z)
                w_raw = jax.lax.switch(kind, users, q, qd, z[4], theta, wo)
                w = jnp.clip(w_raw, lo, hi)

                def sub(s, _):
                    return rk_step(lambda y: loop.plant(y, u, w), s, hs, "rk4"), None

                zn = jax.lax.scan(sub, z, None, length=self.substeps)[0]
                return zn, (zn, u, w, w_raw, lam, st, loop.guide(zn))

            _, (zs, us, ws, wr, lam, st, h) = jax.lax.scan(body, z0, W_open)
            return (jnp.concatenate([z0[None], zs]), us, ws, wr, lam, st,
                    jnp.concatenate([loop.guide(z0)[None], h]))

        self._run = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))
        self._sbi = jax.jit(jax.vmap(lambda z: jnp.min(loop.step(z)[3])))

    def start_states(self, rng: np.random.Generator, count: int, spread: float = 0.25, min_h: float = 0.05):
        """``count`` toe-off states: nominal plus errors e0 ~ U(+-spread * width), de0 ~ U(+-spread rad/s), kept
        where every filter's SBI value exceeds ``min_h`` (so each step starts inside the robust SBI)."""
        W = np.asarray(self.loop.widths)
        out, tries = [], 0
        while sum(len(o) for o in out) < count:
            e0 = rng.uniform(-1, 1, (4 * count, 2)) * spread * W
            de0 = rng.uniform(-1, 1, (4 * count, 2)) * spread
            Z = np.stack([self.loop.start(a, b) for a, b in zip(e0, de0)])
            out.append(Z[np.asarray(self._sbi(jnp.asarray(Z))) > min_h])
            tries += 1
            if tries > 20:
                raise RuntimeError("no toe-off state near the nominal one lies in the robust SBI: the guide is "
                                   "too narrow for the human torque bounds")
        return np.concatenate(out)[:count]

    def run(self, kind: str, count: int = 30, *, seed: int = 0) -> Steps:
        """``count`` steps of user ``kind`` (users.USERS)."""
        if kind not in USERS:
            raise ValueError(f"unknown user type {kind!r}; choose from {USERS}")
        rng = np.random.default_rng(seed)
        z0 = self.start_states(rng, count)
        theta = rng.random((count, THETA))
        W_open = (random_torques(rng, count, self.K, self.loop.lo, self.loop.hi, self.dt) if kind == "random"
                  else np.zeros((count, self.K, 2)))
        out = self._run(USERS.index(kind), jnp.asarray(z0), jnp.asarray(W_open), jnp.asarray(theta))
        z, u, w, wr, lam, st, h = (np.asarray(a) for a in out)
        h0 = np.asarray(self._sbi(jnp.asarray(z0)))
        return Steps(np.arange(self.K + 1) * self.dt, z, u, w, wr, lam, st, h, h0)


def simulate_steps(loop: Loop, kind: str, count: int = 30, *, seed: int = 0, **kw) -> Steps:
    """``count`` steps of user ``kind`` with the guides of ``loop`` (builds a Simulator: reuse one for many)."""
    return Simulator(loop, **kw).run(kind, count, seed=seed)


def summarize(res: Steps) -> dict:
    """Guide violations, assistance and fallbacks of a batch of steps."""
    hmin = res.h.min(axis=(1, 2))
    au = np.abs(res.u)
    return {
        "steps": int(res.z.shape[0]),
        "violations": int(np.sum(hmin < -VIOLATION_TOL)),
        "min_guide_h": float(hmin.min()),
        "mean_abs_u": au.mean(axis=(0, 1)).tolist(),
        "max_abs_u": au.max(axis=(0, 1)).tolist(),
        "assisted_fraction": float(np.mean(np.any(au > ASSIST_THRESHOLD, axis=2))),
        "assisted_fraction_per_joint": np.mean(au > ASSIST_THRESHOLD, axis=(0, 1)).tolist(),
        "human_torque_clipped_fraction": float(np.mean(np.any(np.abs(res.w - res.w_raw) > 1e-12, axis=2))),
        "fallbacks": int(np.sum(res.status != FilterStatus.OK)),
        "min_start_sbi": float(res.h0.min()),
    }


def run_users(sim: Simulator, users=USERS, count: int = 30, seed: int = 0, progress: bool = False) -> dict:
    """{user: Steps} for every user type."""
    it = users
    if progress:
        from tqdm import tqdm

        it = tqdm(users, desc="users", unit="user")
    return {k: sim.run(k, count, seed=seed + i) for i, k in enumerate(it)}


def make_loops(shape: str = "constant", **kw) -> tuple[Loop, Loop]:
    """(joint-guide loop, foot-guide loop) of the default user."""
    hip, knee = make_joint_guides(shape, **kw)
    return joint_loop(hip, knee), foot_loop(FootGuide())
