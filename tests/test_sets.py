"""Set Jacobians: the constant of an affine set equals autodiff; general sets use autodiff."""

import jax
import jax.numpy as jnp
import numpy as np

import safefilter as sf


def test_affine_jacobian_equals_autodiff():
    box = sf.Box([-1.0, -np.inf, -2.0], [1.0, 3.0, np.inf])
    inter = box & sf.Box([-5.0, -5.0, -5.0], [5.0, 5.0, 5.0])
    x = jnp.array([0.3, -0.7, 1.1])
    for s in (box, inter):
        assert s.affine() is not None
        assert np.allclose(s.jacobian(x), jax.jacfwd(s.h)(x))
        C, d = s.affine()
        assert np.allclose(s.h(x), C @ np.asarray(x) + d)


def test_nonaffine_jacobian_is_autodiff():
    e = sf.Ellipsoid(np.array([[2.0, 0.3], [0.3, 1.0]]), 0.5, center=[0.1, -0.2])
    mixed = sf.Box([-1.0, -1.0], [1.0, 1.0]) & e
    x = jnp.array([0.2, 0.4])
    assert e.affine() is None and mixed.affine() is None
    assert np.allclose(e.jacobian(x), -2.0 * (np.asarray(x) - e.center) @ e.P)
    assert np.allclose(mixed.jacobian(x), jax.jacfwd(mixed.h)(x))
