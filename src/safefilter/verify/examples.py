"""Small multi-input systems for campaigns, tests and benchmarks (issue #12): k-D double integrators.

``double_integrator(k)``: k independent double integrators q_i'' = u_i, |u_i| <= 1.
``point_mass(k)``: one of them in a box with round obstacles, with a saturated PD backup law and its
verified Lyapunov backup set, and the implicit filter (21) on it (the default QP: KKT enumeration for
k = 2, 3). Shared by benchmarks/multi_input*.py and tests/test_multi_input_safety.py.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..backup import lyapunov_backup_set, saturate
from ..filters import ImplicitFilter
from ..sets import FunctionSet
from ..systems import ControlAffine

#: Disc centres (radius 0.3) of the 2-input system and sphere centres of the 3-input one.
OBSTACLES = ((0.8, 0.2), (-0.5, -0.9), (0.2, 1.2))
SPHERES = ((0.6, 0.3, 0.0), (-0.5, -0.6, 0.4))


def double_integrator(k: int, with_time: bool = False) -> ControlAffine:
    """k independent double integrators q_i'' = u_i, |u_i| <= 1; state [q, q_dot] (and t), eq. (1)."""
    s = ControlAffine(lambda x: jnp.concatenate([x[k:], jnp.zeros(k)]),
                      lambda x: jnp.concatenate([jnp.zeros((k, k)), jnp.eye(k)]), -np.ones(k), np.ones(k), n=2 * k)
    return s.with_time() if with_time else s


def point_mass_box(k: int) -> tuple[np.ndarray, np.ndarray]:
    """The state box of ``point_mass``: |p_i| <= 2 (k = 2) or 1.5 (k >= 3), |v_i| <= 1."""
    edge = 2.0 if k == 2 else 1.5
    return np.r_[-edge * np.ones(k), -np.ones(k)], np.r_[edge * np.ones(k), np.ones(k)]


def point_mass(k: int, centres=None, horizon: float = 1.0, dt: float = 0.01, **filter_kw):
    """k-D double integrator in ``point_mass_box(k)`` with round obstacles of radius 0.3 at ``centres``
    (default: OBSTACLES for k = 2, SPHERES for k = 3); backup law: saturated PD to rest at the origin;
    backup set: its Lyapunov ellipsoid, verified inside the safety set and invariant at construction.

    Returns (system, filter, (safety, backup, backup_set, lo, hi)); ``filter_kw`` go to ImplicitFilter."""
    if centres is None:
        centres = OBSTACLES if k == 2 else SPHERES
    s = double_integrator(k)
    lo, hi = point_mass_box(k)

    def h(x):
        obs = [jnp.sum((x[:k] - jnp.array(c)) ** 2) - 0.09 for c in centres]
        return jnp.concatenate([x - lo, hi - x, jnp.stack(obs)])

    safety = FunctionSet(h, 2 * k, bounds=(lo, hi))
    backup = saturate(lambda x: -1.0 * x[:k] - 2.0 * x[k:], s)
    bset, _ = lyapunov_backup_set(s, backup, safety, np.zeros(2 * k))
    filt = ImplicitFilter(s, safety, backup, bset, horizon, dt, **filter_kw)
    return s, filt, (safety, backup, bset, lo, hi)
