"""Finite-time safety (Sec. IV) on the pendulum of Sec. IV-D."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.analysis import safe_backward_reachable_set
from safefilter.apps import pendulum
from safefilter.filters.finite_time import time_to_safety

T, DT = 11.0, 0.01


@pytest.fixture(scope="module")
def ft():
    return pendulum.make_finite_time()


@pytest.fixture(scope="module")
def filt(ft):
    return ft.filter(T, DT)


def _tb(ft, x, directions=None):
    f_cl = ft.system.closed_loop(ft.backup)
    D = jnp.eye(2) if directions is None else directions
    return time_to_safety(f_cl, ft.backup_set.h, jnp.asarray(x), D, DT, int(T / DT))


def test_event_time_is_refined_below_the_step(ft):
    """T_b(phi_s(x)) = T_b(x) - s: the refined crossing does not snap to the grid."""
    f_cl = ft.system.closed_loop(ft.backup)
    x = jnp.array([-0.7, -0.2])
    T0 = float(_tb(ft, x)[3])
    xs = sf.flow.integrate(f_cl, x, DT, 137)
    T1 = float(_tb(ft, xs[-1])[3])
    assert abs((T0 - T1) - 1.37) < 1e-8
    assert abs(T0 / DT - round(T0 / DT)) > 1e-3  # not on the grid


@pytest.mark.parametrize("x", [[-0.7, -0.2], [0.3, 0.5], [1.0, -0.3]])
def test_time_to_safety_gradient_matches_finite_differences(ft, x):
    """(31): grad T_b = -grad h_b(x_bar) Q(T_b) / (grad h_b . f_cl(x_bar))."""
    _, _, _, Tb, reached, x_bar, Q_bar, _ = _tb(ft, x)
    assert bool(reached)
    f_cl = ft.system.closed_loop(ft.backup)
    ghb = jax.grad(lambda z: ft.backup_set.h(z)[0])(x_bar)
    grad = -(ghb @ Q_bar) / (ghb @ f_cl(x_bar))
    h = 1e-6
    fd = np.array([(float(_tb(ft, jnp.asarray(x) + h * e)[3]) - float(_tb(ft, jnp.asarray(x) - h * e)[3])) / (2 * h)
                   for e in np.eye(2)])
    assert np.allclose(grad, fd, atol=1e-5 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("x", [[-0.7, -0.2], [0.3, 0.5]])
def test_identities_36_and_37_along_the_backup_flow(ft, filt, x):
    """grad T_b . f_cl(x0) = -1 (36) and grad cos~ . f_cl(x0) = 0 (37), from the filter's own rows."""
    x = jnp.asarray(x)
    asm, (Tb, cos, in_bs, reached, _) = filt._assemble(x, jnp.zeros(1))
    assert bool(reached) and not bool(in_bs)
    ub = float(ft.backup(x)[0])
    a_t, l_t = float(asm.A[-2, 0]), float(asm.l[-2])
    a_c, l_c = float(asm.A[-1, 0]), float(asm.l[-1])
    dT = (l_t + 1.0 * (T - float(Tb))) - a_t * ub  # tb0 + tbg u_b (beta = identity)
    dcos = (-l_c - 1.0 * (float(cos) - filt.eps_b)) + a_c * ub
    assert dT == pytest.approx(-1.0, abs=1e-6)
    assert abs(dcos) < 1e-6


def test_sbi_is_nearly_empty_but_the_reachable_set_is_not(ft):
    """The point of Sec. IV: S_b is not invariant under u_b, so the SBI of Sec. III collapses."""
    _, _, G = sf.grid_2d(ft.domain[0], ft.domain[1], 60)
    sbi = sf.safe_backward_image(ft.system, ft.safety, ft.backup, ft.backup_set, T, DT, G)
    sbrs = safe_backward_reachable_set(ft.system, ft.safety, ft.backup, ft.backup_set, T, DT, G)
    assert np.mean(np.asarray(sbi.inside)) < 0.02
    assert np.mean(np.asarray(sbrs.inside)) > 0.5


def test_not_reached_falls_back_to_the_backup_law(ft, filt):
    x = np.array([-1.5, -1.0])  # heading over the edge too fast to be saved
    u, info = filt(x, np.array([0.0]))
    assert info.status == sf.FilterStatus.FALLBACK_NOT_REACHED and np.isinf(info.extra.time_to_safety)
    assert u[0] == pytest.approx(float(ft.backup(jnp.asarray(x))[0]))


def test_in_the_backup_set_u_des_passes_subject_to_safety(filt):
    x = np.array([np.pi / 2, 0.0])
    u, info = filt(x, np.array([-0.5]))
    assert bool(info.extra.in_backup_set) and info.extra.time_to_safety == 0
    assert info.status == sf.FilterStatus.OK and u[0] == pytest.approx(-0.5)
    u, info = filt(np.array([np.pi / 2, 1.0]), np.array([1.5]))  # would leave |theta_dot| <= pi/3
    assert u[0] < 1.5 - 1e-3


def test_theorem2_safe_until_the_backup_set_is_reached(ft, filt):
    """From the reachable set, every closed loop stays safe until it enters S_b (or forever)."""
    _, _, G = sf.grid_2d(ft.domain[0] + 0.05, np.array([np.pi / 2 - 0.1, np.pi / 3 - 0.05]), 6)
    G = G.reshape(-1, 2)
    v = safe_backward_reachable_set(ft.system, ft.safety, ft.backup, ft.backup_set, T, DT, G)
    X0 = G[np.asarray(v.inside)][::2]
    assert len(X0) >= 8
    steps = 600
    rng = np.random.default_rng(0)
    bang = np.repeat(rng.choice([-1.5, 1.5], size=(len(X0), steps // 50, 1)), 50, axis=1)
    U = np.concatenate([np.zeros((len(X0), steps, 1)), np.full((len(X0), steps, 1), -1.5), bang])
    r = sf.simulate_batch(ft.system, filt, np.concatenate([X0] * 3), U, DT)
    hb = (0.05**2 - (r.x[:, :, 0] - np.pi / 2) ** 2) >= 0
    entered = np.where(hb.any(axis=1), hb.argmax(axis=1), r.x.shape[1])
    worst = np.inf
    for i in range(r.x.shape[0]):
        xs = r.x[i, :entered[i] + 1]
        worst = min(worst, np.min(xs[:, 0] + np.pi / 2), np.min(np.pi / 3 - np.abs(xs[:, 1])))
    assert worst >= -1e-6, f"left the safety set before reaching S_b by {-worst:.2e}"
    assert (entered < r.x.shape[1]).sum() > 0  # some runs do reach the hard stop
    assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.5)
