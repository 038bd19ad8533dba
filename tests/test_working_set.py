"""The in-JAX working-set path for m > 1 (issue #12): exact against DAQP on all rows, grows, checks every row."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.filters.base import Assembly, _finish, prepare
from safefilter.filters.working_set import solve_on_working_set
from safefilter.qp import QPStatus, get_backend

IN_JAX = "qpax"


def _di_system():
    return sf.ControlAffine(lambda x: jnp.concatenate([x[2:], jnp.zeros(2)]),
                            lambda x: jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2)]), [-1, -1], [1, 1], n=4)


def _safety(x):
    """A box and two round obstacles; NaN beyond p1 = 1.8 (a fault region for the injection test)."""
    lo, hi = np.array([-2.0, -2.0, -1.0, -1.0]), np.array([2.0, 2.0, 1.0, 1.0])
    obs = [jnp.sum((x[:2] - jnp.array(c)) ** 2) - 0.09 for c in ((0.8, 0.2), (-0.5, -0.9))]
    h = jnp.concatenate([x - lo, hi - x, jnp.stack(obs)])
    return jnp.where(x[0] > 1.8, jnp.nan, h)


def _filter(qp, **kw):
    s = _di_system()
    backup = sf.saturate(lambda x: -3.0 * x[2:], s)
    bset = sf.FunctionSet(lambda x: jnp.array([0.02 - x[2] ** 2 - x[3] ** 2]), 4,
                          bounds=([-2, -2, -1, -1], [2, 2, 1, 1]))
    safety = sf.FunctionSet(_safety, 4, bounds=([-2, -2, -1, -1], [2, 2, 1, 1]))
    return sf.ImplicitFilter(s, safety, backup, bset, 1.0, 0.01, qp=qp, epsilon=1e-3, check_backup_set=False, **kw)


@pytest.fixture(scope="module")
def filters():
    return _filter("daqp"), _filter(IN_JAX, working_set=12)


def test_working_set_answers_equal_daqp_on_all_rows(filters):
    full, ws = filters
    assert full.working_set is None and ws.working_set == 12
    rng = np.random.default_rng(0)
    agree = solved = 0
    for _ in range(40):
        x = np.concatenate([rng.uniform(-1.5, 1.5, 2), rng.uniform(-0.6, 0.6, 2)])
        ud = rng.uniform(-1, 1, 2)
        u1, i1 = full(x, ud)
        u2, i2 = ws(x, ud)
        assert i1.status == i2.status or {int(i1.status), int(i2.status)} <= {2, 3}
        if i1.status == 0:
            np.testing.assert_allclose(u2, u1, atol=1e-6)
            agree += 1
            solved += int(i2.extra.rounds) > 0
            assert i2.extra.converged and 0 < i2.extra.working_set <= 48 or i2.extra.rounds == 0
    assert agree >= 20 and solved >= 5  # the QP really ran on many of them


def _two_row_problem():
    """Target 0, rows z1 >= 1 and z2 >= 0.9 (and a slack row): a working set of one row first misses the second."""
    asm = Assembly(H=jnp.eye(2), c=jnp.zeros(2), A=jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]),
                   l=jnp.array([1.0, 0.9, -5.0]), lb=-2 * jnp.ones(2), ub=2 * jnp.ones(2), u_fallback=jnp.zeros(2),
                   h_min=jnp.ones(()), h_backup_end=jnp.ones(()))
    return prepare(asm, 2)


def test_growth_finds_the_row_the_first_working_set_missed():
    sol, extra, _ = solve_on_working_set(get_backend(IN_JAX, 2), _two_row_problem(), 1, 3)
    np.testing.assert_allclose(np.asarray(sol.u), [1.0, 0.9], atol=1e-7)
    assert int(extra.rounds) == 2 and bool(extra.converged) and int(extra.working_set) == 2


def test_unconverged_working_set_is_rejected_by_the_full_row_check():
    """No growth allowed: the answer on the working set violates a row, the filter's check falls back."""
    prep = _two_row_problem()
    sol, extra, _ = solve_on_working_set(get_backend(IN_JAX, 2), prep, 1, 0)
    assert not bool(extra.converged) and int(sol.status) == QPStatus.SOLVED
    u, status, *_ = _finish(jnp, prep, sol.u, sol.status, 2)
    assert int(status) == sf.FilterStatus.FALLBACK_SOLVER
    np.testing.assert_allclose(np.asarray(u), np.asarray(prep.asm.u_fallback), atol=1e-12)
    tight = _filter(IN_JAX, working_set=1, working_set_rounds=0)  # the option reaches the filter
    assert tight.working_set == 1 and tight.working_set_rounds == 0


def test_nan_rows_on_the_working_set_path(filters):
    _, ws = filters
    u, info = ws(np.array([1.85, 0.0, 0.1, 0.0]), np.array([1.0, 1.0]))
    assert info.status == sf.FilterStatus.FALLBACK_NONFINITE and np.all(np.isfinite(u))
    u, info = ws(np.array([1.7, 0.0, 0.5, 0.0]), np.array([1.0, 0.0]))  # its rollout enters the fault region
    assert info.status == sf.FilterStatus.FALLBACK_NONFINITE


def test_step_and_batch_for_two_inputs(filters):
    """filt.step exists for m = 2: simulate_batch runs adversarial closed loops; no violation."""
    _, ws = filters
    assert ws.step is not None
    x0 = np.array([[-1.2, 0.2, 0.3, 0.0], [0.0, -1.5, 0.0, 0.4], [1.0, 1.0, -0.3, -0.3], [-1.0, -0.2, 0.5, -0.2]])
    steps = 150
    u_des = np.stack([np.tile(s, (steps, 1)) for s in ([1, 0], [0, 1], [-1, -1], [1, -1])])
    res = sf.simulate_batch(ws.system, ws, x0, u_des, 0.01)
    h = jax.vmap(jax.vmap(lambda x: jnp.min(_safety(x))))(jnp.asarray(res.x))
    assert float(jnp.min(h)) >= -1e-6
    assert np.all(np.abs(res.u) <= 1 + 1e-12)


def test_batches_compile_once_and_every_mode_agrees(filters, xla_compiles):
    """simulate_batch reuses its program (it recompiled on every call); trials-last, mapped and vmapped
    batches agree (states, inputs, statuses)."""
    from safefilter import sim

    _, ws = filters
    assert sim.batch_mode(ws) == "last"  # an iterative in-JAX QP on the CPU: trials last
    x0 = np.array([[-1.2, 0.2, 0.3, 0.0], [0.0, -1.5, 0.0, 0.4], [1.0, 1.0, -0.3, -0.3]])
    u_des = np.stack([np.tile(s, (40, 1)) for s in ([1, 0], [0, 1], [-1, -1])])
    last = sf.simulate_batch(ws.system, ws, x0, u_des, 0.01)
    assert (id(ws.system), 0.01 / 4, 4, "last") in sim._PROGRAMS[ws]
    with xla_compiles() as n:
        sf.simulate_batch(ws.system, ws, x0 + 0.01, u_des, 0.01)
    assert n[0] == 0  # same shapes, same program: no recompile
    for mode in ("map", "vmap"):
        other = sf.simulate_batch(ws.system, ws, x0, u_des, 0.01, mode=mode)
        np.testing.assert_allclose(last.x, other.x, atol=1e-10)
        np.testing.assert_allclose(last.u, other.u, atol=1e-10)
        np.testing.assert_array_equal(last.info.status, other.info.status)
