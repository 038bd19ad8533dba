"""Rigid-body dynamics of a serial chain of revolute joints, in JAX (float64, jit/vmap/scan/JVP-traceable).

The manipulator equations (50), M(q) q'' + b(q, q') = tau with b = C q' + G:

* ``rnea(chain, q, qd, qdd)``: inverse dynamics tau (recursive Newton-Euler, link frames);
* ``mass_matrix``: M(q), column j = RNEA(q, 0, e_j) without gravity (n small: vmapped);
* ``bias``: b(q, q') = RNEA(q, q', 0);
* ``forward_dynamics``: q'' = M^-1 (tau - b) (Cholesky);
* ``link_frames`` / ``points``: forward kinematics of the link frames and of points fixed on links;
  their Jacobians (eq. (56)'s J) by ``jax.jacfwd`` (``point_jacobians``).

Why a module of its own and not adam-robotics / jaxsim / MJX: measured in
benchmarks/rigid_body.py (BENCHMARKS.md): on this chain it is as accurate
(1e-12 against Pinocchio) and faster under jit; MJX was measured far slower on
CPU (DESIGN.md). Pinocchio is the test oracle (tests/test_robots.py).

A ``Chain`` is immutable NumPy data: for each joint i (base to tip) the fixed
transform (R0_i, p0_i) from the parent link's frame to the joint's frame at
q_i = 0, the unit axis a_i (joint frame), and the link's mass, centre of mass
c_i and inertia I_i about the centre of mass (link frame). Link i's frame is
the joint frame rotated by q_i about a_i. Gravity is a vector of the base frame.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._config import ensure_x64

Array = jax.Array


class Chain(NamedTuple):
    """A serial chain of n revolute joints (shapes below); build it with ``make_chain``.

    Attributes:
        R0: ``(n, 3, 3)`` rotation parent link -> joint frame at q = 0.
        p0: ``(n, 3)`` joint origin in the parent link's frame, metres.
        axis: ``(n, 3)`` unit joint axes in the joint frame.
        mass: ``(n,)`` link masses, kg.
        com: ``(n, 3)`` centres of mass in the link frames, metres.
        inertia: ``(n, 3, 3)`` inertias about the centres of mass, link frames, kg m^2.
        gravity: ``(3,)`` gravity acceleration in the base frame, m/s^2.
        names: Joint names.
    """

    R0: np.ndarray
    p0: np.ndarray
    axis: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    gravity: np.ndarray
    names: tuple

    @property
    def dof(self) -> int:
        """Number of joints n."""
        return int(self.mass.shape[0])


def make_chain(R0, p0, axis, mass, com, inertia, gravity=(0.0, 0.0, -9.81), names: Sequence[str] | None = None
               ) -> Chain:
    """A validated Chain (float64 copies).

    Args:
        R0 (array_like): ``(n, 3, 3)`` rotations, parent link -> joint frame at q = 0.
        p0 (array_like): ``(n, 3)`` joint origins in the parent frames.
        axis (array_like): ``(n, 3)`` joint axes (normalised here).
        mass (array_like): ``(n,)`` link masses, >= 0.
        com (array_like): ``(n, 3)`` centres of mass, link frames.
        inertia (array_like): ``(n, 3, 3)`` symmetric positive semi-definite inertias about the centres of mass.
        gravity (array_like): Gravity vector in the base frame; default (0, 0, -9.81).
        names (Sequence[str] | None): Joint names; default ``j1..jn``.

    Returns:
        The Chain.

    Raises:
        ValueError: Inconsistent shapes, a zero axis, a negative mass, a non-rotation R0 or a bad inertia.
    """
    ensure_x64()
    R0, p0, axis = (np.asarray(a, dtype=np.float64) for a in (R0, p0, axis))
    mass, com, inertia = (np.asarray(a, dtype=np.float64) for a in (mass, com, inertia))
    n = mass.shape[0] if mass.ndim == 1 else -1
    shapes = {"R0": (R0, (n, 3, 3)), "p0": (p0, (n, 3)), "axis": (axis, (n, 3)), "com": (com, (n, 3)),
              "inertia": (inertia, (n, 3, 3))}
    if n < 1:
        raise ValueError(f"mass must be a 1-D array of n >= 1 link masses, got shape {mass.shape}")
    for name, (a, shape) in shapes.items():
        if a.shape != shape:
            raise ValueError(f"{name} must have shape {shape} for {n} joints, got {a.shape}")
    if not all(np.all(np.isfinite(a)) for a in (R0, p0, axis, mass, com, inertia)):
        raise ValueError("chain data contain NaN or inf")
    norms = np.linalg.norm(axis, axis=1)
    if np.any(norms < 1e-12):
        raise ValueError(f"joint axis {int(np.argmin(norms))} is zero")
    if np.any(mass < 0):
        raise ValueError("link masses must be >= 0")
    if not np.allclose(np.einsum("nij,nkj->nik", R0, R0), np.eye(3), atol=1e-9):
        raise ValueError("R0 must hold rotation matrices")
    if not np.allclose(inertia, np.swapaxes(inertia, 1, 2), atol=1e-12) or \
            np.any(np.linalg.eigvalsh(inertia) < -1e-12):
        raise ValueError("inertias must be symmetric positive semi-definite")
    names = tuple(names) if names is not None else tuple(f"j{i + 1}" for i in range(n))
    if len(names) != n:
        raise ValueError(f"{len(names)} names for {n} joints")
    return Chain(R0, p0, axis / norms[:, None], mass, com, inertia, np.asarray(gravity, dtype=np.float64), names)


def _skew(a):
    return jnp.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _rot(axis, q):
    """Rotation by angle q about the unit axis (Rodrigues)."""
    K = _skew(axis)
    return jnp.eye(3) + jnp.sin(q) * K + (1.0 - jnp.cos(q)) * (K @ K)


def _link_data(chain: Chain):
    return tuple(jnp.asarray(a) for a in (chain.R0, chain.p0, chain.axis, chain.mass, chain.com, chain.inertia))


def rnea(chain: Chain, q: Array, qd: Array, qdd: Array, gravity: bool = True) -> Array:
    """Inverse dynamics tau = M(q) qdd + b(q, qd) (recursive Newton-Euler in the link frames).

    Both passes are ``lax.scan`` loops over the links: a graph the size of one link (an unrolled
    6-link RNEA under the filter's vmaps and JVPs compiled ~minutes on XLA CPU).

    Args:
        chain: The chain.
        q: Joint angles, shape ``(n,)``, rad.
        qd: Joint velocities, ``(n,)``, rad/s.
        qdd: Joint accelerations, ``(n,)``, rad/s^2.
        gravity: Include gravity (default True); False gives M qdd + C qd.

    Returns:
        Joint torques, shape ``(n,)``, N m.
    """
    R0, p0, axis, mass, com, inertia = _link_data(chain)
    dv0 = -jnp.asarray(chain.gravity) if gravity else jnp.zeros(3)  # base accelerating upwards = gravity

    def forward(carry, link):
        w, dw, dv = carry
        R0i, p, a, m, c, I, qi, qdi, qddi = link
        R = R0i @ _rot(a, qi)
        RT = R.T
        dv = RT @ (dv + jnp.cross(dw, p) + jnp.cross(w, jnp.cross(w, p)))
        w_p = RT @ w
        w = w_p + a * qdi
        dw = RT @ dw + a * qddi + jnp.cross(w_p, a * qdi)
        ac = dv + jnp.cross(dw, c) + jnp.cross(w, jnp.cross(w, c))
        F = m * ac
        return (w, dw, dv), (R, F, I @ dw + jnp.cross(w, I @ w))

    z = jnp.zeros(3, dtype=jnp.result_type(q, qd, qdd, float))
    _, (Rs, F, N) = jax.lax.scan(forward, (z, z, dv0 + z), (R0, p0, axis, mass, com, inertia, q, qd, qdd))

    def backward(carry, link):  # carry: the child's wrench (its frame) and its transform
        f_c, n_c, R_c, p_c = carry
        R, p, a, c, Fi, Ni = link
        fc = R_c @ f_c
        f = Fi + fc
        nm = Ni + jnp.cross(c, Fi) + R_c @ n_c + jnp.cross(p_c, fc)
        return (f, nm, R, p), jnp.dot(a, nm)

    _, tau = jax.lax.scan(backward, (z, z, jnp.eye(3), z), (Rs, p0, axis, com, F, N), reverse=True)
    return tau


def mass_matrix(chain: Chain, q: Array) -> Array:
    """M(q), shape ``(n, n)``: column j is RNEA(q, 0, e_j) without gravity.

    Args:
        chain: The chain.
        q: Joint angles, ``(n,)``.

    Returns:
        The symmetric positive definite joint-space inertia matrix.
    """
    n = chain.dof
    cols = jax.vmap(lambda e: rnea(chain, q, jnp.zeros(n), e, gravity=False))(jnp.eye(n))
    M = cols.T
    return 0.5 * (M + M.T)


def bias(chain: Chain, q: Array, qd: Array) -> Array:
    """b(q, qd) = C(q, qd) qd + G(q) = RNEA(q, qd, 0), shape ``(n,)``.

    Args:
        chain: The chain.
        q: Joint angles, ``(n,)``.
        qd: Joint velocities, ``(n,)``.

    Returns:
        The bias torques.
    """
    return rnea(chain, q, qd, jnp.zeros_like(q))


def forward_dynamics(chain: Chain, q: Array, qd: Array, tau: Array) -> Array:
    """q'' = M(q)^-1 (tau - b(q, qd)) by a Cholesky solve.

    Args:
        chain: The chain.
        q: Joint angles, ``(n,)``.
        qd: Joint velocities, ``(n,)``.
        tau: Joint torques, ``(n,)``.

    Returns:
        Joint accelerations, ``(n,)``.
    """
    M = mass_matrix(chain, q)
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(M), tau - bias(chain, q, qd))


def mass_matrix_inverse(chain: Chain, q: Array) -> Array:
    """M(q)^-1, ``(n, n)`` (g(x) of eq. (51)'s control-affine form).

    Args:
        chain: The chain.
        q: Joint angles, ``(n,)``.

    Returns:
        The inverse inertia matrix.
    """
    M = mass_matrix(chain, q)
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(M), jnp.eye(chain.dof))


def link_frames(chain: Chain, q: Array) -> tuple[Array, Array]:
    """World (base-frame) rotations ``(n, 3, 3)`` and origins ``(n, 3)`` of every link frame.

    Args:
        chain: The chain.
        q: Joint angles, ``(n,)``.

    Returns:
        ``(R, p)``: link i's frame maps a point r of the link to ``R[i] @ r + p[i]``.
    """
    R0, p0, axis = _link_data(chain)[:3]

    def step(carry, link):
        R, p = carry
        R0i, pi, a, qi = link
        p = p + R @ pi
        R = R @ (R0i @ _rot(a, qi))
        return (R, p), (R, p)

    z = jnp.zeros(3, dtype=jnp.result_type(q, float))
    _, (Rs, ps) = jax.lax.scan(step, (jnp.eye(3) + 0 * z[0], z), (R0, p0, axis, q))
    return Rs, ps


def points(chain: Chain, q: Array, link: np.ndarray, offset: np.ndarray) -> Array:
    """Base-frame positions of K points fixed on links: ``R[link_k] @ offset_k + p[link_k]``.

    Args:
        chain: The chain.
        q: Joint angles, ``(n,)``.
        link: ``(K,)`` integer link indices (0..n-1).
        offset: ``(K, 3)`` positions in the links' frames, metres.

    Returns:
        The points, shape ``(K, 3)``.
    """
    R, p = link_frames(chain, q)
    link = np.asarray(link)
    return jnp.einsum("kij,kj->ki", R[link], jnp.asarray(offset)) + p[link]


def point_jacobians(chain: Chain, q: Array, link: np.ndarray, offset: np.ndarray) -> Array:
    """d points / dq, shape ``(K, 3, n)`` (the kinematic Jacobians J of eq. (56)), by forward-mode autodiff.

    Args:
        chain: The chain.
        q: Joint angles, ``(n,)``.
        link: ``(K,)`` link indices.
        offset: ``(K, 3)`` positions in the links' frames.

    Returns:
        The Jacobians.
    """
    return jax.jacfwd(lambda qq: points(chain, qq, link, offset))(q)
