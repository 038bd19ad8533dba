"""Regressions of issue #10: every answer is checked before it is used.

NaN constraint data is never read as "no constraint" (every filter, every QP
path), relaxed answers are checked like hard ones, wrong solver answers are
caught, huge targets are solved correctly, and bad arguments are refused.
Each test here failed on 7f1e07c.
"""

import pickle
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.filters import FilterStatus
from safefilter.qp import QPBackend, QPResult, QPStatus

PI = np.pi
NONFINITE = int(FilterStatus.FALLBACK_NONFINITE)


# --------------------------------------------------------------------------- a 2-input system
# x' = u, |u_i| <= 1, safety |x_i| <= 1, backup u_b = sat(-x), backup set the ball |x| <= 0.5 (V' = -2|x|^2).
def _f2(x):
    return jnp.zeros(2)


def _g2(x):
    return jnp.eye(2)


SYS2 = sf.ControlAffine(_f2, _g2, [-1.0, -1.0], [1.0, 1.0], n=2, name="integrator2")
SAFE2 = sf.Box([-1.0, -1.0], [1.0, 1.0])
BACKUP2 = sf.LinearBackup(np.eye(2)).saturated(SYS2)
BSET2 = sf.Ellipsoid(np.eye(2), 0.25)


def _filter2(**kw):
    return sf.ImplicitFilter(SYS2, SAFE2, BACKUP2, BSET2, 1.0, 0.05, epsilon=0.02, **kw)


# --------------------------------------------------------------------------- 1. NaN rows on the fold path
def _nan_beyond(theta_max):
    """The pendulum box as a FunctionSet whose upper-theta component is NaN beyond theta_max."""
    def h(x):
        return jnp.array([x[0] + PI, jnp.where(x[0] > theta_max, jnp.nan, PI - x[0]), x[1] + PI, PI - x[1]])

    return sf.FunctionSet(h, 2, bounds=([-PI, -PI], [PI, PI]))


def test_nan_constraint_component_is_a_fallback_on_the_fold_path(pend):
    """Issue measurement: u_des = +1.5 drove theta to 5.43 (limit pi) with 981 OK statuses."""
    filt = sf.ImplicitFilter(pend.system, _nan_beyond(2.8), pend.backup, pend.backup_set, 1.0, 0.01)
    assert filt._fold
    x = np.array([2.5, 1.5])  # its backup rollout passes theta = 2.8
    u, info = filt(x, np.array([1.5]))
    assert info.status == NONFINITE
    np.testing.assert_allclose(u, np.clip(np.asarray(pend.backup(x)), -1.5, 1.5))
    res = sf.simulate(pend.system, filt, np.zeros(2), 6.0, 0.01, nominal=lambda t, x: np.array([1.5]))
    assert res.x[:, 0].max() < PI  # was 5.43


def test_nan_model_region_is_a_fallback_on_the_paired_box_fold(pend):
    """f NaN for theta > 2.8 with a Box safety set (the paired fold) and interpolated: NONFINITE, nearby OK."""
    s = pend.system
    f = lambda x: jnp.where(x[0] > 2.8, jnp.nan, 1.0) * jnp.array([x[1], jnp.sin(x[0])])  # noqa: E731
    sys_nan = sf.ControlAffine(f, s.g, s.u_min, s.u_max, n=2)
    for kw in ({}, {"interpolate": 10}):
        filt = sf.ImplicitFilter(sys_nan, pend.safety, pend.backup, pend.backup_set, 1.0, 0.01, epsilon=0.02, **kw)
        assert filt._pairs is not None
        u, info = filt(np.array([2.5, 1.5]), np.array([1.5]))
        assert info.status == NONFINITE, kw
        u, info = filt(np.array([0.1, 0.0]), np.array([0.2]))  # far from the region: unaffected
        assert info.status == int(FilterStatus.OK) and np.isfinite(info.h_backup_end)


# --------------------------------------------------------------------------- 2. relaxed answers are checked
class _LiarBackend(QPBackend):
    """Says the hard QP is infeasible; 'solves' the relaxed one by returning the target with zero slack."""

    name, in_jax = "liar", False

    def solve(self, H, c, A, l, lb, ub):
        d = len(c)
        if d == 2:
            return QPResult(np.zeros(2), int(QPStatus.INFEASIBLE), 1)
        return QPResult(np.concatenate([-np.asarray(c)[:2], [0.0]]), int(QPStatus.SOLVED), 1)


