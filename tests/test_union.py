"""sets.Union: exact membership, active-piece gradients, the reduced-path hooks agree, soundness of the rows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safefilter.sets import Box, Ellipsoid, FunctionSet, Union


def _sets():
    A = Box([-1.0, -1.0], [0.0, 1.0])  # 4 components
    B = FunctionSet(lambda x: jnp.stack([x[0] - 0.5, 2.0 - x[0] ** 2 - x[1] ** 2]), 2)  # 2 components
    return A, B, Union(A, B)


def test_membership_is_the_union():
    A, B, U = _sets()
    X = np.random.default_rng(0).uniform(-2, 2, (2000, 2))
    for x in X:
        assert bool(U.contains(x)) == (bool(A.contains(x)) or bool(B.contains(x)))
    assert U.num_constraints == 8
    lo, hi = (A | B).bounds()
    assert np.all(lo == -np.inf) and np.all(hi == np.inf)  # B unbounded


def test_hooks_agree_and_use_the_active_piece():
    A, B, U = _sets()
    rng = np.random.default_rng(1)
    X, W = rng.uniform(-2, 2, (50, 2)), rng.standard_normal((50, 2))
    h, dh = U.rates(jnp.asarray(X), jnp.asarray(W))
    np.testing.assert_allclose(U.h_batch(jnp.asarray(X)), h)
    for b, (x, w) in enumerate(zip(X, W)):
        J = np.asarray(U.jacobian(x))
        np.testing.assert_allclose(J @ w, dh[:, b], atol=1e-12)
        hc, Jc = U.components(jnp.asarray(x), jnp.arange(8))
        np.testing.assert_allclose(hc, U.h(x))
        np.testing.assert_allclose(Jc, J)
        ha, hb = np.asarray(A.h(x)), np.asarray(B.h(x))
        Ja, Jb = np.asarray(A.jacobian(x)), np.asarray(B.jacobian(x))
        for j in range(4):
            for k in range(2):
                want = Ja[j] if ha[j] >= hb[k] else Jb[k]
                np.testing.assert_allclose(J[2 * j + k], want)


def test_active_piece_lower_bounds_the_one_sided_derivative():
    """Soundness: d+/ds max(h_a, h_b)(x + s v) at s = 0 >= grad(active piece) . v, also at ties."""
    a = Ellipsoid(np.eye(2), 1.0)
    b = FunctionSet(lambda x: x[0] + x[1], 2)
    U = Union(a, b)
    rng = np.random.default_rng(2)
    for _ in range(200):
        x = rng.uniform(-1.5, 1.5, 2)
        if rng.random() < 0.3:  # on the tie h_a = h_b: x = (t, t) with 1 - 2 t^2 = 2 t
            x = np.full(2, (np.sqrt(12.0) - 2.0) / 4.0)
        v = rng.standard_normal(2)
        eps = 1e-7
        right = (float(U.h(x + eps * v)[0]) - float(U.h(x)[0])) / eps
        assert np.asarray(U.jacobian(x))[0] @ v <= right + 1e-5


def test_dimension_mismatch():
    with pytest.raises(ValueError, match="dimensions"):
        Union(Box([0.0], [1.0]), Box([0.0, 0.0], [1.0, 1.0]))


def test_parametric_union_binds():
    A = Box([-1.0], [0.0])
    B = FunctionSet(lambda x, p: x - p["c"], 1)
    U = Union(A, B)
    assert U.parametric
    Ub = U.bind({"c": jnp.asarray([2.0])})
    assert not Ub.parametric
    assert bool(Ub.contains(jnp.asarray([3.0]))) and not bool(Ub.contains(jnp.asarray([1.0])))
    assert float(jax.jit(lambda p: Union(A, B).bind(p).h(jnp.asarray([3.0]))[0])({"c": jnp.asarray([2.0])})) == 4.0
