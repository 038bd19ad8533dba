"""Property-based tests (hypothesis): sets, QP backends, and the output contract of every filter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hypothesis  # noqa: E402  (installed by `make test`: safefilter[dev]; missing = error, not skip)
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import safefilter as sf  # noqa: E402
from safefilter.apps import pendulum  # noqa: E402
from safefilter.qp import QPStatus, get_backend  # noqa: E402

# derandomize: CI sees the same examples on every run (a random seed made CI pass or fail by draw)
SET = settings(max_examples=50, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def floats(lo=-10.0, hi=10.0):
    """Finite floats without subnormals: XLA CPU flushes those to zero (a box bound of -2e-313 acts as 0)."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)


def vec(n, lo=-10.0, hi=10.0):
    return hnp.arrays(np.float64, n, elements=floats(lo, hi))


# --------------------------------------------------------------------------- sets


@st.composite
def box_and_point(draw, n=3):
    a, b = draw(vec(n)), draw(vec(n))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    return lo, hi, draw(vec(n, -12.0, 12.0))


@SET
@given(box_and_point())
def test_box_h_nonnegative_iff_inside(data):
    lo, hi, x = data
    h = np.asarray(sf.Box(lo, hi).h(jnp.asarray(x)))
    assert (h.min() >= 0) == bool(np.all((x >= lo) & (x <= hi)))
    assert np.allclose(h, np.concatenate([x - lo, hi - x]))


@SET
@given(box_and_point(), box_and_point())
def test_intersection_is_componentwise_min(d1, d2):
    (lo1, hi1, x), (lo2, hi2, _) = d1, d2
    b1, b2 = sf.Box(lo1, hi1), sf.Box(lo2, hi2)
    I = b1 & b2
    xj = jnp.asarray(x)
    h, h1, h2 = (np.asarray(s.h(xj)) for s in (I, b1, b2))
    assert np.allclose(h, np.concatenate([h1, h2]))
    assert np.isclose(h.min(), min(h1.min(), h2.min()))
    assert (h.min() >= 0) == ((h1.min() >= 0) and (h2.min() >= 0))
    assert bool(I.contains(xj)) == (bool(b1.contains(xj)) and bool(b2.contains(xj)))


@st.composite
def ellipsoid(draw, n=3):
    M = draw(hnp.arrays(np.float64, (n, n), elements=floats(-2.0, 2.0)))
    P = M @ M.T + 0.1 * np.eye(n)
    return P, draw(floats(0.01, 5.0)), draw(vec(n, -3.0, 3.0))


@SET
@given(ellipsoid(), vec(3, -1.0, 1.0), floats(1.001, 5.0))
def test_ellipsoid_contains_center_and_not_beyond_bounds(E, d, scale):
    P, level, c = E
    e = sf.Ellipsoid(P, level, c)
    assert np.isclose(float(e.h(jnp.asarray(c))[0]), level)
    lo, hi = e.bounds()
    # a point outside the bounding box along some axis is outside the ellipsoid
    j = int(np.argmax(np.abs(d))) if np.any(d != 0) else 0
    x = c.copy()
    x[j] = c[j] + scale * (hi[j] - c[j]) * (1.0 if d[j] >= 0 else -1.0)
    assert float(e.h(jnp.asarray(x))[0]) < 0
    # the extreme point of the bounding box along axis j is on the boundary
    Pi = np.linalg.inv(P)
    xe = c + np.sqrt(level / Pi[j, j]) * Pi[:, j]
    assert abs(float(e.h(jnp.asarray(xe))[0])) <= 1e-8 * max(1.0, level)
    assert np.isclose(xe[j], hi[j])


# --------------------------------------------------------------------------- QP backends

INTERVAL, QUADPROG, DAQP = get_backend("interval", 1), get_backend("quadprog", 1), get_backend("daqp", 2)


@st.composite
def qp_1d(draw):
    p = draw(st.integers(1, 6))
    H = np.array([[draw(floats(0.1, 10.0))]])
    c = np.array([draw(floats())])
    A = draw(hnp.arrays(np.float64, (p, 1), elements=st.one_of(floats(-5.0, 5.0), st.just(0.0))))
    l = draw(vec(p, -5.0, 5.0))
    a, b = draw(floats(-5.0, 5.0)), draw(floats(-5.0, 5.0))
    return H, c, A, l, np.array([min(a, b) - 0.01]), np.array([max(a, b) + 0.01])


@SET
@given(qp_1d())
def test_interval_agrees_with_quadprog(prob):
    r1 = INTERVAL.solve(*(jnp.asarray(v) for v in prob))
    r2 = QUADPROG.solve(*prob)
    if int(r1.status) == QPStatus.SOLVED and int(r2.status) == QPStatus.SOLVED:
        assert abs(float(r1.u[0]) - float(r2.u[0])) <= 1e-6 * max(1.0, abs(float(r2.u[0])))
    if int(r1.status) == QPStatus.SOLVED:  # the exact solve's answer is feasible
        H, c, A, l, lb, ub = prob
        u = np.asarray(r1.u)
        assert np.all(A @ u >= l - 1e-9) and lb[0] - 1e-12 <= u[0] <= ub[0] + 1e-12


