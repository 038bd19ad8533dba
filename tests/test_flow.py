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


@pytest.mark.parametrize("interpolate", [1, 5])
def test_rollout_observe_keeps_one_part_and_folds_the_other_in_one_loop(f_cl, interpolate):
    """keep=True: observe returns (kept, folded); kept is stacked as without reduce, folded reduced."""
    x0, D = jnp.array([-1.0, 0.5]), jnp.eye(2)
    stored, _ = rollout_observe(f_cl, x0, D, 0.01, 100, lambda x, V, dx: (x, V), interpolate=interpolate)
    fold = lambda acc, h: h if acc is None else jnp.minimum(acc, h)  # noqa: E731
    (kept, acc), (xT, _) = rollout_observe(f_cl, x0, D, 0.01, 100, lambda x, V, dx: (V, x), reduce=fold,
                                           interpolate=interpolate, keep=True)
    assert np.array_equal(kept, stored[1])
    assert np.array_equal(np.min(acc, axis=0), np.min(stored[0], axis=0))
    assert np.array_equal(xT, stored[0][-1])


def test_dense_output_is_exact_at_the_steps_and_fourth_order_between(f_cl):
    """interpolate=c: RK4 steps of c dt, cubic Hermite in between (flow.dense_step)."""
    x0, D, dt, N = jnp.array([2.0, -1.0]), jnp.eye(2), 0.01, 100
    fine = rollout(f_cl, x0, D, dt / 10, 10 * N)
    obs = lambda x, V, dx: (x, V, dx)  # noqa: E731
    errs = {}
    for c in (5, 10):
        (xs, Vs, dxs), (xT, VT) = rollout_observe(f_cl, x0, D, dt, N, obs, interpolate=c)
        assert xs.shape == (N + 1, 2) and Vs.shape == (N + 1, 2, 2)
        coarse = rollout(f_cl, x0, D, c * dt, N // c)
        assert np.allclose(xs[::c], coarse.xs, atol=1e-14) and np.allclose(Vs[::c], coarse.Vs, atol=1e-13)
        assert np.allclose(dxs[::c], jax.vmap(f_cl)(coarse.xs), atol=1e-13)  # dx = f_cl(x) at the steps
        assert np.allclose(xT, coarse.xs[-1]) and np.allclose(VT, coarse.Vs[-1])
        errs[c] = float(np.max(np.abs(xs - fine.xs[::10])))
        assert np.max(np.abs(Vs - fine.Vs[::10])) < 1e3 * errs[c] + 1e-9
        assert np.max(np.abs(dxs - jax.vmap(f_cl)(xs))) < 0.05  # slope of the interpolant ~ f_cl
    assert errs[10] < 1e-4
    assert errs[10] / errs[5] > 8  # halving the step: ~16x (order 4)


def test_dense_output_reduce_equals_stacked_then_reduced(f_cl):
    x0, D = jnp.array([-1.0, 0.5]), jnp.eye(2)
    obs = lambda x, V, dx: x  # noqa: E731
    xs, _ = rollout_observe(f_cl, x0, D, 0.01, 100, obs, interpolate=5)
    mn, _ = rollout_observe(f_cl, x0, D, 0.01, 100, obs, interpolate=5,
                            reduce=lambda a, o: o if a is None else jnp.minimum(a, o))
    assert np.allclose(jnp.min(mn.reshape(-1, 2), axis=0), jnp.min(xs, axis=0), atol=0)


@pytest.mark.parametrize("bad", [0, 3, 2.0, True])
def test_interpolate_must_divide_the_steps(bad):
    from safefilter.flow import check_interpolate

    with pytest.raises(ValueError, match="interpolate"):
        check_interpolate(bad, 100)
    with pytest.raises(ValueError, match="not both"):
        check_interpolate(5, 100, stride=2)
