"""Planar Segway (two-wheeled inverted pendulum), paper Sec. VII-A and Fig. 13.

Model: /work/shared/models/segway.md (identified parameters of the research
Segway published with the authors' simulator). State x = [p, v, psi, psi_dot]
(position m, velocity m/s, pitch rad, pitch rate rad/s), input the motor
current u (A), |u| <= 20.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ..systems import ControlAffine

U_MAX = 20.0


@dataclass(frozen=True)
class Params:
    """Identified parameters (segway.md)."""

    mb: float = 44.798
    mw: float = 2.485
    Jw: float = 0.055936595310797
    a2: float = -0.02322718759275
    c2: float = 0.166845864363019
    B2: float = 3.836289730154863
    K: float = 1.261650363363571
    r: float = 0.195
    grav: float = 9.81
    mu_c: float = 0.0
    eps_v: float = 1e-3
    mu_v: float = 1.225479467549329


def params(**overrides) -> Params:
    """The identified parameters, optionally with some replaced (e.g. for model mismatch)."""
    return Params(**overrides)


def drift(x, P: Params = Params()):
    """f(x) of x' = f(x) + g(x) u (segway.md), in jax.numpy."""
    mb, mw, Jw, a2, c2, B2, r, grav = P.mb, P.mw, P.Jw, P.a2, P.c2, P.B2, P.r, P.grav
    v, psi, w = x[1], x[2], x[3]
    S = a2 ** 2 + c2 ** 2
    F = P.mu_c * jnp.tanh((v - r * w) / P.eps_v) + P.mu_v * (v - r * w)
    c, s = jnp.cos(psi), jnp.sin(psi)
    c2p, s2p = jnp.cos(2 * psi), jnp.sin(2 * psi)
    D = (4 * B2 * Jw + 4 * S * Jw * mb + 2 * B2 * mb * r ** 2 + S * mb ** 2 * r ** 2 + 4 * B2 * mw * r ** 2
         + 4 * S * mb * mw * r ** 2 + (a2 ** 2 - c2 ** 2) * mb ** 2 * r ** 2 * c2p
         + 2 * a2 * c2 * mb ** 2 * r ** 2 * s2p)
    f2 = (r / 2) * (-8 * B2 * F - 8 * S * F * mb
                    + mb * r * c * (-8 * c2 * F + 4 * a2 * B2 * w ** 2 + 4 * a2 * S * mb * w ** 2)
                    - 4 * a2 * c2 * grav * mb ** 2 * r * c2p
                    + 8 * a2 * F * mb * r * s
                    + 4 * c2 * (B2 + S * mb) * mb * w ** 2 * r * s
                    + 2 * (a2 ** 2 - c2 ** 2) * grav * mb ** 2 * r * s2p) / D
    f4 = (8 * F * Jw + 4 * F * mb * r ** 2 + 8 * F * mw * r ** 2
          + 2 * mb * (2 * c2 * F * r + a2 * grav * (2 * Jw + (mb + 2 * mw) * r ** 2)) * c
          - 2 * a2 * c2 * mb ** 2 * w ** 2 * r ** 2 * c2p
          + 4 * c2 * grav * Jw * mb * s - 4 * a2 * F * mb * r * s
          + 2 * c2 * grav * mb ** 2 * r ** 2 * s + 4 * c2 * grav * mb * mw * r ** 2 * s
          + (a2 ** 2 - c2 ** 2) * mb ** 2 * w ** 2 * r ** 2 * s2p) / D
    return jnp.stack([v, f2, w, f4])


def input_matrix(x, P: Params = Params()):
    """g(x), shape (4, 1) (segway.md)."""
    mb, mw, Jw, a2, c2, B2, r, K = P.mb, P.mw, P.Jw, P.a2, P.c2, P.B2, P.r, P.K
    psi = x[2]
    S = a2 ** 2 + c2 ** 2
    c, s = jnp.cos(psi), jnp.sin(psi)
    c2p, s2p = jnp.cos(2 * psi), jnp.sin(2 * psi)
    D = (4 * B2 * Jw + 4 * S * Jw * mb + 2 * B2 * mb * r ** 2 + S * mb ** 2 * r ** 2 + 4 * B2 * mw * r ** 2
         + 4 * S * mb * mw * r ** 2 + (a2 ** 2 - c2 ** 2) * mb ** 2 * r ** 2 * c2p
         + 2 * a2 * c2 * mb ** 2 * r ** 2 * s2p)
    D2 = (2 * B2 * Jw + 2 * S * Jw * mb + B2 * mb * r ** 2 + S * mb ** 2 * r ** 2 + 2 * B2 * mw * r ** 2
          + 2 * S * mb * mw * r ** 2 - c2 ** 2 * mb ** 2 * r ** 2 * c ** 2 - a2 ** 2 * mb ** 2 * r ** 2 * s ** 2
          + a2 * c2 * mb ** 2 * r ** 2 * s2p)
    g2 = 2 * K * r * (B2 + S * mb + c2 * mb * r * c - a2 * mb * r * s) / D2
    g4 = -4 * K * (2 * Jw + mb * r ** 2 + 2 * mw * r ** 2 + c2 * mb * r * c - a2 * mb * r * s) / D
    z = jnp.zeros_like(psi)
    return jnp.stack([z, g2, z, g4])[:, None]


def system(P: Params | None = None, u_max: float = U_MAX) -> ControlAffine:
    P = Params() if P is None else P
    return ControlAffine(f=lambda x: drift(x, P), g=lambda x: input_matrix(x, P),
                         u_min=[-u_max], u_max=[u_max], n=4, name="segway")
