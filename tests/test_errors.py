"""Bad inputs get a clear ValueError/TypeError naming the problem; the explicit
CBF filters stay finite, inside U, and satisfy the barrier condition when OK."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter
from safefilter import Box, ControlAffine, Ellipsoid, ExplicitCBFFilter, ImplicitFilter, Intersection, RelaxedCBFFilter
from safefilter.filters import FilterStatus

F2 = lambda x: jnp.array([x[1], jnp.sin(x[0])])  # noqa: E731
G2 = lambda x: jnp.array([[0.0], [1.0]])  # noqa: E731


@pytest.fixture(scope="module")
def filt(pend):
    return pend.filter(horizon=1.0, dt=0.01)


# ---------------------------------------------------------------------------
# ControlAffine
# ---------------------------------------------------------------------------
def test_control_affine_accepts_good_input():
    s = ControlAffine(F2, G2, [-1.0], [1.0], n=2)
    assert (s.n, s.m) == (2, 1)


def test_control_affine_u_min_above_u_max():
    with pytest.raises(ValueError, match=r"u_min > u_max for input 1"):
        ControlAffine(F2, lambda x: jnp.zeros((2, 2)), [-1.0, 2.0], [1.0, 1.0], n=2)


def test_control_affine_bounds_of_different_length():
    with pytest.raises(ValueError, match=r"u_min and u_max must be 1-D of equal length.*\(2,\).*\(1,\)"):
        ControlAffine(F2, G2, [-1.0, -1.0], [1.0], n=2)


@pytest.mark.parametrize("lo,hi", [([-np.inf], [1.0]), ([-1.0], [np.inf]), ([np.nan], [1.0]), ([-1.0], [np.nan])])
def test_control_affine_non_finite_bounds(lo, hi):
    with pytest.raises(ValueError, match=r"u_min and u_max must be finite"):
        ControlAffine(F2, G2, lo, hi, n=2)


def test_control_affine_f_wrong_shape():
    with pytest.raises(ValueError, match=r"f\(x\) must return shape \(2,\), got \(3,\)"):
        ControlAffine(lambda x: jnp.zeros(3), G2, [-1.0], [1.0], n=2)


def test_control_affine_f_shape_not_inferable():
    with pytest.raises(ValueError, match=r"could not infer the state dimension from f"):
        ControlAffine(lambda x: jnp.concatenate([x, x]), G2, [-1.0], [1.0])


def test_control_affine_f_failing():
    def f(x):
        return x @ jnp.ones((5, 5))  # fails for n = 2

    with pytest.raises(ValueError, match=r"f\(x\) failed on a state of shape \(2,\)"):
        ControlAffine(f, G2, [-1.0], [1.0], n=2)


@pytest.mark.parametrize("g_shape", [(2, 2), (3, 1), (1, 2), (3,)])
def test_control_affine_g_wrong_shape(g_shape):
    with pytest.raises(ValueError, match=r"g\(x\) must return shape \(n, m\) = \(2, 1\).*got"):
        ControlAffine(F2, lambda x: jnp.zeros(g_shape), [-1.0], [1.0], n=2)


def test_control_affine_g_vector_only_for_single_input():
    with pytest.raises(ValueError, match=r"g\(x\) must return shape \(n, m\) = \(2, 2\)"):
        ControlAffine(F2, lambda x: jnp.zeros(2), [-1.0, -1.0], [1.0, 1.0], n=2)


def test_control_affine_non_callable():
    with pytest.raises(TypeError, match=r"f and g must be callables"):
        ControlAffine(np.zeros(2), G2, [-1.0], [1.0], n=2)


# ---------------------------------------------------------------------------
# filter call
# ---------------------------------------------------------------------------
def test_filter_call_good_input(filt):
    u, info = filt(np.array([0.3, -0.1]), np.array([0.5]))
    assert u.shape == (1,) and np.isfinite(u).all()
    u2, _ = filt([0.3, -0.1], 0.5)  # lists and a scalar u_des (m == 1) are accepted
    np.testing.assert_array_equal(u, u2)


@pytest.mark.parametrize("x", [[np.nan, 0.0], [0.0, np.nan], [np.inf, 0.0], [0.0, -np.inf]])
def test_filter_call_non_finite_state(filt, x):
    with pytest.raises(ValueError, match=r"^x contains NaN or inf"):
        filt(np.array(x), np.array([0.0]))


@pytest.mark.parametrize("u", [[np.nan], [np.inf], np.nan])
def test_filter_call_non_finite_u_des(filt, u):
    with pytest.raises(ValueError, match=r"^u_des contains NaN or inf"):
        filt(np.array([0.1, 0.0]), np.array(u))


@pytest.mark.parametrize("x", [np.zeros(3), np.zeros(1), np.zeros((2, 1)), np.zeros(())])
def test_filter_call_wrong_state_shape(filt, x):
    with pytest.raises(ValueError, match=r"^x must have shape \(2,\) for system 'pendulum', got"):
        filt(x, np.array([0.0]))


@pytest.mark.parametrize("u", [np.zeros(2), np.zeros((1, 1)), np.zeros(0)])
def test_filter_call_wrong_u_des_shape(filt, u):
    with pytest.raises(ValueError, match=r"^u_des must have shape \(1,\) for system 'pendulum', got"):
        filt(np.array([0.1, 0.0]), u)


def test_filter_call_state_checked_before_input(filt):
    with pytest.raises(ValueError, match=r"^x must have shape"):
        filt(np.zeros(3), np.array([np.nan]))


# ---------------------------------------------------------------------------
# ImplicitFilter construction
# ---------------------------------------------------------------------------
def _implicit(pend, **kw):
    args = dict(system=pend.system, safety=pend.safety, backup=pend.backup, backup_set=pend.backup_set,
                horizon=1.0, dt=0.01)
    args.update(kw)
    return ImplicitFilter(**args)


@pytest.mark.parametrize("horizon", [0.0, -1.0, np.inf, np.nan])
def test_implicit_bad_horizon(pend, horizon):
    with pytest.raises(ValueError, match=r"horizon must be positive"):
        _implicit(pend, horizon=horizon)


@pytest.mark.parametrize("dt", [0.0, -0.01, np.nan])
def test_implicit_bad_dt(pend, dt):
    with pytest.raises(ValueError, match=r"dt must be positive"):
        _implicit(pend, dt=dt)


def test_implicit_dt_larger_than_horizon(pend):
    with pytest.raises(ValueError, match=r"dt = 2.0 is larger than the horizon 1.0"):
        _implicit(pend, horizon=1.0, dt=2.0)


def test_implicit_horizon_not_multiple_of_dt(pend):
    with pytest.raises(ValueError, match=r"horizon 1.0 is not a whole number of steps dt = 0.3"):
        _implicit(pend, horizon=1.0, dt=0.3)


def test_implicit_backup_set_disjoint_from_safety(pend):
    far = Ellipsoid(np.eye(2), 0.01, center=[10, 10])
    with pytest.raises(ValueError, match=r"backup set does not intersect the safety set"):
        _implicit(pend, backup_set=far)


def test_implicit_backup_law_outside_input_box(pend):
    with pytest.raises(ValueError, match=r"backup law leaves the input box U"):
        _implicit(pend, backup=lambda x: jnp.array([5.0]))


def test_implicit_backup_law_wrong_shape(pend):
    with pytest.raises(ValueError, match=r"backup law must return shape \(1,\), got \(2,\)"):
        _implicit(pend, backup=lambda x: jnp.zeros(2))


def test_implicit_backup_law_non_finite(pend):
    with pytest.raises(ValueError, match=r"backup law returned NaN/inf"):
        _implicit(pend, backup=lambda x: jnp.array([jnp.nan]))


def test_implicit_backup_not_callable(pend):
    with pytest.raises(TypeError, match=r"backup must be a callable"):
        _implicit(pend, backup=np.array([0.0]))


@pytest.mark.parametrize("integrator", ["rk5", "RK4 ", ""])
def test_implicit_unknown_integrator(pend, integrator):
    with pytest.raises(ValueError, match=r"unknown integrator .*; choose one of"):
        _implicit(pend, integrator=integrator)


@pytest.mark.parametrize("stride", [0, -1, 7, 101])
def test_implicit_bad_stride(pend, stride):
    with pytest.raises(ValueError, match=r"stride must be a positive divisor of the 100 rollout steps, got"):
        _implicit(pend, stride=stride)


def test_implicit_non_integer_stride(pend):
    with pytest.raises(ValueError, match=r"stride"):
        _implicit(pend, stride=2.5)


@pytest.mark.parametrize("kw,msg", [
    (dict(alpha=0.0), r"class-K gain must be positive"),
    (dict(alpha=-1.0), r"class-K gain must be positive"),
    (dict(relax=-1.0), r"relax must be a positive weight"),
    (dict(epsilon=-0.1), r"epsilon must be finite and >= 0"),
    (dict(epsilon="huge"), r"epsilon must be 'theorem1', 'theorem1-lipschitz', a number or an array"),
])
def test_implicit_bad_gains(pend, kw, msg):
    with pytest.raises(ValueError, match=msg):
        _implicit(pend, **kw)


def test_implicit_safety_set_dimension(pend):
    with pytest.raises(ValueError, match=r"set has state dimension 3, the system has 2"):
        _implicit(pend, safety=Box([-1, -1, -1], [1, 1, 1]))


# ---------------------------------------------------------------------------
# sets
# ---------------------------------------------------------------------------
def test_box_lower_above_upper():
    with pytest.raises(ValueError, match=r"Box: lower > upper in dimension 1: 2.0 > 1.0"):
        Box([0.0, 2.0], [1.0, 1.0])


def test_box_shape_mismatch():
    with pytest.raises(ValueError, match=r"Box: lower and upper must be 1-D of equal length"):
        Box([0.0, 0.0], [1.0])


@pytest.mark.parametrize("P", [np.diag([1.0, -1.0]), np.zeros((2, 2)), np.array([[1.0, 2.0], [2.0, 1.0]])])
def test_ellipsoid_not_positive_definite(P):
    with pytest.raises(ValueError, match=r"Ellipsoid: P must be positive definite"):
        Ellipsoid(P)


def test_ellipsoid_not_symmetric_or_square():
    with pytest.raises(ValueError, match=r"Ellipsoid: P must be symmetric"):
        Ellipsoid(np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match=r"Ellipsoid: P must be square"):
        Ellipsoid(np.ones((2, 3)))


def test_intersection_of_different_dimensions():
    with pytest.raises(ValueError, match=r"Intersection: sets have different state dimensions \[1, 2\]"):
        Intersection(Box([0.0], [1.0]), Box([0.0, 0.0], [1.0, 1.0]))
    with pytest.raises(ValueError, match=r"different state dimensions"):
        Box([0.0], [1.0]) & Ellipsoid(np.eye(2))


# ---------------------------------------------------------------------------
# explicit / relaxed CBF filters on the pendulum: bounded, finite, and (8) when OK
# ---------------------------------------------------------------------------
CBF_SAFETY = Box([-1.0, -1.0], [1.0, 1.0])


def _barrier_margin(system, safety, x, u, gain):
    """min_i L_f h_i + L_g h_i u + gain * h_i, via jax.jacfwd."""
    x = jnp.asarray(x)
    h = safety.h(x)
    J = jax.jacfwd(safety.h)(x)
    xdot = system.f(x) + system.g(x) @ jnp.asarray(u)
    return float(jnp.min(J @ xdot + gain * h))


def _cbf_samples():
    rng = np.random.default_rng(2024)
    X = rng.uniform(-1.5, 1.5, size=(200, 2))  # about 45% of the states lie outside the set
    U = rng.uniform(-10.0, 10.0, size=(200, 1))
    return X, U


@pytest.mark.parametrize("kind", ["explicit", "relaxed"])
def test_cbf_filters_bounded_and_satisfy_barrier_condition(pend, kind):
    system = pend.system
    filt = ExplicitCBFFilter(system, CBF_SAFETY) if kind == "explicit" else RelaxedCBFFilter(system, CBF_SAFETY)
    X, U = _cbf_samples()
    statuses = []
    for x, ud in zip(X, U):
        u, info = filt(x, ud)
        assert u.shape == (1,) and np.all(np.isfinite(u)), (x, ud, u)
        assert -1.5 <= u[0] <= 1.5, (x, ud, u)
        st = int(info.status)
        assert st in {s.value for s in FilterStatus}
        statuses.append(st)
        if st == FilterStatus.OK:
            # explicit: alpha = 1 (default class-K gain); relaxed: the gain a chosen by QP (11)
            gain = 1.0 if kind == "explicit" else float(info.extra.barrier_gain)
            assert gain >= 0.0
            margin = _barrier_margin(system, CBF_SAFETY, x, u, gain)
            assert margin >= -1e-7, (kind, x, ud, u, gain, margin)
            if abs(ud[0]) <= 1.5 and _barrier_margin(system, CBF_SAFETY, x, ud, gain) > 1e-6:
                # u_des admissible and strictly satisfying (8): a min-norm filter leaves it alone
                np.testing.assert_allclose(u, ud, atol=1e-6)
        else:
            assert np.all(np.isfinite(info.u_backup))
    statuses = np.array(statuses)
    assert np.sum(statuses == FilterStatus.OK) >= 20, np.bincount(statuses)
