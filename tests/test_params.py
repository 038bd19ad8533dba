"""Per-call parameters, time as a state, rollout strategies and the info contract (issue #11)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.filters.base import FilterInfo

T, DT, EPS = 1.0, 0.01, 2e-3


# ----------------------------------------------------------------------------- a 2-input double integrator
def _di():
    """x = [p1, p2, v1, v2], x' = [v, u], |u_i| <= 1."""
    return sf.ControlAffine(lambda x: jnp.concatenate([x[2:], jnp.zeros(2)]),
                            lambda x: jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2)]), [-1, -1], [1, 1], n=4)


DI_BOX = ([-2.0, -2.0, -1.0, -1.0], [2.0, 2.0, 1.0, 1.0])


def _obstacle(x, c):
    """Box faces and a round obstacle of radius 0.4 at c."""
    lo, hi = np.asarray(DI_BOX[0]), np.asarray(DI_BOX[1])
    return jnp.concatenate([x - lo, hi - x, jnp.atleast_1d(jnp.sum((x[:2] - c) ** 2) - 0.16)])


def _di_parts():
    s = _di()
    backup = sf.saturate(lambda x: -3.0 * x[2:], s)  # brake: velocities to 0
    bset = sf.FunctionSet(lambda x: jnp.array([0.02 - x[2] ** 2 - x[3] ** 2]), 4, bounds=DI_BOX)  # (almost) at rest
    return s, backup, bset


def _di_filter(c=None, qp="daqp"):
    """The filter with the obstacle at c baked in (c None: the parametric one)."""
    s, backup, bset = _di_parts()
    if c is None:
        safety = sf.FunctionSet(lambda x, p: _obstacle(x, p["c"]), 4, bounds=DI_BOX)
        params = {"c": np.array([1.0, 1.0])}
    else:
        safety = sf.FunctionSet(lambda x: _obstacle(x, jnp.asarray(c)), 4, bounds=DI_BOX)
        params = None
    # (the rest set is not inside the safety set where the obstacle is: only the plumbing is tested here)
    return sf.ImplicitFilter(s, safety, backup, bset, T, DT, epsilon=EPS, qp=qp, params=params,
                             check_backup_set=False)


@pytest.fixture(scope="module")
def di_param():
    return _di_filter()


CENTRES = [np.array([1.0, 0.0]), np.array([0.9, -0.3]), np.array([0.6, -0.45])]
X0 = np.array([0.0, 0.0, 0.4, 0.1])


def test_params_change_every_call_one_compile_and_equal_a_fresh_filter(di_param, xla_compiles):
    """Obstacle centre changed on every call: one jit entry; outputs equal filters built with those centres."""
    outs = []
    di_param(X0, np.array([1.0, 0.0]), params={"c": CENTRES[0]})  # compiled once
    for c in CENTRES:
        with xla_compiles() as n:
            u, info = di_param(X0, np.array([1.0, 0.0]), params={"c": c})
        assert n[0] == 0  # a new value of p: no recompile
        fresh = _di_filter(c)
        u2, info2 = fresh(X0, np.array([1.0, 0.0]))
        np.testing.assert_allclose(u, u2, atol=1e-12)
        assert info.status == info2.status == 0 and info.h_min == pytest.approx(info2.h_min, abs=1e-12)
        outs.append((u, info.h_min))
    assert len({round(float(h), 9) for _, h in outs}) == len(CENTRES)  # the set really moved


def test_params_in_jax_path_and_step_under_jit(di_param, xla_compiles):
    """qpax (in JAX): filt.step(x, u, p) traced with p; equals the host path."""
    f = _di_filter(qp="qpax")
    step = jax.jit(f.step)
    step(jnp.asarray(X0), jnp.array([1.0, 0.0]), {"c": jnp.asarray(CENTRES[0])})  # compiled once
    for c in CENTRES:
        with xla_compiles() as n:
            u, info = step(jnp.asarray(X0), jnp.array([1.0, 0.0]), {"c": jnp.asarray(c)})
            jax.block_until_ready(u)
        assert n[0] == 0
        u_h, info_h = di_param(X0, np.array([1.0, 0.0]), params={"c": c})
        assert int(info.status) == info_h.status == 0
        np.testing.assert_allclose(np.asarray(u), u_h, atol=1e-6)


