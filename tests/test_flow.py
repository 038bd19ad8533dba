"""Rollouts and sensitivities, eqs. (19)-(20)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from safefilter.apps import pendulum
from safefilter.flow import integrate, order, rollout, rollout_observe, sensitivity


@pytest.fixture(scope="module")
def f_cl():
    p = pendulum.make()
    return p.system.closed_loop(p.backup)


@pytest.mark.parametrize("x0", [[0.5, 0.2], [-2.0, 1.0], [2.8, -2.5]])
def test_sensitivity_equals_finite_differences_of_the_flow(f_cl, x0):
    x0 = jnp.asarray(x0)
    dt, steps, h = 0.01, 300, 1e-6
    Q = np.asarray(sensitivity(f_cl, x0, dt, steps).Vs)  # (steps+1, 2, 2)
    fd = np.stack(
        [(np.asarray(integrate(f_cl, x0 + h * e, dt, steps)) - np.asarray(integrate(f_cl, x0 - h * e, dt, steps))) / (2 * h)
         for e in jnp.eye(2)], axis=-1)
    assert np.max(np.abs(Q - fd)) < 1e-6 * max(1.0, np.max(np.abs(Q)))
    assert np.allclose(Q[0], np.eye(2))


def _reference_Q(f_cl, x0, T):
    F = lambda t, z: np.concatenate([np.asarray(f_cl(jnp.asarray(z[:2]))),  # noqa: E731
                                     (np.asarray(jax.jacfwd(f_cl)(jnp.asarray(z[:2]))) @ z[2:].reshape(2, 2)).ravel()])
    sol = solve_ivp(F, (0, T), np.concatenate([x0, np.eye(2).ravel()]), rtol=1e-12, atol=1e-13, method="DOP853")
    return sol.y[:2, -1], sol.y[2:, -1].reshape(2, 2)


@pytest.mark.parametrize("method", ["euler", "heun", "rk4"])
def test_sensitivity_converges_at_the_integrator_order(f_cl, method):
    x0, T = np.array([1.0, -0.5]), 2.0
    _, Q_ref = _reference_Q(f_cl, x0, T)
    dts = [0.1, 0.05, 0.025] if method != "euler" else [0.01, 0.005, 0.0025]
    errs = [np.max(np.abs(np.asarray(sensitivity(f_cl, jnp.asarray(x0), dt, int(round(T / dt)), method).Vs[-1]) - Q_ref))
            for dt in dts]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(rates - order(method)) < 0.35), (errs, rates)


def test_directional_sensitivities_equal_Q_times_directions(f_cl):
    x0 = jnp.array([0.7, 0.3])
    D = jnp.array([[1.0, 0.2], [-0.4, 2.0]])
    full = sensitivity(f_cl, x0, 0.01, 150)
    dirs = rollout(f_cl, x0, D, 0.01, 150)
    assert np.allclose(dirs.xs, full.xs, atol=1e-14)
    assert np.allclose(dirs.Vs, np.einsum("kij,jd->kid", full.Vs, D), atol=1e-12)


@pytest.mark.parametrize("stride", [1, 5])
def test_rollout_observe_matches_rollout_at_the_constraint_times(f_cl, stride):
    x0, D = jnp.array([-1.0, 0.5]), jnp.eye(2)
    ref = rollout(f_cl, x0, D, 0.01, 100)
    obs, (xT, VT) = rollout_observe(f_cl, x0, D, 0.01, 100, lambda x, V, dx: (x, V), stride)
    assert np.allclose(obs[0], ref.xs[::stride], atol=1e-14)
    assert np.allclose(obs[1], ref.Vs[::stride], atol=1e-13)
    assert np.allclose(xT, ref.xs[-1]) and np.allclose(VT, ref.Vs[-1])