class _JaxLiarBackend(QPBackend):
    name, in_jax = "jax-liar", True

    def solve(self, H, c, A, l, lb, ub):
        if c.shape[0] == 2:
            return QPResult(jnp.zeros(2), jnp.int32(QPStatus.INFEASIBLE), jnp.int32(1))
        return QPResult(jnp.concatenate([-c[:2], jnp.zeros(1)]), jnp.int32(QPStatus.SOLVED), jnp.int32(1))


@pytest.mark.parametrize("backend,kw", [(_LiarBackend(), {}), (_JaxLiarBackend(), {}),
                                        (_JaxLiarBackend(), {"working_set": 4})],
                         ids=["host", "in-jax", "in-jax-working-set"])
def test_a_wrong_relaxed_answer_is_not_used(backend, kw):
    """Was RELAXED with slack 0 and u_des passed through; a closed loop reached x = 5.4 with the wall at 1."""
    filt = _filter2(qp=backend, relax=100.0, max_slack=0.01, **kw)
    x = np.array([0.9, 0.0])
    u, info = filt(x, np.array([1.0, 0.0]))  # pushes into the wall: the liar's answer violates the rows
    assert info.status != int(FilterStatus.RELAXED)
    assert info.fell_back
    np.testing.assert_allclose(u, np.asarray(BACKUP2(x)), atol=1e-12)
    res = sf.simulate(SYS2, filt, np.array([0.3, 0.0]), 3.0, 0.05, nominal=lambda t, x: np.array([1.0, 0.0]))
    assert np.abs(res.x).max() <= 1.0


class _JaxWrongBackend(QPBackend):
    """Says SOLVED and answers the target: wrong wherever a row is active."""

    name, in_jax = "jax-wrong", True

    def solve(self, H, c, A, l, lb, ub):
        return QPResult(jnp.clip(-c / jnp.diag(H), lb, ub), jnp.int32(QPStatus.SOLVED), jnp.int32(1))


@pytest.mark.parametrize("kw", [{}, {"working_set": 4}], ids=["all-rows", "working-set"])
def test_a_wrong_solved_answer_is_not_used_in_jax(kw):
    """A solver that claims SOLVED for an answer violating a row: the backup law, on both in-JAX routes."""
    filt = _filter2(qp=_JaxWrongBackend(), **kw)
    x = np.array([0.9, 0.0])
    u, info = filt(x, np.array([1.0, 0.0]))
    assert info.status == int(FilterStatus.FALLBACK_SOLVER) and info.fell_back
    np.testing.assert_allclose(u, np.asarray(BACKUP2(x)), atol=1e-12)


@pytest.mark.parametrize("qp", ["qpax", "active_set"])
def test_relaxed_slack_inf_is_never_accepted(qp):
    """qpax + relax, u_des = 1e20 gave RELAXED with slack = inf (and the active-set route, now the default)."""
    filt = _filter2(qp=qp, relax=100.0)
    for target in (1e20, 1e50):
        u, info = filt(np.array([0.95, 0.9]), np.array([target, target]))
        assert np.isfinite(info.slack)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)
        if info.status == int(FilterStatus.RELAXED):
            assert info.slack <= 1.0


def test_relaxed_answer_meets_its_rows_with_the_reported_slack(pend):
    """Every RELAXED answer of the one-input relaxed path satisfies the unit rows up to info.slack."""
    filt = pend.filter(horizon=1.0, dt=0.01, relax=100.0, max_slack=0.5)
    asm_fn = jax.jit(filt._assemble)
    rng = np.random.default_rng(0)
    seen = 0
    for x in rng.uniform(-PI, PI, (200, 2)):
        u, info = filt(x, np.array([1.5]))
        if info.status != int(FilterStatus.RELAXED):
            continue
        seen += 1
        asm = asm_fn(jnp.asarray(x), jnp.array([1.5]))
        A, l = (np.asarray(v) for v in sf.filters.base.unit_rows(jnp, asm.A, asm.l))
        assert np.max(l - A @ u) <= info.slack + 1e-7
        assert 0.0 <= info.slack <= 0.5
    assert seen > 0


# --------------------------------------------------------------------------- 3. backup set inside the safety set
def test_backup_set_reaching_outside_the_safety_set_is_refused(pend):
    big = sf.Ellipsoid(np.eye(2), 100.0)  # contains all of the pendulum box
    with pytest.raises(ValueError, match=r"backup set .*outside the safety set"):
        sf.ImplicitFilter(pend.system, pend.safety, pend.backup, big, 1.0, 0.01)
    with pytest.raises(ValueError, match=r"backup set .*outside the safety set"):
        sf.BlendingFilter(pend.system, pend.safety, pend.backup, big, 1.0, 0.01)
    filt = sf.ImplicitFilter(pend.system, pend.safety, pend.backup, big, 1.0, 0.01, check_backup_set=False)
    assert filt.backup_set is big


