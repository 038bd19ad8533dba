"""Forward kinematics and RNEA over many states at once, written component by component (structure of arrays).

Why: the manipulator filter needs every human-distance and backup-torque row of (21) at all constraint times
along the m = 6 sensitivity directions (``Set.rates``). ``safefilter.robots`` evaluates one state with 3-vectors and
3 x 3 matrices inside a ``lax.scan`` over the links; vmapped over 151 states and 6 JVP directions that is
hundreds of small XLA CPU kernels on arrays whose minor axis has length 3 (measured 1.3 ms per set,
BENCHMARKS.md). Here every scalar of the recursion (each entry of a rotation, each coordinate of a
velocity) is one array over all states, the six links are unrolled and the chain's constants (R0, joint
axes, offsets, masses, inertias) are folded in where they are 0 or 1, so the whole pass is elementwise and
XLA fuses it into a few loops over the states; JVPs of it stay elementwise too. The same equations as
``safefilter.robots.chain`` (RNEA in the link frames, link i's frame = joint frame rotated by q_i about
a_i); tests/test_manipulator.py checks it against that module (itself checked against Pinocchio).

A "vector" is a tuple of 3 and a "matrix" a tuple of 3 tuples of 3 entries, each entry a Python float
(a constant of the chain, folded) or an array with the states' shape.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ...robots import Chain


def _c(v):
    """A float for an exact 0 / 1 / other constant, kept symbolic so that products and sums with it fold."""
    return float(v)


def _add(a, b):
    if isinstance(a, float) and a == 0.0:
        return b
    if isinstance(b, float) and b == 0.0:
        return a
    return a + b


def _mul(a, b):
    for x, y in ((a, b), (b, a)):
        if isinstance(x, float):
            if x == 0.0:
                return 0.0
            if x == 1.0:
                return y
    return a * b


def _sum(terms):
    out = 0.0
    for t in terms:
        out = _add(out, t)
    return out


def _array(e, shape):
    """A folded constant as a full array of the states' shape (outputs are arrays)."""
    return jnp.full(shape, e) if isinstance(e, float) else e


def _vec(v) -> tuple:
    return tuple(_c(e) for e in np.asarray(v, dtype=np.float64))


def _mat(M) -> tuple:
    return tuple(tuple(_c(e) for e in row) for row in np.asarray(M, dtype=np.float64))


def _vadd(a, b):
    return tuple(_add(x, y) for x, y in zip(a, b))


def _vscale(s, v):
    return tuple(_mul(s, e) for e in v)


def _cross(a, b):
    return (_add(_mul(a[1], b[2]), _mul(-1.0, _mul(a[2], b[1]))),
            _add(_mul(a[2], b[0]), _mul(-1.0, _mul(a[0], b[2]))),
            _add(_mul(a[0], b[1]), _mul(-1.0, _mul(a[1], b[0]))))


def _matvec(M, v):
    return tuple(_sum(_mul(M[i][j], v[j]) for j in range(3)) for i in range(3))


def _matTvec(M, v):
    return tuple(_sum(_mul(M[j][i], v[j]) for j in range(3)) for i in range(3))


def _matmul(A, B):
    return tuple(tuple(_sum(_mul(A[i][k], B[k][j]) for k in range(3)) for j in range(3)) for i in range(3))


