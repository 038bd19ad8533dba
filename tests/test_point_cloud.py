"""Point-cloud safety sets and the reduced-row implicit filter (issue #12: thousands of barrier components).

A 3-input point mass in a tunnel whose wall is a point cloud (eq. (65)). The
filter keeps one row per constraint time (``rows_per_step``), solves the QP on
those, and verifies the answer against every point at every constraint time;
these tests check it against DAQP on all rows, its growth and fallback, per-call
clouds, injected faults, the Theorem 1 margin, the blending filter and closed loops.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.analysis import sample_set, sbi_value_fn
from safefilter.filters import FilterStatus
from safefilter.flow import integrate
from safefilter.qp import QPBackend, QPResult, QPStatus

R, TUNNEL, U_MAX, ALPHA, T, DT = 0.2, 1.0, 3.0, 20.0, 0.5, 0.02
LO = np.r_[-4.0, -1.5, -1.5, -3.0, -3.0, -3.0]
HI = -LO
OK = int(FilterStatus.OK)


def _system():
    return sf.ControlAffine(lambda x: jnp.concatenate([x[3:], jnp.zeros(3)]),
                            lambda x: jnp.concatenate([jnp.zeros((3, 3)), jnp.eye(3)]),
                            -U_MAX * np.ones(3), U_MAX * np.ones(3), n=6)


def _points(n=150, seed=0):
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.c_[rng.uniform(-3, 3, n), TUNNEL * np.cos(phi), TUNNEL * np.sin(phi)]


BACKUP_SET = sf.FunctionSet(lambda x: jnp.array([0.04 - jnp.sum(x[3:] ** 2)]), 6, bounds=(LO, HI))


def _filter(points=None, example=None, **kw):
    """A 6-state, 3-input filter; points=None: the cloud is a per-call parameter (example: _points())."""
    s = _system()
    cloud = sf.PointCloud(lambda p: p if points is None else points, R, range(3), 6, bounds=(LO, HI))
    if points is not None:
        cloud = sf.PointCloud(points, R, range(3), 6, bounds=(LO, HI))
    safety = cloud & sf.Box(-3.0 * np.ones(3), 3.0 * np.ones(3)).on(range(3, 6), 6)
    extra = {} if points is not None else {"params": _points() if example is None else example}
    return sf.ImplicitFilter(s, safety, sf.saturate(lambda x: -4.0 * x[3:], s), BACKUP_SET, T, DT, alpha=ALPHA,
                             check_backup_set=False, **extra, **kw)


def _states(count, seed=1):
    """States near the wall moving towards it, commands pushing further: the QP is active on many."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, count)
    rad = rng.uniform(0.2, 0.6, count)
    pos = np.c_[rng.uniform(-1.5, 1.5, count), rad * np.cos(phi), rad * np.sin(phi)]
    out = np.c_[np.zeros(count), np.cos(phi), np.sin(phi)]
    vel = rng.uniform(0.2, 1.5, count)[:, None] * out + rng.uniform(-0.5, 0.5, (count, 3))
    return np.c_[pos, vel], U_MAX * out + rng.uniform(-1, 1, (count, 3))


@pytest.fixture(scope="module")
def reduced():
    return _filter()


@pytest.fixture(scope="module")
def full():
    return _filter(rows_per_step=None, qp="daqp")


@pytest.fixture(scope="module")
def corner():
    """(reduced, the same without growth rounds, DAQP on all rows) for the corner cloud as per-call points."""
    return (_filter(example=_corner()), _filter(example=_corner(), working_set_rounds=0),
            _filter(example=_corner(), rows_per_step=None, qp="daqp"))