def test_simulate_with_moving_obstacle(di_param):
    """simulate(params=callable of t): an obstacle moving away slower than the command chases it; h_obs >= 0."""
    res = sf.simulate(di_param.system, di_param, [-1.0, 0.0, 0.5, 0.0], 1.5, 0.05, nominal=lambda t, x: [1.0, 0.0],
                      params=lambda t: {"c": np.array([0.6 + 0.2 * t, 0.05])})
    c = np.array([[0.6 + 0.2 * t, 0.05] for t in res.t])
    h_obs = np.sum((res.x[:, :2] - c) ** 2, axis=1) - 0.16
    assert not np.any(res.info.fell_back) and h_obs.min() >= -1e-6
    free = sf.simulate(di_param.system, None, [-1.0, 0.0, 0.5, 0.0], 1.5, 0.05, nominal=lambda t, x: [1.0, 0.0])
    assert (np.sum((free.x[:, :2] - c) ** 2, axis=1) - 0.16).min() < 0  # unfiltered, it hits the obstacle


def test_bad_params_are_refused_clearly(di_param):
    x, u = X0, np.array([0.0, 0.0])
    with pytest.raises(ValueError, match="params=p"):
        di_param(x, u)
    with pytest.raises(ValueError, match="structure"):
        di_param(x, u, params={"centre": np.zeros(2)})
    with pytest.raises(ValueError, match="shape"):
        di_param(x, u, params={"c": np.zeros(3)})
    with pytest.raises(ValueError, match="NaN"):
        di_param(x, u, params={"c": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="without params"):
        _di_filter(CENTRES[0])(x, u, params={"c": np.zeros(2)})
    s, backup, bset = _di_parts()
    with pytest.raises(ValueError, match="takes per-call parameters"):
        sf.ImplicitFilter(s, sf.FunctionSet(lambda x, p: _obstacle(x, p), 4, bounds=DI_BOX), backup, bset, T, DT)
    wrapped = sf.FaultTolerant(di_param)
    u_ft, info = wrapped(x, u, params={"c": np.zeros(3)})
    assert info.status == sf.FilterStatus.FAULT_INPUT and np.all(np.abs(u_ft) <= 1)


def test_nan_from_valid_params_gives_the_backup_law():
    """Finite params that make h NaN (an obstacle radius p["r"] < 0 under a sqrt): FALLBACK_NONFINITE, on the
    host route and the in-JAX active-set route."""
    s, backup, bset = _di_parts()
    h = lambda x, p: jnp.concatenate([_obstacle(x, p["c"])[:-1],  # noqa: E731
                                      jnp.atleast_1d(jnp.sum((x[:2] - p["c"]) ** 2) - jnp.sqrt(p["r"]) ** 2)])
    params = {"c": np.array([1.0, 0.0]), "r": np.float64(0.16)}
    for qp in ("daqp", "active_set"):
        f = sf.ImplicitFilter(s, sf.FunctionSet(h, 4, bounds=DI_BOX), backup, bset, T, DT, epsilon=EPS, qp=qp,
                              params=params, check_backup_set=False)
        u, info = f(X0, np.array([1.0, 0.0]), params=params)
        assert info.status == 0, qp
        u, info = f(X0, np.array([1.0, 0.0]), params={"c": params["c"], "r": np.float64(-0.16)})
        assert info.status == sf.FilterStatus.FALLBACK_NONFINITE and info.fell_back, qp
        np.testing.assert_allclose(u, info.u_backup, atol=1e-12)


# ----------------------------------------------------------------------------- parameters in the dynamics, range
def _pendulum_param(**kw):
    """theta'' = a sin(theta) + u with the gravity term a a parameter; the backup law uses a too."""
    s = sf.ControlAffine(lambda x, p: jnp.array([x[1], p["a"] * jnp.sin(x[0])]), lambda x: jnp.array([[0.0], [1.0]]),
                         [-1.5], [1.5], n=2)
    law = sf.SaturatedBackup(lambda x, p: jnp.array([-(p["a"] + 2.0) * x[0] - 3.0 * x[1]]), s.u_min, s.u_max)
    bset = sf.Ellipsoid(np.array([[2.0, 0.5], [0.5, 1.0]]), 0.05)
    return sf.ImplicitFilter(s, sf.Box([-np.pi, -np.pi], [np.pi, np.pi]), law, bset, 2.0, DT,
                             params={"a": np.float64(1.0)}, **kw)


def test_params_reach_dynamics_and_backup_law():
    f = _pendulum_param()
    x, ud = np.array([0.6, 0.8]), np.array([1.5])
    outs = {a: f(x, ud, params={"a": a}) for a in (0.8, 1.0, 1.2)}
    assert len({round(float(i.h_min), 9) for _, i in outs.values()}) == 3
    # the backup input u_b(x) = sat(-(a + 2) theta - 3 theta_dot) carries a
    for a, (_, info) in outs.items():
        raw = -(a + 2.0) * x[0] - 3.0 * x[1]
        assert info.u_backup[0] == pytest.approx(float(sf.smooth_saturation(raw, -1.5, 1.5)), abs=1e-12)


def test_param_range_margins_cover_the_range_and_calls_outside_are_refused():
    f0 = _pendulum_param()
    f = _pendulum_param(param_range=({"a": 0.8}, {"a": 1.2}))
    # Theorem 1 margins over the range are at least those of the example alone (the rate grows with a)
    assert np.all(f.epsilon >= f0.epsilon - 1e-15) and np.any(f.epsilon > f0.epsilon)
    f(np.array([0.1, 0.0]), np.array([0.0]), params={"a": 1.1})
    with pytest.raises(ValueError, match="param_range"):
        f(np.array([0.1, 0.0]), np.array([0.0]), params={"a": 1.3})
    with pytest.raises(ValueError, match="outside param_range"):
        _pendulum_param(param_range=({"a": 1.1}, {"a": 1.2}))


# ----------------------------------------------------------------------------- time as a state
def test_time_varying_set_with_time_as_a_state(pend):
    """theta <= c(t), a bound that tightens in time; t' = 1 (eq. (51)); backup set on (theta, theta_dot) only."""
    s = pend.system.with_time()
    assert s.n == 3 and float(s.f(jnp.array([0.3, 0.0, 5.0]))[2]) == 1.0

    def h(z):  # |theta_dot| <= pi, -pi <= theta <= 0.8 - 0.2 sin(t) (the backup set reaches theta = 0.42)
        return jnp.array([z[0] + np.pi, 0.8 - 0.2 * jnp.sin(z[2]) - z[0], np.pi - z[1], z[1] + np.pi])

    safety = sf.FunctionSet(h, 3, bounds=([-np.pi, -np.pi, 0.0], [1.0, np.pi, 20.0]))
    backup = lambda z: pend.backup(z[:2])  # noqa: E731  (already smooth and into U)
    bset = pend.backup_set.on([0, 1], 3)
    dom = safety.bounds()
    f = sf.ImplicitFilter(s, safety, backup, bset, 2.0, DT, domain=dom)
    static = sf.ImplicitFilter(s, sf.FunctionSet(lambda z: h(z.at[2].set(0.0)), 3, bounds=dom),
                               backup, bset, 2.0, DT, domain=dom)
    # the margin of the time-varying face includes its dh/dt = -0.2 cos(t): larger than the static one's
    assert f.margins.rate[1] > static.margins.rate[1] + 0.1
    res = sf.simulate(s, f, [0.5, 0.0, 0.0], 8.0, 0.02, nominal=lambda t, x: [1.5])
    c = 0.8 - 0.2 * np.sin(res.x[:, 2])
    assert np.all(res.x[:, 0] <= c + 1e-6) and np.mean(res.info.fell_back) < 0.2  # (backup steps are safe too)
    assert np.max(c - res.x[:, 0]) > 0.1 and np.min(c - res.x[:, 0]) < 0.05  # it rode the moving bound


def test_embedded_set():
    e = sf.Box([-1.0, 0.0], [1.0, 2.0]).on([2, 0], 3)
    x = jnp.array([1.5, 9.0, 0.5])
    np.testing.assert_allclose(np.asarray(e.h(x)), [1.5, 1.5, 0.5, 0.5])
    lo, hi = e.bounds()
    np.testing.assert_array_equal(lo, [0.0, -np.inf, -1.0])
    np.testing.assert_array_equal(hi, [2.0, np.inf, 1.0])
    C, d = e.affine()
    np.testing.assert_allclose(C @ np.asarray(x) + d, np.asarray(e.h(x)))
    with pytest.raises(ValueError, match="coords"):
        sf.Box([0.0], [1.0]).on([3], 3)


# ----------------------------------------------------------------------------- rollout strategies
def _interval(filt, x, p=None):
    asm = filt._assemble(jnp.asarray(x), jnp.zeros(1), p)
    return float(asm.l[0]), float(-asm.l[1])


def test_disturbance_vertices_take_the_worst_vertex(pend):
    """The interval of a vertex filter is the intersection of the filters' on each shifted system."""
    d = np.array([[0.0, 0.05], [0.0, -0.05]])
    kw = dict(epsilon=1e-3, check_backup_set=False)
    f = sf.ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 2.0, DT,
                          rollout=sf.DisturbanceVertices(d), **kw)
    parts = [sf.ImplicitFilter(pend.system._replace(f=lambda x, dj=dj: pend.system.f(x) + dj), pend.safety,
                               pend.backup, pend.backup_set, 2.0, DT, **kw) for dj in d]
    rows = sf.ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 2.0, DT, qp="daqp",
                             rollout=sf.DisturbanceVertices(d), **kw)
    assert rows.num_constraint_rows == 2 * f.problem.samples()[0].safety.num_constraints * 201 + 2
    for x in ([0.5, 0.5], [-1.0, 1.2], [1.2, -0.3]):
        lo, hi = _interval(f, x)
        (lo0, hi0), (lo1, hi1) = (_interval(p, x) for p in parts)
        assert lo == pytest.approx(max(lo0, lo1), abs=1e-12) and hi == pytest.approx(min(hi0, hi1), abs=1e-12)
        for ud in (-1.5, 0.0, 1.5):  # the rows path (all vertices' rows, DAQP) answers the same
            u, info = f(np.array(x), np.array([ud]))
            u2, info2 = rows(np.array(x), np.array([ud]))
            assert info.status == info2.status
            if info.status == 0:
                assert u[0] == pytest.approx(u2[0], abs=1e-6)