def _joint_rotation(R0: np.ndarray, axis: np.ndarray, s, c):
    """R0 rot(a, q) = R0 + sin q (R0 K) + (1 - cos q) (R0 K^2) entrywise, the constant matrices folded."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    A, B, C = R0, R0 @ K, R0 @ K @ K
    omc = 1.0 - c
    clean = lambda v: 0.0 if abs(v) < 1e-15 else float(v)  # noqa: E731 (exact zeros of the products)
    return tuple(tuple(_sum((clean(A[i, j]), _mul(clean(B[i, j]), s), _mul(clean(C[i, j]), omc)))
                       for j in range(3)) for i in range(3))


def columns(X: jax.Array) -> jax.Array:
    """States X (B, n) as (n, B): the unrolled passes read its rows."""
    return jnp.transpose(X)


def link_frames(chain: Chain, q: Sequence) -> tuple[list, list]:
    """World rotations and origins of every link frame: lists of n matrices and n vectors (entries over states).

    Args:
        chain: The chain.
        q: n arrays of joint angles (one per joint, any common shape: the states).

    Returns:
        ``(Rs, ps)`` as in ``safefilter.robots.link_frames``, component-wise.
    """
    R = _mat(np.eye(3))
    p = (0.0, 0.0, 0.0)
    Rs, ps = [], []
    for i in range(chain.dof):
        p = _vadd(p, _matvec(R, _vec(chain.p0[i])))
        R = _matmul(R, _joint_rotation(chain.R0[i], chain.axis[i], jnp.sin(q[i]), jnp.cos(q[i])))
        Rs.append(R)
        ps.append(p)
    return Rs, ps


def points(chain: Chain, q: Sequence, link: np.ndarray, offset: np.ndarray) -> list:
    """Base-frame positions of points fixed on links (``safefilter.robots.points``): a list of K vectors.

    Args:
        chain: The chain.
        q: n arrays of joint angles.
        link: ``(K,)`` link indices.
        offset: ``(K, 3)`` positions in the links' frames, m.

    Returns:
        K tuples (x, y, z) of arrays over the states.
    """
    Rs, ps = link_frames(chain, q)
    shape = jnp.shape(q[0])
    return [tuple(_array(e, shape) for e in _vadd(_matvec(Rs[int(l)], _vec(o)), ps[int(l)]))
            for l, o in zip(np.asarray(link), np.asarray(offset))]


def rnea(chain: Chain, q: Sequence, qd: Sequence, qdd: Sequence) -> list:
    """Inverse dynamics tau = M(q) qdd + b(q, qd) with gravity (``safefilter.robots.rnea``), component-wise.

    Args:
        chain: The chain.
        q: n arrays of joint angles.
        qd: n arrays of joint velocities.
        qdd: n arrays of joint accelerations.

    Returns:
        n arrays of joint torques, N m.
    """
    n = chain.dof
    w, dw, dv = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), _vec(-np.asarray(chain.gravity))
    Rs, F, N = [], [], []
    for i in range(n):
        a, p, com = _vec(chain.axis[i]), _vec(chain.p0[i]), _vec(chain.com[i])
        R = _joint_rotation(chain.R0[i], chain.axis[i], jnp.sin(q[i]), jnp.cos(q[i]))
        dv = _matTvec(R, _vadd(_vadd(dv, _cross(dw, p)), _cross(w, _cross(w, p))))
        w_p = _matTvec(R, w)
        aqd = _vscale(qd[i], a)
        w = _vadd(w_p, aqd)
        dw = _vadd(_vadd(_matTvec(R, dw), _vscale(qdd[i], a)), _cross(w_p, aqd))
        ac = _vadd(_vadd(dv, _cross(dw, com)), _cross(w, _cross(w, com)))
        I = _mat(chain.inertia[i])
        Fi, Ni = _vscale(_c(chain.mass[i]), ac), _vadd(_matvec(I, dw), _cross(w, _matvec(I, w)))
        Rs.append(R)
        F.append(Fi)
        N.append(Ni)
    tau = [0.0] * n
    f_c = n_c = (0.0, 0.0, 0.0)
    for i in reversed(range(n)):
        if i == n - 1:
            fc, rn, pxf = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            fc = _matvec(Rs[i + 1], f_c)
            rn = _matvec(Rs[i + 1], n_c)
            pxf = _cross(_vec(chain.p0[i + 1]), fc)
        f = _vadd(F[i], fc)
        nm = _vadd(_vadd(_vadd(N[i], _cross(_vec(chain.com[i]), F[i])), rn), pxf)
        tau[i] = _sum(_mul(e, x) for e, x in zip(_vec(chain.axis[i]), nm))
        f_c, n_c = f, nm
    return [_array(t, jnp.shape(q[0])) for t in tau]
