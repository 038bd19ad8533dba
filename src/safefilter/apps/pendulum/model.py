"""Nonlinear inverted pendulum, paper Sec. III-C: theta'' = sin(theta) + u, |u| <= 1.5.

The model is written once, as :func:`rhs` with the gravity term and the input
gain as parameters and ``sin`` from the array library in use. The JAX system
(filters), the mismatched campaign plant and the CasADi model of the backup
OCP (Sec. V) are all that one formula.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax.numpy as jnp
import numpy as np

from ...backup import LinearBackup, LyapunovReport, lyapunov_backup_set
from ...filters import ImplicitFilter
from ...sets import Box, Ellipsoid
from ...systems import ControlAffine

U_MAX = 1.5


def rhs(x, u, sin: Callable = jnp.sin, gravity=1.0, input_gain=1.0) -> tuple:
    """x' for x = [theta, theta_dot]: (theta_dot, gravity sin(theta) + input_gain u), eq. (26) at 1, 1."""
    return x[1], gravity * sin(x[0]) + input_gain * u[0]


def plant(x, u, theta):
    """The campaign plant: ``rhs`` with (gravity, input_gain) = theta (ones: the filter's model)."""
    return jnp.array(rhs(x, u, jnp.sin, theta[0], theta[1]))


def casadi_rhs(ca, x, u):
    """``rhs`` as a CasADi expression (the backup OCP's model, safefilter.optimal.register_model)."""
    return ca.vertcat(*rhs(x, u, ca.sin))


def system(u_max: float = U_MAX) -> ControlAffine:
    """x = [theta, theta_dot], x' = f(x) + g u from ``rhs``: f = rhs(x, 0), g = d rhs / du, eq. (26)."""
    zero, x0 = np.zeros(1), np.zeros(2)
    G = (np.array(rhs(x0, np.ones(1), np.sin)) - np.array(rhs(x0, zero, np.sin)))[:, None]  # rhs is affine in u
    return ControlAffine(
        f=lambda x: jnp.array(rhs(x, zero)),
        g=lambda x: jnp.asarray(G),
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


