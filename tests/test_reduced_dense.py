"""The reduced-row path with parts of few components (filters/reduced.py, DENSE_COMPONENTS).

Such parts get every row of (21) once, from m + 1 directional derivatives per state; the checks and
the growth rows are then products and gathers. These tests compare the answers with DAQP on every
row (the full QP), with the one-direction evaluation used for large parts, and inject faults.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.filters import FilterStatus, reduced
from safefilter.qp import QPBackend, QPResult, QPStatus

OK = int(FilterStatus.OK)
LO, HI = np.array([-2.0, -2.0, -1.0, -1.0]), np.array([2.0, 2.0, 1.0, 1.0])
OBSTACLES = np.array([(0.8, 0.2), (-0.5, -0.9), (0.2, 1.2)])


def _system(nan_beyond=None):
    def f(x):
        out = jnp.concatenate([x[2:], jnp.zeros(2)])
        return out if nan_beyond is None else jnp.where(x[0] > nan_beyond, jnp.nan, 1.0) * out

    return sf.ControlAffine(f, lambda x: jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2)]), -np.ones(2), np.ones(2),
                            n=4)


def _h(x):
    obs = jnp.sum((x[None, :2] - OBSTACLES) ** 2, axis=1) - 0.09
    return jnp.concatenate([x - LO, HI - x, obs])


def _filter(system=None, **kw):
    """2-input double integrator, box and three obstacles (11 components: a dense part), T = 0.5 s."""
    s = _system() if system is None else system
    backup = sf.saturate(lambda x: -3.0 * x[2:], s)
    bset = sf.FunctionSet(lambda x: jnp.array([0.02 - x[2] ** 2 - x[3] ** 2]), 4, bounds=(LO, HI))
    opts = dict(qp="active_set", rows_per_step=1, epsilon=0.01, initial_rows="paper", check_backup_set=False)
    opts.update(kw)
    return sf.ImplicitFilter(s, sf.FunctionSet(_h, 4, bounds=(LO, HI)), backup, bset, 0.5, 0.02, **opts)


def _states(count, seed=0):
    """States heading for the obstacles and walls, commands pushing on: the QP is often active."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-1.8, 1.8, (count, 2)), rng.uniform(-0.9, 0.9, (count, 2))]
    return X, rng.uniform(-1, 1, (count, 2))


@pytest.fixture(scope="module")
def filters():
    return _filter(), _filter(rows_per_step=None, qp="daqp")


def test_dense_rows_agree_with_daqp_on_every_row(filters):
    f, full = filters
    assert f.rows_per_step == 1 and full.rows_per_step is None
    X, U = _states(100)
    # heading into the corner x = y = 2 at full command: one row per time misses the other wall
    X = np.r_[[[1.232, 1.443, 0.587, 0.274], [1.015, 1.222, 0.803, 0.315], [1.063, 1.142, 0.327, 0.787]], X]
    U = np.r_[np.ones((3, 2)), U]
    moved, grown = 0, 0
    for x, ud in zip(X, U):
        (u, info), (u_ref, info_ref) = f(x, ud), full(x, ud)
        assert int(info.status) == int(info_ref.status)
        np.testing.assert_allclose(u, u_ref, atol=1e-6)
        if int(info.status) == OK:
            assert bool(info.extra.converged)
            moved += np.abs(u - ud).max() > 1e-6
            grown += int(info.extra.rounds) >= 2
    assert moved >= 20  # the QP acted, not only the clipped target
    assert grown >= 1  # and the first working set missed an active row at least once


def test_dense_and_one_direction_evaluation_give_the_same_answers(filters, monkeypatch):
    f, _ = filters
    monkeypatch.setattr(reduced, "DENSE_COMPONENTS", 0)  # every part through Set.rates / Set.components
    g = _filter()
    X, U = _states(60, seed=1)
    for x, ud in zip(X, U):
        (u, info), (v, jnfo) = f(x, ud), g(x, ud)
        assert int(info.status) == int(jnfo.status)
        np.testing.assert_allclose(u, v, atol=1e-9)


class _WrongSolver(QPBackend):
    """Claims SOLVED for the box-clipped target: wrong whenever a row is active."""

    name, in_jax = "jax-wrong", True

    def solve(self, H, c, A, l, lb, ub):
        return QPResult(jnp.clip(-c / jnp.diag(H), lb, ub), jnp.int32(QPStatus.SOLVED), jnp.int32(1))


class _NeverConverges(QPBackend):
    """Runs out of iterations: FAILED with a garbage answer."""

    name, in_jax = "jax-failing", True

    def solve(self, H, c, A, l, lb, ub):
        return QPResult(jnp.full(c.shape, jnp.nan), jnp.int32(QPStatus.FAILED), jnp.int32(99))


def test_faults_give_the_backup_law_with_a_status(filters):
    f, _ = filters
    wrong, failing = _filter(qp=_WrongSolver()), _filter(qp=_NeverConverges())
    X, U = _states(80, seed=2)
    seen = 0
    for x, ud in zip(X, U):
        u_ok, info_ok = f(x, ud)
        if int(info_ok.status) == OK and np.abs(u_ok - ud).max() > 1e-6:  # a row was active at the answer
            for bad, status in ((wrong, FilterStatus.FALLBACK_SOLVER), (failing, FilterStatus.FALLBACK_SOLVER)):
                u, info = bad(x, ud)
                assert int(info.status) == int(status)
                np.testing.assert_allclose(u, info.u_backup, atol=1e-12)
            seen += 1
    assert seen >= 5
    # NaN rows (the model turns NaN along the rollout): the backup law, reported, never NaN
    with pytest.warns(UserWarning):
        nan = _filter(_system(nan_beyond=1.0), domain=(LO, np.r_[0.9, HI[1:]]))
    u, info = nan(np.r_[0.9, 0.0, 0.8, 0.0], np.zeros(2))  # reaches x > 1 within T
    assert int(info.status) == int(FilterStatus.FALLBACK_NONFINITE) and np.all(np.isfinite(u))
    u, info = nan(np.r_[-1.0, 0.0, 0.0, 0.0], np.zeros(2))
    assert int(info.status) == OK
