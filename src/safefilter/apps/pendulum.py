"""Nonlinear inverted pendulum, paper Sec. III-C: theta'' = sin(theta) + u, |u| <= 1.5."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ..backup import LinearBackup, LyapunovReport, lyapunov_backup_set
from ..filters import ImplicitFilter
from ..sets import Box, Ellipsoid
from ..systems import ControlAffine

U_MAX = 1.5


def system(u_max: float = U_MAX) -> ControlAffine:
    """x = [theta, theta_dot], x' = [theta_dot, sin(theta)] + [0, 1] u, eq. (26)."""
    return ControlAffine(
        f=lambda x: jnp.array([x[1], jnp.sin(x[0])]),
        g=lambda x: jnp.array([[0.0], [1.0]]),
        u_min=[-u_max], u_max=[u_max], n=2, name="pendulum",
    )


def safety_set() -> Box:
    """The box |theta| <= pi, |theta_dot| <= pi (edge 2 pi, Fig. 3)."""
    return Box([-np.pi, -np.pi], [np.pi, np.pi])


@dataclass(frozen=True)
class Pendulum:
    """Everything the pendulum examples need, built consistently."""

    system: ControlAffine
    safety: Box
    backup: object
    backup_set: Ellipsoid
    report: LyapunovReport
    K: tuple

    def filter(self, horizon: float = 5.0, dt: float = 0.01, **kw) -> ImplicitFilter:
        return ImplicitFilter(self.system, self.safety, self.backup, self.backup_set, horizon, dt, **kw)


def make(K=(3.0, 3.0), u_max: float = U_MAX) -> Pendulum:
    """Backup u_b = sat(-K x) (27), backup set a Lyapunov level set of the linearised loop."""
    sys = system(u_max)
    safety = safety_set()
    backup = LinearBackup(np.asarray(K, dtype=np.float64)[None, :]).saturated(sys)
    bset, rep = lyapunov_backup_set(sys, backup, safety, np.zeros(2))
    return Pendulum(sys, safety, backup, bset, rep, tuple(float(k) for k in K))
