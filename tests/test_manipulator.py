"""The manipulator app (Sec. VII-B): exact backup closed loop, torque rows, human update argument, backup set,
and the filter on the IRB 6640 (one build, small)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safefilter.apps.manipulator.model import irb6640, ur10
from safefilter.apps.manipulator.safety import N_Q, Human, ManipulatorFilter


@pytest.fixture(scope="module")
def mf():
    return ManipulatorFilter(irb6640())


def _states(mf, count, seed=0):
    lo, hi = mf.domain()
    return lo + (hi - lo) * np.random.default_rng(seed).random((count, lo.size))


@pytest.mark.parametrize("arm", [irb6640, ur10])
def test_exact_closed_loop_equals_f_plus_g_ub_where_torques_are_feasible(arm):
    mf = ManipulatorFilter(arm())
    X = jnp.asarray(_states(mf, 400))
    rows = jax.vmap(mf.torque_set().h)(X)
    ok = np.all(np.asarray(rows) >= 0, axis=1)
    assert ok.sum() > 50  # the test means something
    full = jax.vmap(mf.system.closed_loop(mf.backup))(X[ok])
    exact = jax.vmap(mf.closed_loop)(X[ok])
    np.testing.assert_allclose(full, exact, atol=1e-9, rtol=0)
    U = jax.vmap(mf.backup)(X[ok])
    assert np.all(np.abs(U) <= mf.arm.tau_max)  # feasible rows <=> u_b in U


def test_human_update_only_grows_the_safety_set(mf):
    """The paper's update argument: a new measurement c1 within v_max (t1 - t0) of c0 restarts the clock and
    the new complement contains the old one (h_new(q, s) >= h_old(q, s + t1 - t0) for every q, s >= 0)."""
    rng = np.random.default_rng(4)
    hs = mf.human_set()
    for shape in ("capsule", "ellipsoid"):
        m = ManipulatorFilter(mf.arm, Human(shape=shape))
        hs = m.human_set()
        for _ in range(200):
            x = _states(m, 1, int(rng.integers(1 << 30)))[0]
            c0 = rng.uniform(-4, 4, 2)
            dt = rng.uniform(0, 1)
            ang = rng.uniform(0, 2 * np.pi)
            c1 = c0 + rng.uniform(0, 1) * m.human.v_max * dt * np.array([np.cos(ang), np.sin(ang)])
            s = rng.uniform(0, 1.5)
            x_old, x_new = x.copy(), x.copy()
            x_old[-1], x_new[-1] = s + dt, s
            h_old = np.asarray(hs.bind({"human": c0}).h(x_old))
            h_new = np.asarray(hs.bind({"human": c1}).h(x_new))
            if shape == "capsule":
                assert np.all(h_new >= h_old - 1e-9)
            else:  # the ellipsoid's vertical axis does not grow: membership only
                assert not np.any((h_old >= 0) & (h_new < -1e-9) & (np.abs(x[2]) > 10))


def test_backup_set_invariant_and_inside_the_safety_set(mf):
    S_b = mf.backup_set()
    lo, hi = S_b.bounds()
    X = lo + (hi - lo) * np.random.default_rng(5).random((3000, lo.size))
    X = X[np.asarray(jax.vmap(S_b.contains)(jnp.asarray(X)))]
    assert len(X) > 50
    f = jax.jit(jax.vmap(mf.closed_loop))
    safe = mf.safety_set().bind({"human": jnp.asarray([0.0, 0.0])})  # human at the base: only the union helps
    Y = jnp.asarray(X)
    for _ in range(150):  # 1.5 s of RK4 at 0.01
        k1 = f(Y); k2 = f(Y + 0.005 * k1); k3 = f(Y + 0.005 * k2); k4 = f(Y + 0.01 * k3)  # noqa: E702
        Y = Y + 0.01 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert np.all(np.asarray(jax.vmap(S_b.h)(Y)) >= -1e-9)
        assert np.all(np.asarray(jax.vmap(safe.h)(Y)) >= -1e-9)


def test_filter_keeps_the_arm_away_and_verifies_every_row(mf):
    filt = mf.make(horizon=0.5, dt=0.01, epsilon=0.01, check_backup_set=False)  # S_b: the test above
    x = np.concatenate([mf.arm.home, np.zeros(N_Q), [0.0]])
    x[1], x[2] = 0.6, -0.9  # leaning forward, out of the backup box
    u_des = np.clip(np.asarray(jax.jit(lambda x: mf.backup(x))(x)), -mf.arm.tau_max, mf.arm.tau_max)
    u_far, info = filt(x, u_des * 0 + 100.0, params={"human": np.array([8.0, 8.0])})
    assert int(info.status) == 0 and np.allclose(u_far, 100.0)  # nothing near: passed through
    # human just in front, u_des pushes the arm further forward: the filter must act
    push = np.array([0.0, 4000.0, 2000.0, 0.0, 0.0, 0.0])
    u, info = filt(x, push, params={"human": np.array([2.6, 0.0])})
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= mf.arm.tau_max + 1e-9)
    assert int(info.status) in (0, 2, 3) and bool(info.extra.converged)
    assert not np.allclose(u, push)
    with pytest.raises(ValueError):
        filt(x, push, params={"human": np.array([np.nan, 0.0])})