# --------------------------------------------------------------------------- the set
def test_point_cloud_values_and_derivatives_match_autodiff():
    pts = _points(40)
    cloud = sf.PointCloud(pts, R, [0, 1, 2], 6)
    ref = sf.FunctionSet(lambda x: jnp.sum((x[:3] - pts) ** 2, axis=1) - R ** 2, 6)
    rng = np.random.default_rng(3)
    X, W = jnp.asarray(rng.normal(size=(7, 6))), jnp.asarray(rng.normal(size=(7, 6)))
    for x in X:
        np.testing.assert_allclose(cloud.h(x), ref.h(x), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(cloud.jacobian(x), jax.jacfwd(ref.h)(x), rtol=1e-12, atol=1e-12)
        idx = jnp.array([5, 0, 39])
        h, J = cloud.components(x, idx)
        np.testing.assert_allclose(h, ref.h(x)[idx], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(J, jax.jacfwd(ref.h)(x)[idx], rtol=1e-12, atol=1e-12)
    h, dh = cloud.rates(X, W)  # components first: (N, B)
    h_ref, dh_ref = ref.rates(X, W)
    assert h.shape == (40, 7)
    np.testing.assert_allclose(h, h_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(dh, dh_ref, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(cloud.h_batch(X), h_ref, rtol=1e-10, atol=1e-10)
    # intersections and embeddings pick the components of their parts
    box = sf.Box(-np.ones(3), np.ones(3)).on([3, 4, 5], 6)
    both = cloud & box
    idx = jnp.array([3, 41, 45])  # a point, then two box rows
    h, J = both.components(X[0], idx)
    np.testing.assert_allclose(h, both.h(X[0])[idx], atol=1e-12)
    np.testing.assert_allclose(J, both.jacobian(X[0])[idx], atol=1e-12)
    np.testing.assert_allclose(both.rates(X, W)[1], jax.vmap(lambda x, w: jax.jvp(both.h, (x,), (w,))[1],
                                                             out_axes=1)(X, W), atol=1e-10)


def test_point_cloud_bad_input_is_refused():
    with pytest.raises(ValueError, match="shape"):
        sf.PointCloud(np.zeros((4, 2)), R, [0, 1, 2], 6)
    with pytest.raises(ValueError, match="finite"):
        sf.PointCloud(np.full((4, 3), np.nan), R, [0, 1, 2], 6)
    with pytest.raises(ValueError, match="coords"):
        sf.PointCloud(np.zeros((4, 3)), R, [0, 1, 7], 6)
    with pytest.raises(ValueError, match="radius"):
        sf.PointCloud(np.zeros((4, 3)), -1.0, [0, 1, 2], 6)
    per_call = sf.PointCloud(lambda p: p, R, [0, 1, 2], 6)
    with pytest.raises(TypeError, match="bind"):
        per_call.num_constraints
    f = _filter()
    with pytest.raises(ValueError, match="shape"):  # a cloud of another size: the compiled call has a fixed N
        f(np.zeros(6), np.zeros(3), params=_points(20))
    with pytest.raises(ValueError):
        f(np.zeros(6), np.zeros(3), params=np.full((150, 3), np.nan))


def test_cloud_margin_inflates_the_radius_by_half_the_distance_between_constraint_times(reduced):
    """eps = 2 r delta + delta^2, delta = (sampled x 1.2) sup |p'| eta / 2, for every point; the box keeps its own."""
    eta = reduced.stride * DT
    X = sample_set(reduced.problem.bind(_points()).safety, 20000, seed=0)
    v = 1.2 * np.max(np.linalg.norm(X[:, 3:], axis=1))  # the backup law does not change p' = v at the state
    delta = v * eta / 2
    eps = reduced.epsilon
    np.testing.assert_allclose(eps[:150], 2 * R * delta + delta ** 2, rtol=1e-9)
    assert np.all(eps[150:] != eps[0])
    assert "150 values" not in str(reduced.margins) or "in [" in str(reduced.margins)


# --------------------------------------------------------------------------- the filter
def test_reduced_rows_agree_with_daqp_on_every_row(reduced, full):
    assert reduced.rows_per_step == 1 and full.rows_per_step is None
    assert reduced.num_constraint_rows == (150 + 6) * (int(round(T / DT)) + 1) + 1
    X, U = _states(80)
    pts = _points()
    rounds, moved = [], 0
    for x, ud in zip(X, U):
        (u, info), (u_ref, info_ref) = reduced(x, ud, params=pts), full(x, ud, params=pts)
        assert info.status == info_ref.status
        np.testing.assert_allclose(u, u_ref, atol=1e-6)
        assert info.extra.converged
        rounds.append(int(info.extra.rounds))
        moved += info.status == OK and np.abs(u - ud).max() > 1e-6
    assert moved >= 12  # the QP was active, not only the box-clipped target
    assert max(rounds) >= 1


def _corner():
    """Two perpendicular walls of points (y = 0.6, z = 1): the kept rows (one per time) can miss one wall."""
    g = np.linspace(-1.0, 1.0, 9)
    return np.r_[[[a, 0.6, b] for a in g for b in g], [[a, b, 1.0] for a in g for b in g]]


CORNER_CASES = [(np.r_[0.287, 0.083, 0.02, -0.312, 1.009, 0.293], np.r_[0.155, 1.807, 2.887]),
                (np.r_[0.26, 0.145, 0.524, 0.397, 0.875, 0.06], np.r_[0.423, 1.707, 2.478])]


def test_growth_finds_the_wall_the_first_working_set_missed(corner):
    pts, (f, _, full) = _corner(), corner
    for x, ud in CORNER_CASES:
        (u, info), (u_ref, info_ref) = f(x, ud, params=pts), full(x, ud, params=pts)
        assert info.status == info_ref.status == OK
        assert info.extra.rounds >= 2 and info.extra.converged  # the first answer violated the other wall
        np.testing.assert_allclose(u, u_ref, atol=1e-6)


def test_an_unverified_answer_is_never_used(corner):
    """Without growth rounds, answers that violate a dropped point are rejected (FALLBACK_SOLVER)."""
    pts, (f3, f0, _) = _corner(), corner
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.3, 0.3, 40), rng.uniform(-0.3, 0.35, 40), rng.uniform(-0.3, 0.7, 40),
              rng.uniform(-0.5, 0.5, 40), rng.uniform(0, 1.5, (40, 2))]
    U = np.c_[rng.uniform(-1, 1, 40), rng.uniform(0, 3, (40, 2))]
    X, U = np.r_[[c[0] for c in CORNER_CASES], X], np.r_[[c[1] for c in CORNER_CASES], U]
    rejected = 0
    for x, ud in zip(X, U):
        (u0, i0), (u3, i3) = f0(x, ud, params=pts), f3(x, ud, params=pts)
        if int(i3.extra.rounds) >= 2:  # the full loop needed a second QP: without it, no answer
            assert i0.status == int(FilterStatus.FALLBACK_SOLVER) and not i0.extra.converged
            np.testing.assert_allclose(u0, i0.u_backup, atol=1e-12)
            rejected += 1
        else:
            np.testing.assert_allclose(u0, u3, atol=1e-9)
    assert rejected >= len(CORNER_CASES)


class _WrongSolver(QPBackend):
    """Claims SOLVED for the box-clipped target: wrong whenever a row is active."""

    name, in_jax = "jax-wrong", True

    def solve(self, H, c, A, l, lb, ub):
        return QPResult(jnp.clip(-c / jnp.diag(H), lb, ub), jnp.int32(QPStatus.SOLVED), jnp.int32(1))


def test_faults_on_the_reduced_path(reduced):
    pts = _points()
    X, U = _states(60)
    wrong = _filter(qp=_WrongSolver())
    assert wrong.rows_per_step == 1
    seen = 0
    for x, ud in zip(X, U):
        u, info = wrong(x, ud, params=pts)
        u_ok, info_ok = reduced(x, ud, params=pts)
        if info_ok.status == OK and np.abs(u_ok - np.clip(ud, -U_MAX, U_MAX)).max() > 1e-6:  # a row was active
            assert info.status == int(FilterStatus.FALLBACK_SOLVER)
            np.testing.assert_allclose(u, info.u_backup, atol=1e-12)
            seen += 1
    assert seen >= 5
    # a NaN in the model along the rollout: the backup law, reported
    s = _system()
    nan_f = sf.ControlAffine(lambda x: jnp.where(x[0] > 1.0, jnp.nan, 1.0) * s.f(x), s.g, s.u_min, s.u_max, n=6)
    safety = reduced.problem.safety
    with pytest.warns(UserWarning, match="does not cover"):  # margins sampled where the model is finite
        bad = sf.ImplicitFilter(nan_f, safety, sf.saturate(lambda x: -4.0 * x[3:], s), BACKUP_SET, T, DT,
                                alpha=ALPHA, check_backup_set=False, params=pts,
                                domain=(np.r_[-4, LO[1:]], np.r_[0.9, HI[1:]]))
    u, info = bad(np.r_[0.9, 0, 0, 2.0, 0, 0], np.zeros(3), params=pts)  # reaches x > 1 within T
    assert info.status == int(FilterStatus.FALLBACK_NONFINITE) and np.all(np.isfinite(u))
    u, info = bad(np.r_[-1.0, 0, 0, 0.0, 0, 0], np.zeros(3), params=pts)
    assert info.status == OK


def test_a_new_cloud_every_call_without_recompiling(corner, xla_compiles):
    f, _, full = corner
    x, ud = np.r_[0.0, 0.0, 0.0, 0.0, 1.0, 0.0], np.r_[0.0, 3.0, 0.0]  # towards the wall y = 0.6 (+ shift)
    outs = []
    f(x, ud, params=_corner())
    for shift in (0.0, 0.1, 0.2):
        pts = _corner() + np.r_[0.0, shift, 0.0]
        with xla_compiles() as n:
            u, info = f(x, ud, params=pts)
        assert n[0] == 0
        u_ref, info_ref = full(x, ud, params=pts)
        np.testing.assert_allclose(u, u_ref, atol=1e-6)
        assert info.status == info_ref.status
        outs.append(u)
    fixed = _filter(points=pts)  # a cloud fixed at construction gives the same answer
    np.testing.assert_allclose(fixed(x, ud)[0], outs[-1], atol=1e-9)
    assert np.abs(outs[0] - outs[2]).max() > 1e-3


def test_options_are_checked():
    with pytest.raises(ValueError, match="rows_per_step"):
        _filter(rows_per_step=0)
    with pytest.raises(ValueError, match="in-JAX"):
        _filter(rows_per_step=2, qp="daqp")
    with pytest.raises(ValueError, match="relax"):
        _filter(rows_per_step=2, relax=10.0)
    assert _filter(relax=10.0).rows_per_step is None  # relaxed: all rows (materialised), still exact


def test_closed_loop_in_the_tunnel_never_touches_a_point(reduced):
    """Full thrust into the wall, then bang-bang across it, 3 s: every point stays r away at every step."""
    pts = _points()
    s = reduced.system

    def nominal(t, x):
        return np.r_[0.3, U_MAX * np.sign(np.sin(3.0 * t)), U_MAX]

    res = sf.simulate(s, reduced, np.r_[-1.5, 0.0, 0.0, 0.5, 0.0, 0.0], 3.0, 0.01, nominal=nominal, params=pts)
    d = np.linalg.norm(res.x[:, None, :3] - pts[None], axis=2).min()
    assert d >= R - 1e-6
    unfiltered = integrate(lambda x: s.f(x) + s.g(x) @ jnp.array([0.3, 0.0, U_MAX]), jnp.r_[-1.5, 0, 0, 0.5, 0, 0],
                           0.01, 300)
    assert np.linalg.norm(np.asarray(unfiltered)[:, None, :3] - pts[None], axis=2).min() < R  # it would hit


def test_batched_and_blending_with_a_cloud(reduced):
    pts = _points()
    X, U = _states(4)
    res = sf.simulate_batch(reduced.system, reduced, X, np.repeat(U[:, None], 20, axis=1), 0.01, params=pts)
    assert np.all(np.isfinite(res.x))
    for x, ud in zip(X, U):  # vmapped steps give the single call's answer
        u = reduced(x, ud, params=pts)[0]
        np.testing.assert_allclose(res.u[list(map(tuple, X)).index(tuple(x)), 0], u, atol=1e-9)
    # the blending filter's h over the rollout, evaluated after the loop, equals the brute-force minimum
    s = reduced.system
    safety = reduced.problem.bind(pts).safety
    f_cl = s.closed_loop(sf.saturate(lambda x: -4.0 * x[3:], s))
    values = sbi_value_fn(f_cl, safety, BACKUP_SET, DT, int(round(T / DT)))
    for x in X:
        traj = np.asarray(integrate(f_cl, jnp.asarray(x), DT, int(round(T / DT))))
        np.testing.assert_allclose(values(jnp.asarray(x))[0], np.min(np.asarray(jax.vmap(safety.h)(traj))),
                                   rtol=1e-10, atol=1e-10)
    blend = sf.BlendingFilter(s, reduced.problem.safety, sf.saturate(lambda x: -4.0 * x[3:], s), BACKUP_SET, T, DT,
                              params=pts, check_backup_set=False)
    u, info = blend(X[0], U[0], params=pts)
    assert info.status == OK and np.all(np.isfinite(u))


def test_disturbance_vertices_on_the_reduced_path():
    """Rollouts under +-w on the accelerations (through E = [0; I]): every vertex's components are verified."""
    E = lambda x: jnp.concatenate([jnp.zeros((3, 3)), jnp.eye(3)])  # noqa: E731
    w = np.array([[0.05, 0.05, 0.05], [-0.05, -0.05, -0.05]])
    f = _filter(rollout=sf.DisturbanceVertices(w, matrix=E))
    g = _filter(rollout=sf.DisturbanceVertices(w, matrix=E), rows_per_step=None, qp="daqp")
    assert f.rows_per_step == 1 and f.num_constraint_rows == 2 * ((150 + 6) * 26 + 1)
    X, U = _states(20)
    pts, moved = _points(), 0
    for x, ud in zip(X, U):
        (u, info), (u_ref, info_ref) = f(x, ud, params=pts), g(x, ud, params=pts)
        assert info.status == info_ref.status
        np.testing.assert_allclose(u, u_ref, atol=1e-6)
        moved += info.status == OK and np.abs(u - ud).max() > 1e-6
    assert moved >= 3
