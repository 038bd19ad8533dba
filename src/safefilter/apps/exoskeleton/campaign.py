"""Verification campaigns of the virtual guides (safefilter verify exoskeleton / exoskeleton-foot).

The generic campaign (safefilter.verify) drives a filter with adversarial inputs in the system's input box.
Here that box is [u_v (2,), u_ext (2,)]: the adversary chooses both the desired assistive torque u_des
the filter blends (62) and the human torque u_ext in its bounds, each constant at a bound ("max", "min"),
bang-bang between them at random switching times ("bangbang"), or searched for the worst ("cem"). The
campaign's "filter" (``GuidePair``) passes u_ext through unchanged and filters u_v, so its intervention
statistics are those of u_v alone. A violation is min over the run of the *true* guide h (59) / (64) < -tol.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ...filters.base import FilterInfo
from ...sets import FunctionSet
from ...systems import ControlAffine
from ...verify.campaign import CampaignSetup
from .foot import FootGuide, input_matrix
from .joint import CONTROL_DT, make_joint_guides

PARAM_NAMES = ("hip_inertia", "knee_inertia")


class GuidePair:
    """A filter-like adapter for the campaign: z = [5 states], u = [u_v (2,), u_ext (2,)] -> (u, info).

    ``step(z, ud)`` filters ud[:2] through the guide filter(s) and passes ud[2:] (the human torque) through.
    ``safety`` is the true guide (what violations are counted against), ``dt`` the control period.
    """

    def __init__(self, steps, safety: FunctionSet, dt: float, horizon: float, filters):
        self._steps, self.safety, self.dt, self.horizon, self.filters = steps, safety, float(dt), horizon, filters

    def step(self, z, ud):
        u_v, ub, status, h, hb = self._steps(z, ud[:2])
        return jnp.concatenate([u_v, ud[2:]]), FilterInfo(
            status=status, slack=jnp.zeros(()), h_min=h, h_backup_end=hb, n_active=jnp.int32(0),
            qp_iterations=jnp.int32(0), u_backup=jnp.concatenate([ub, ud[2:]]))


class _Info(NamedTuple):
    u: jax.Array
    ub: jax.Array
    status: jax.Array
    h: jax.Array
    hb: jax.Array


def _sampler(sbi, q_des, qd_des, t_end, widths, speed: float, margin: float, order):
    """States at random times of the step with random tracking errors, kept where the guides' SBI > margin."""
    sbi = jax.jit(jax.vmap(sbi))
    W = np.asarray(widths)

    def sample(rng: np.random.Generator, count: int) -> np.ndarray:
        out, got, tries = [], 0, 0
        while got < count:
            B = 1024
            t = rng.uniform(0.0, 0.9 * t_end, B)
            q = np.asarray(q_des(t)) + rng.uniform(-1, 1, (B, 2)) * W
            qd = np.asarray(qd_des(t)) + rng.uniform(-1, 1, (B, 2)) * speed
            Z = np.concatenate([q, qd, t[:, None]], 1)[:, order]
            ok = np.asarray(sbi(jnp.asarray(Z))) > margin
            out.append(Z[ok])
            got += int(ok.sum())
            tries += 1
            if tries > 50:
                raise RuntimeError("no sampled state lies in the guides' robust SBI")
        return np.concatenate(out)[:count]

    return sample


def _no_interpolate(interpolate) -> None:
    if interpolate != 1:
        raise ValueError("the exoskeleton guides roll out on their own grid (dt = 0.02 s, h checked at every step): "
                         "--interpolate is not supported here")