def test_backup_set_that_is_not_invariant_is_refused(pend):
    """A small ball away from the equilibrium: the backup law leaves it."""
    ball = sf.Ellipsoid(np.eye(2), 0.01, center=np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"not forward invariant"):
        sf.ImplicitFilter(pend.system, pend.safety, pend.backup, ball, 1.0, 0.01)


# --------------------------------------------------------------------------- 5. huge targets
@pytest.mark.parametrize("qp", ["daqp", "qpax", "quadprog"])
def test_huge_u_des_is_solved_not_failed(qp):
    """daqp: FALLBACK_INFEASIBLE on trivially feasible QPs; qpax: u = 0 with status OK at 1e50."""
    # rows as printed, so that a row (not the input bound) binds at x = 0: with the default shifted rows
    # the t_0 row is untightened and the answer would be the input bound 1
    filt = _filter2(qp=qp, initial_rows="paper")
    x = np.array([0.0, 0.0])
    for target in (1e20, 1e50, 1e308):
        u, info = filt(x, np.array([target, 0.0]))  # the answer is [1 - eps, 0] (the t = 0 row binds)
        assert info.status == int(FilterStatus.OK), (qp, target)
        np.testing.assert_allclose(u, [0.98, 0.0], atol=1e-7)
    x = np.array([0.9, -0.5])  # near a wall: the rows bind
    ref, _ = _filter2(qp="quadprog", initial_rows="paper")(x, np.array([1e3, 1e3]))
    u, info = filt(x, np.array([1e50, 1e50]))
    assert info.status == int(FilterStatus.OK)
    np.testing.assert_allclose(u, ref, atol=1e-5)


def test_a_grossly_non_optimal_answer_is_rejected():
    """A 'solved' answer that is feasible but worse than the backup input is a solver failure."""

    class Lazy(QPBackend):
        name, in_jax = "lazy", False

        def solve(self, H, c, A, l, lb, ub):  # full speed away from the wall: feasible here, far from optimal
            return QPResult(np.array([-1.0, 0.0]), int(QPStatus.SOLVED), 1)

    x = np.array([0.9, 0.0])
    u, info = _filter2(qp=Lazy())(x, np.array([1.0, 0.0]))
    assert info.status == int(FilterStatus.FALLBACK_SOLVER)
    np.testing.assert_allclose(u, np.asarray(BACKUP2(x)), atol=1e-12)


# --------------------------------------------------------------------------- 8. argument checks
@pytest.mark.parametrize("max_slack", [-0.1, np.nan, "1", True])
def test_bad_max_slack(pend, max_slack):
    with pytest.raises(ValueError, match="max_slack"):
        pend.filter(horizon=1.0, dt=0.01, relax=10.0, max_slack=max_slack)


def test_epsilon_of_the_wrong_length(pend):
    with pytest.raises(ValueError, match=r"epsilon must be a number or one value per safety function \(4"):
        pend.filter(horizon=1.0, dt=0.01, epsilon=[0.1, 0.1, 0.1])


def test_domain_of_the_wrong_shape_or_too_small(pend):
    with pytest.raises(ValueError, match=r"domain must be \(lower, upper\) with shapes \(2,\)"):
        pend.filter(horizon=1.0, dt=0.01, domain=(np.zeros(3), np.ones(3)))
    with pytest.raises(ValueError, match=r"domain must be finite with lower < upper"):
        pend.filter(horizon=1.0, dt=0.01, domain=(np.ones(2), np.zeros(2)))
    with pytest.warns(UserWarning, match="does not cover the safety set"):
        pend.filter(horizon=1.0, dt=0.01, domain=(-np.ones(2), np.ones(2)))


@pytest.mark.parametrize("bad", [np.array([0.1 + 1j, 0.0]), None, "ab", np.array([True, False])])
def test_non_real_states_and_inputs(pend, bad):
    filt = pend.filter(horizon=1.0, dt=0.01)
    with pytest.raises(ValueError, match=r"(is None|must be real numbers)"):
        filt(bad, np.array([0.0]))
    with pytest.raises(ValueError, match=r"(is None|must be real numbers)"):
        filt(np.zeros(2), bad if bad is None or np.ndim(bad) == 0 else np.asarray(bad)[:1])


