"""Simulated users: the human torque u_ext on [hip, knee] as a pure JAX function of the joint state.

Every user type is ``torque(q, qd, t, theta, w_open) -> (2,)`` with ``theta`` a per-step random vector
(``THETA`` numbers, uniform in [0, 1)) and ``w_open`` an open-loop torque for this control period
(only the "random" user uses it). The simulation clips the torque into the bounds [w_min, w_max]
the filter is robust to (the robust condition is a statement about bounded torques); how often the
clip acts is reported.

* ``passive``: no effort; the passive viscoelasticity of the joints pulls towards a resting posture.
* ``weak``: tries to walk the nominal gait, with a weak, late (50 ms) and partial effort.
* ``deviating``: actively walks a different gait, the nominal one plus a bump of 1.5 guide widths to one side
  (random per step and joint) over the swing.
* ``long_steps``: walks the nominal gait with 35 % more amplitude (Fig. 25: "trying to take long steps").
* ``random``: random bounded torques, piecewise constant, half of the steps bang-bang between the bounds.
* ``none``: nobody in the exoskeleton (u_ext = 0): the empty exoskeleton hanging in the air (Figs. 20, 23).
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp
import numpy as np

from .gait import Gait

USERS = ("passive", "weak", "deviating", "long_steps", "random", "none")
THETA = 4
#: passive joint stiffness (N m / rad) and damping (N m s / rad), rest posture (rad): order of magnitude of
#: measured passive hip/knee moments (small compared with the PD gains)
PASSIVE_K, PASSIVE_B, REST = (8.0, 3.0), (1.0, 0.3), (0.0, 0.35)
#: the users' own tracking gains on their intended trajectory (N m / rad, N m s / rad)
USER_K, USER_D = (150.0, 40.0), (25.0, 4.0)


def make_user(kind: str, gait: Gait, J: tuple[float, float], alpha: float, widths: tuple[float, float]) -> Callable:
    """The torque law of user ``kind`` (see the module docstring) for joint inertias J and feed-forward alpha."""
    if kind not in USERS:
        raise ValueError(f"unknown user type {kind!r}; choose from {USERS}")
    Jv, K, D = jnp.asarray(J), jnp.asarray(USER_K), jnp.asarray(USER_D)
    Kp, Bp, rest = jnp.asarray(PASSIVE_K), jnp.asarray(PASSIVE_B), jnp.asarray(REST)
    missing = 1.0 - alpha  # the share of the gait's inertia torque the exoskeleton's feed-forward leaves to the user
    W = jnp.asarray(widths)

    def passive(q, qd, t):
        return -Kp * (q - rest) - Bp * qd

    if kind == "passive":
        return lambda q, qd, t, th, wo: passive(q, qd, t)
    if kind == "weak":
        def weak(q, qd, t, th, wo):
            effort = 0.3 + 0.3 * th[:2]  # 30-60 % of what the gait needs, 50 ms late
            tl = t - 0.05
            return passive(q, qd, t) + effort * (missing * Jv * gait.joints(tl, 2)
                                                 + 0.5 * (K * (gait.joints(tl) - q) + D * (gait.joints(tl, 1) - qd)))
        return weak
    if kind == "deviating":
        def deviating(q, qd, t, th, wo):
            s, sw = t / gait.swing, gait.swing
            amp = 1.5 * W * jnp.where(th[:2] < 0.5, -1.0, 1.0)
            off = amp * jnp.sin(jnp.pi * s)
            doff = amp * jnp.pi / sw * jnp.cos(jnp.pi * s)
            ddoff = -amp * (jnp.pi / sw) ** 2 * jnp.sin(jnp.pi * s)
            q_u, qd_u = gait.joints(t) + off, gait.joints(t, 1) + doff
            return missing * Jv * gait.joints(t, 2) + Jv * ddoff + K * (q_u - q) + D * (qd_u - qd)
        return deviating
    if kind == "long_steps":
        def long_steps(q, qd, t, th, wo):
            scale = 1.35 + 0.1 * th[0]
            q_u, qd_u, qdd_u = (gait.joints(t, k, scale) for k in (0, 1, 2))
            return missing * Jv * qdd_u + K * (q_u - q) + D * (qd_u - qd)
        return long_steps
    if kind == "none":
        return lambda q, qd, t, th, wo: jnp.zeros(2)
    return lambda q, qd, t, th, wo: wo  # random: the open-loop signal


def random_torques(rng: np.random.Generator, count: int, steps: int, lo, hi, dt: float,
                   hold=(0.02, 0.2)) -> np.ndarray:
    """(count, steps, 2) piecewise-constant torques in [lo, hi]: even rows bang-bang between the bounds, odd rows
    uniform levels; hold times uniform in ``hold`` seconds."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    out = np.empty((count, steps, 2))
    for i in range(count):
        for j in range(2):
            k = 0
            while k < steps:
                d = max(1, int(round(rng.uniform(*hold) / dt)))
                v = (hi[j] if rng.random() < 0.5 else lo[j]) if i % 2 == 0 else rng.uniform(lo[j], hi[j])
                out[i, k:k + d, j] = v
                k += d
    return out