def test_disturbance_vertices_nan_gives_the_backup_law(pend):
    """NaN in h beyond theta = 1 on the vertex route (fold and rows): FALLBACK_NONFINITE where a vertex's
    rollout reaches it."""
    safety = sf.FunctionSet(lambda x: jnp.where(x[0] > 1.0, jnp.nan, pend.safety.h(x)), 2,
                            bounds=pend.safety.bounds())
    for qp in ("auto", "daqp"):
        f = sf.ImplicitFilter(pend.system, safety, pend.backup, pend.backup_set, 2.0, DT, qp=qp, epsilon=1e-3,
                              check_backup_set=False, rollout=sf.DisturbanceVertices([[0.0, 0.3], [0.0, -0.3]]))
        u, info = f(np.array([0.9, 0.5]), np.array([1.5]))
        assert info.status == sf.FilterStatus.FALLBACK_NONFINITE, qp
        np.testing.assert_allclose(u, info.u_backup, atol=1e-12)


def test_exact_closed_loop_matches_and_a_wrong_one_is_refused(pend):
    K = np.array([3.0, 3.0])

    def f_cl(x):
        u = sf.smooth_saturation(-jnp.sum(K * x), -1.5, 1.5)
        return jnp.array([x[1], jnp.sin(x[0]) + u])

    f = pend.filter(2.0, DT, rollout=sf.ExactClosedLoop(f_cl))
    g = pend.filter(2.0, DT)
    for x in ([0.5, 0.5], [-1.0, 1.2]):
        u1, i1 = f(np.array(x), np.array([1.0]))
        u2, i2 = g(np.array(x), np.array([1.0]))
        assert u1[0] == pytest.approx(u2[0], abs=1e-12) and i1.h_min == pytest.approx(i2.h_min, abs=1e-12)
    with pytest.raises(ValueError, match="differs from f \\+ g u_b"):
        pend.filter(2.0, DT, rollout=sf.ExactClosedLoop(lambda x: 1.01 * f_cl(x)))
    with pytest.raises(ValueError, match="disturbance vertices"):
        sf.FiniteTimeFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 2.0, DT,
                            rollout=sf.DisturbanceVertices(np.zeros((1, 2))))


# ----------------------------------------------------------------------------- one info contract
def test_every_filter_reports_the_same_info_record(pend):
    x, ud = np.array([0.5, 0.2]), np.array([1.0])
    filters = {
        "implicit": pend.filter(2.0, DT),
        "explicit": sf.ExplicitCBFFilter(pend.system, pend.safety),
        "relaxed_cbf": sf.RelaxedCBFFilter(pend.system, pend.safety),
        "blending": sf.BlendingFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 2.0, DT),
        "finite_time": sf.FiniteTimeFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 2.0, DT,
                                           check_backup_set=False),
    }
    extras = {"implicit": tuple, "explicit": tuple, "relaxed_cbf": sf.RelaxedCBFExtra,
              "blending": sf.BlendingExtra, "finite_time": sf.FiniteTimeExtra}
    for name, f in filters.items():
        u, info = f(x, ud)
        assert type(info) is FilterInfo, name
        assert isinstance(info.extra, extras[name]), name
        assert info.slack == 0.0 and not info.fell_back, name  # slack: only a relaxation, none here
    assert 0.0 <= filters["blending"](x, ud)[1].extra.weight <= 1.0