@pytest.mark.parametrize("lo,hi", [("-1", "1"), ([True], [True]), ([], [])])
def test_bad_input_bounds(lo, hi):
    with pytest.raises(ValueError, match=r"(must be real numbers|at least one input)"):
        sf.ControlAffine(_f2, _g2, lo, hi, n=2)


def test_hard_clipped_backup_law_is_warned_about(pend):
    clipped = lambda x: jnp.clip(-3.0 * x[0:1] - 3.0 * x[1:2], -1.5, 1.5)  # noqa: E731
    with pytest.warns(UserWarning, match="not smooth"):
        sf.ImplicitFilter(pend.system, pend.safety, clipped, pend.backup_set, 1.0, 0.01, epsilon=0.02)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sf.ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 1.0, 0.01, epsilon=0.02)


# --------------------------------------------------------------------------- 9. warm-up, x64, auto backend, pickle
def test_compile_warms_up_the_call(pend):
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: compiles.append(event) if event.endswith("backend_compile_duration") else None)
    filt = pend.filter(horizon=1.0, dt=0.01)
    before = len(compiles)
    assert filt.compile() is filt
    assert len(compiles) > before  # compile() compiled
    after = len(compiles)
    filt(np.array([0.1, 0.2]), np.array([0.3]))
    filt(np.array([-0.4, 0.1]), np.array([1.0]))
    assert len(compiles) == after  # and the calls did not


def test_x64_turned_off_after_building_is_named(pend):
    filt = pend.filter(horizon=1.0, dt=0.01)
    try:
        jax.config.update("jax_enable_x64", False)
        with pytest.raises(RuntimeError, match="jax_enable_x64 was turned off"):
            filt(np.array([0.1, 0.2]), np.array([0.3]))
    finally:
        jax.config.update("jax_enable_x64", True)


def test_finite_time_auto_backend_with_two_inputs():
    hb = sf.FunctionSet(lambda x: 0.25 - jnp.sum(x * x), 2, bounds=([-0.5, -0.5], [0.5, 0.5]))
    filt = sf.FiniteTimeFilter(SYS2, SAFE2, BACKUP2, hb, 2.0, 0.05, epsilon=0.02)
    assert filt.qp.name == "active_set"
    u, info = filt(np.array([0.8, 0.0]), np.array([0.0, 0.0]))
    assert info.status == int(FilterStatus.OK) and np.isfinite(info.extra.time_to_safety)


def test_filters_pickle_and_rebuild():
    for filt in (_filter2(), _filter2(qp="daqp", relax=10.0), sf.BlendingFilter(SYS2, SAFE2, BACKUP2, BSET2, 1.0, 0.05)):
        clone = pickle.loads(pickle.dumps(filt))
        x, ud = np.array([0.5, -0.2]), np.array([0.7, 0.4])
        np.testing.assert_array_equal(clone(x, ud)[0], filt(x, ud)[0])


def test_pickling_a_lambda_built_filter_needs_cloudpickle(pend, monkeypatch):
    """Lambdas in the construction arguments: pickled through cloudpickle, or a clear error without it."""
    import sys

    filt = pend.filter(horizon=1.0, dt=0.01)
    clone = pickle.loads(pickle.dumps(filt))  # the dev extra has cloudpickle (with ray)
    x, ud = np.array([0.1, 0.2]), np.array([0.3])
    np.testing.assert_array_equal(clone(x, ud)[0], filt(x, ud)[0])
    monkeypatch.setitem(sys.modules, "cloudpickle", None)  # import cloudpickle now raises ImportError
    with pytest.raises(pickle.PicklingError, match="lambdas or closures"):
        pickle.dumps(filt)


def test_a_pickled_filter_rebuilds_in_a_fresh_process(pend, tmp_path):
    """Was: unpickled with float64 still off, the sets came back in float32 and the filter failed its own
    backup-set check (h_b = -3e-8). The construction arguments are now unpickled after float64 is on."""
    import subprocess
    import sys

    import cloudpickle  # installed with the dev extra (ray); the pendulum's model has lambdas
    filt = pend.filter(horizon=1.0, dt=0.01)
    path = tmp_path / "filter.pkl"
    path.write_bytes(cloudpickle.dumps(filt))
    code = ("import pickle, sys, numpy as np; f = pickle.loads(open(sys.argv[1], 'rb').read()); "
            "u, info = f(np.array([0.1, 0.2]), np.array([0.3])); print(repr(float(u[0])), int(info.status))")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    u, info = filt(np.array([0.1, 0.2]), np.array([0.3]))
    assert out.stdout.split() == [repr(float(u[0])), str(int(info.status))]