def setup(horizon: float | None = None, dt: float = CONTROL_DT, margin: float = 1e-3, shape: str = "constant",
          joints: str = "both", interpolate: int = 1, **guide_kw) -> CampaignSetup:
    """Joint guides (58)-(62) of hip and knee, z = [q_h, q_h', q_k, q_k', t]; ``dt`` is the control period.

    ``joints="hip"`` (or "knee") filters only that joint (the other one then gets no assistance but is
    still simulated and its guide not counted): a smaller campaign for tests."""
    _no_interpolate(interpolate)
    if joints not in ("both", "hip", "knee"):
        raise ValueError(f"joints must be 'both', 'hip' or 'knee', got {joints!r}")
    hip, knee = make_joint_guides(shape, horizon=horizon, **guide_kw)
    ph, pk = hip.params, knee.params
    gait = hip.gait
    Jv, al = jnp.array([ph.J, pk.J]), jnp.array([ph.alpha, pk.alpha])
    use = {"both": (True, True), "hip": (True, False), "knee": (False, True)}[joints]
    ih, ik = jnp.array([0, 1, 4]), jnp.array([2, 3, 4])

    def steps(z, ud):
        outs = []
        for on, g, idx, k in ((use[0], hip, ih, 0), (use[1], knee, ik, 1)):
            if on:
                u, info = g.step(z[idx], ud[k:k + 1])
                outs.append(_Info(u, info.u_backup, info.status, info.extra.h, info.h_backup_end))
            else:
                outs.append(_Info(jnp.zeros(1), jnp.zeros(1), jnp.int32(0), jnp.inf, jnp.inf))
        return (jnp.concatenate([o.u for o in outs]), jnp.concatenate([o.ub for o in outs]),
                jnp.maximum(outs[0].status, outs[1].status), jnp.minimum(outs[0].h, outs[1].h),
                jnp.minimum(outs[0].hb, outs[1].hb))

    def guide(z):
        rows = []
        if use[0]:
            rows.append(hip.guide.h(z[ih]))
        if use[1]:
            rows.append(knee.guide.h(z[ik]))
        return jnp.concatenate(rows)

    lo, hi = hip.guide.bounds()
    box = (np.array([lo[0], lo[1], *knee.guide.bounds()[0][:2], lo[2]]),
           np.array([hi[0], hi[1], *knee.guide.bounds()[1][:2], hi[2]]))
    safety = FunctionSet(guide, 5, bounds=box)

    def f(z):
        return jnp.stack([z[1], al[0] * gait.q(0, z[4], 2), z[3], al[1] * gait.q(1, z[4], 2), jnp.ones(())])

    G = np.zeros((5, 4))
    G[1, 0] = G[1, 2] = 1.0 / ph.J
    G[3, 1] = G[3, 3] = 1.0 / pk.J
    u_lo = np.array([-ph.u_max, -pk.u_max, ph.w_min, pk.w_min])
    u_hi = np.array([ph.u_max, pk.u_max, ph.w_max, pk.w_max])
    system = ControlAffine(f, lambda z: jnp.asarray(G), u_lo, u_hi, n=5, name="exoskeleton joint guides")

    def plant(z, u, theta):  # inertia mismatch: the true J is theta_j times the model's
        qdd = (u[:2] + al * Jv * gait.joints(z[4], 2) + u[2:]) / (Jv * theta[:2])
        return jnp.stack([z[1], qdd[0], z[3], qdd[1], jnp.ones(())])

    def sbi(z):
        return steps(z, jnp.zeros(2))[3]

    filt = GuidePair(steps, safety, dt, hip.filter.horizon, (hip, knee))
    sample = _sampler(sbi, gait.joints, lambda t: gait.joints(t, 1), hip.t_end,
                      (ph.width, pk.width), 1.0, margin, [0, 2, 1, 3, 4])
    return CampaignSetup("exoskeleton", system, filt, plant, len(PARAM_NAMES), sample, PARAM_NAMES,
                         {"dt": dt, "horizon": hip.filter.horizon, "shape": shape, "joints": joints,
                          "robust_mode": (hip.robust_mode, knee.robust_mode)})


def foot_setup(horizon: float | None = None, dt: float = CONTROL_DT, margin: float = 1e-3, interpolate: int = 1,
               **guide_kw) -> CampaignSetup:
    """Feature guide (63)-(64) on the leg, z = [q1, q2, q1', q2', t]; plant mismatch: the accelerations scaled."""
    _no_interpolate(interpolate)
    fg = FootGuide(horizon=horizon, **guide_kw)
    hip, knee = fg.joints
    gait, lp = fg.gait, fg.leg

    def steps(z, ud):
        u, info = fg.step(z, ud)
        return u, info.u_backup, info.status, info.extra.h, info.h_backup_end

    filt = GuidePair(steps, fg.guide, dt, fg.filter.horizon, (fg,))
    E = lambda z: input_matrix(z, lp)  # noqa: E731
    u_lo = np.array([-hip.u_max, -knee.u_max, hip.w_min, knee.w_min])
    u_hi = np.array([hip.u_max, knee.u_max, hip.w_max, knee.w_max])
    system = ControlAffine(fg.system.f, lambda z: jnp.concatenate([E(z), E(z)], axis=1), u_lo, u_hi, n=5,
                           name="exoskeleton foot guide")

    def plant(z, u, theta):
        # the model with the human+exoskeleton inertia scaled by theta_0 (thigh) and theta_1 (shank) is
        # approximated by scaling the accelerations the torques cause (first order in the mismatch)
        zd = fg.system.f(z) + E(z) @ (u[:2] + u[2:])
        return zd.at[2].set(zd[2] / theta[0]).at[3].set(zd[3] / theta[1])

    sample = _sampler(lambda z: steps(z, jnp.zeros(2))[3], gait.joints, lambda t: gait.joints(t, 1),
                      fg.t_end, (hip.width, knee.width), 1.0, margin, [0, 1, 2, 3, 4])
    return CampaignSetup("exoskeleton-foot", system, filt, plant, 2, sample, ("thigh_inertia", "shank_inertia"),
                         {"dt": dt, "horizon": fg.filter.horizon, "eps_x": fg.eps_x})