@st.composite
def qp_feasible(draw):
    d = draw(st.integers(1, 3))
    p = draw(st.integers(1, 8))
    M = draw(hnp.arrays(np.float64, (d, d), elements=floats(-2.0, 2.0)))
    H = M @ M.T + 0.5 * np.eye(d)
    c = draw(vec(d, -5.0, 5.0))
    lb = -draw(vec(d, 0.5, 5.0))
    ub = draw(vec(d, 0.5, 5.0))
    z0 = lb + (ub - lb) * draw(vec(d, 0.1, 0.9))  # strictly inside the box
    A = draw(hnp.arrays(np.float64, (p, d), elements=floats(-3.0, 3.0)))
    nrm = np.linalg.norm(A, axis=1, keepdims=True)  # well-scaled rows: both solvers misjudge rows ~1e-10
    A = np.where(nrm > 1e-3, A / np.maximum(nrm, 1e-3), np.eye(d)[:1])
    l = A @ z0 - draw(vec(p, 0.0, 2.0))  # z0 satisfies every row: feasible
    return H, c, A, l, lb, ub


@SET
@given(qp_feasible())
def test_daqp_agrees_with_quadprog(prob):
    r1, r2 = DAQP.solve(*prob), QUADPROG.solve(*prob)
    # feasible and strictly convex: at least one solver must say so (quadprog can call a
    # badly scaled feasible problem, e.g. a row 1e-10 u >= 5e-11, "inconsistent")
    assert QPStatus.SOLVED in (int(r1.status), int(r2.status))
    if int(r1.status) == QPStatus.SOLVED and int(r2.status) == QPStatus.SOLVED:
        assert np.allclose(np.asarray(r1.u), np.asarray(r2.u), atol=1e-6, rtol=0)


# --------------------------------------------------------------------------- filters: output contract


@pytest.fixture(scope="module")
def filters():
    p = pendulum.make()
    s = p.system
    ft = pendulum.make_finite_time()
    return {
        "implicit": p.filter(1.0, 0.01),
        "implicit_daqp": p.filter(1.0, 0.01, qp="daqp"),
        "implicit_relaxed": p.filter(1.0, 0.01, relax=1e4),
        "explicit": sf.ExplicitCBFFilter(s, p.safety, backup=p.backup),
        "explicit_nobackup": sf.ExplicitCBFFilter(s, p.safety),
        "relaxed_cbf": sf.RelaxedCBFFilter(s, p.safety, backup=p.backup),
        "blending": sf.BlendingFilter(s, p.safety, p.backup, p.backup_set, 1.0, 0.01),
        "finite_time": ft.filter(3.0, 0.01),
    }


NAMES = ["implicit", "implicit_daqp", "implicit_relaxed", "explicit", "explicit_nobackup", "relaxed_cbf",
         "blending", "finite_time"]
STATE = st.one_of(floats(-4.0, 4.0), floats(-1e3, 1e3))  # near the set, and far outside it
U_DES = st.one_of(floats(-3.0, 3.0), floats(-1e6, 1e6))


@pytest.mark.parametrize("name", NAMES)
def test_filter_output_finite_and_in_U(filters, name):
    f = filters[name]
    lo, hi = f.system.u_min, f.system.u_max

    @FEW
    @given(STATE, STATE, U_DES)
    def check(x0, x1, ud):
        u, info = f(np.array([x0, x1]), np.array([ud]))
        u = np.asarray(u)
        assert u.shape == (1,) and np.all(np.isfinite(u)), (x0, x1, ud, u, info)
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12), (x0, x1, ud, u, info)
        if int(info.status) >= sf.FilterStatus.FALLBACK_INFEASIBLE:
            assert not (abs(ud) > 1.5 + 1e-9 and u[0] == ud)  # never an out-of-U pass-through
    check()


@FEW
@given(hnp.arrays(np.float64, (16, 2), elements=st.one_of(floats(-4.0, 4.0), floats(-1e3, 1e3))),
       hnp.arrays(np.float64, (16, 1), elements=floats(-1e3, 1e3)))
def test_implicit_pure_step_under_vmap(filters, X, U):
    f = filters["implicit"]
    u, info = _vstep(f)(jnp.asarray(X), jnp.asarray(U))
    u = np.asarray(u)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.5)


_VSTEPS = {}


def _vstep(f):
    if id(f) not in _VSTEPS:
        _VSTEPS[id(f)] = jax.jit(jax.vmap(f.step))
    return _VSTEPS[id(f)]
