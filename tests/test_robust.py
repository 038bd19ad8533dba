"""Robust filters from a declared disturbance bound (safefilter.robust, issue #18)."""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safefilter import robust
from safefilter.apps import pendulum
from safefilter.filters import ImplicitFilter
from safefilter.flow import integrate

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def pend():
    return pendulum.make()


def test_parameter_bound_is_the_exact_max_for_an_affine_model(pend):
    b = robust.parameter_bound(pendulum.plant, pend.system, [0.9, 0.9], [1.1, 1.1], backup=pend.backup,
                               interior=2)
    X = np.random.default_rng(0).uniform(-np.pi, np.pi, (64, 2))
    W = np.asarray(jax.vmap(b.w)(jnp.asarray(X)))
    # theta'' = a sin(theta) + b u: |(a-1) sin + (b-1) u| <= 0.1 |sin| + 0.1 |u|, u over |u| <= 1.5
    np.testing.assert_allclose(W[:, 0], 0.0, atol=1e-15)
    np.testing.assert_allclose(W[:, 1], 0.1 * np.abs(np.sin(X[:, 0])) + 0.15, rtol=1e-12)
    Wb = np.asarray(jax.vmap(b.w_backup)(jnp.asarray(X)))
    ub = np.asarray(jax.vmap(pend.backup)(jnp.asarray(X)))[:, 0]
    np.testing.assert_allclose(Wb[:, 1], 0.1 * np.abs(np.sin(X[:, 0])) + 0.1 * np.abs(ub), rtol=1e-12)
    assert "exact" in b.how


def test_bad_bounds_are_refused(pend):
    with pytest.raises(ValueError, match="finite"):
        robust.DisturbanceBound([0.1, -1.0])
    with pytest.raises(ValueError, match="lower <= upper"):
        robust.parameter_bound(pendulum.plant, pend.system, [1.1, 1.0], [0.9, 1.0])
    with pytest.raises(ValueError, match="positive entry"):
        robust.additive_vertices([0.0, 0.0])


def test_vertices_are_the_plant_at_the_corners(pend):
    ro = robust.parameter_vertices(pendulum.plant, pend.system, pend.backup, [0.9, 0.95], [1.1, 1.05])
    fields = robust.vertex_fields(pend.system, pend.backup, ro)
    assert len(fields) == 4
    x = jnp.array([0.7, -0.3])
    got = np.array([np.asarray(f(x)) for f in fields])
    corners = [(0.9, 0.95), (0.9, 1.05), (1.1, 0.95), (1.1, 1.05)]
    want = np.array([np.asarray(pendulum.plant(x, pend.backup(x), jnp.array(c))) for c in corners])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    add = robust.additive_vertices([0.0, 0.2])
    np.testing.assert_array_equal(add.vertices, [[0.0, -0.2], [0.0, 0.2]])


def test_deviation_bound_covers_disturbed_rollouts(pend):
    """Switching disturbances |d| <= w on theta'': the true deviation stays under delta (up to the bound's
    interval-end quadrature)."""
    w = np.array([0.0, 0.02])
    b = robust.DisturbanceBound(w)
    X0 = np.array([[0.3, 0.2], [-0.5, 0.4], [0.8, -1.0]])
    T, dt, K = 1.0, 0.01, 100
    dev = robust.deviation(pend.system, pend.backup, b, X0, T, dt, safety=pend.safety, coarse=20)
    assert dev.delta.shape == (3, K + 1, 2) and np.all(np.isfinite(dev.delta))
    f_cl = pend.system.closed_loop(pend.backup)
    signs = np.random.default_rng(1).choice([-1.0, 1.0], (8, 5))
    signs = np.concatenate([signs, [[1.0] * 5, [-1.0] * 5]])  # and the constant extremes

    @jax.jit
    def gap(x0, sig):
        nominal = integrate(f_cl, x0, dt, K, "rk4")

        def body(x, s):
            x = integrate(lambda y: f_cl(y) + jnp.asarray(w) * s, x, dt, 1, "rk4")[-1]
            return x, x

        _, xs = jax.lax.scan(body, x0, jnp.repeat(sig, K // 5))
        return jnp.abs(xs - nominal[1:])

    for i, x0 in enumerate(X0):
        worst = np.max(np.asarray(jax.vmap(lambda s: gap(jnp.asarray(x0), s))(jnp.asarray(signs))), axis=0)
        assert np.all(worst <= dev.delta[i, 1:] + 1e-12)
        assert np.max(worst) > 0.2 * np.max(dev.delta[i])  # and not uselessly loose


def test_robust_backup_set_shrinks_until_every_vertex_points_inwards(pend):
    ro = robust.parameter_vertices(pendulum.plant, pend.system, pend.backup, [0.9, 0.9], [1.1, 1.1])
    assert robust.check_vertex_invariance(pend.system, pend.backup, ro, pend.backup_set) > 0  # nominal set fails
    bs = robust.robust_backup_set(pend.system, pend.backup, None, pend.backup_set, rollout=ro)
    assert bs.level < pend.backup_set.level
    assert robust.check_vertex_invariance(pend.system, pend.backup, ro, bs) <= 0


def test_tightening_profile_seam(pend):
    # rows as printed: a constant profile then equals a larger eps (with the default 'shifted' rows eps is
    # 0 at t_0 and doubled at t_1 while the profile is added unchanged at every time)
    kw = dict(horizon=1.0, dt=0.05, check_backup_set=False, initial_rows="paper")
    nom = ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, **kw)
    K = nom.steps + 1
    same = ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, tightening_profile=np.zeros((K, 4)),
                          **kw)
    x, ud = np.array([1.5, 1.0]), np.array([1.5])
    assert np.allclose(nom(x, ud)[0], same(x, ud)[0])
    shift = np.array([0.0, 0.4, 0.0, 0.4])  # both theta_dot faces
    tight = ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set,
                           tightening_profile=np.tile(shift, (K, 1)), **kw)
    # a constant profile is the same as a larger eps (the seam adds to eps at every constraint time)
    moved = ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, epsilon=nom.epsilon + shift, **kw)
    X = np.random.default_rng(4).uniform(-2.5, 2.5, (40, 2))
    u_nom, u_tight, u_moved = (np.array([f(z, ud)[0][0] for z in X]) for f in (nom, tight, moved))
    np.testing.assert_allclose(u_tight, u_moved, atol=1e-12)
    assert np.any(np.abs(u_tight - u_nom) > 1e-3)
    # a profile that varies along the trajectory: only the last constraint times tightened
    late = np.zeros((K, 4))
    late[K // 2:] = 0.4
    u_late = np.array([ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set,
                                      tightening_profile=late, **kw)(z, ud)[0][0] for z in X[:10]])
    assert np.all(np.isfinite(u_late))
    prof = late
    with pytest.raises(ValueError, match="shape"):
        ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, tightening_profile=np.zeros((3, 4)),
                       **kw)
    with pytest.raises(ValueError, match=">= 0"):
        ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, tightening_profile=-prof, **kw)


def test_robust_filter_keeps_every_corner_plant_safe(pend):
    """From states of the robust SBI, the filtered loop of each corner plant under u_des = +-u_max stays safe."""
    lo, hi = [0.9, 0.9], [1.1, 1.1]
    bound = robust.parameter_bound(pendulum.plant, pend.system, lo, hi, backup=pend.backup, interior=2)
    ro = robust.parameter_vertices(pendulum.plant, pend.system, pend.backup, lo, hi)
    filt = robust.robust_filter(pend.system, pend.safety, pend.backup, pend.backup_set, bound, 2.0, 0.05,
                                rollout=ro)
    assert "robustly invariant" in str(filt.robust) and filt.robust.level < filt.robust.nominal_level
    sbi = robust.RobustSBI(pend.system, pend.safety, pend.backup, filt.backup_set, ro, 2.0, 0.05,
                           eps=float(np.max(filt.epsilon)))
    X = np.random.default_rng(2).uniform(-np.pi, np.pi, (400, 2))
    v = sbi(X)
    starts = X[v > 0.05][:3]
    assert len(starts) == 3
    min_h = _corner_loop_min_h(filt, pend)

    for x0 in starts:
        for th in ([0.9, 0.9], [1.1, 0.9], [0.9, 1.1]):
            for ud in (1.5, -1.5):
                assert float(min_h(jnp.asarray(x0), jnp.asarray(th), jnp.array([ud]))) >= -1e-9


def test_robust_sbi_shrinks_with_the_bound(pend):
    X = np.random.default_rng(3).uniform(-np.pi, np.pi, (600, 2))
    area = []
    for w in (0.01, 0.05):
        ro = robust.additive_vertices([0.0, w])
        bs = robust.robust_backup_set(pend.system, pend.backup, None, pend.backup_set, rollout=ro)
        area.append(np.mean(robust.RobustSBI(pend.system, pend.safety, pend.backup, bs, ro, 2.0, 0.05)(X) >= 0))
    assert 0 < area[1] < area[0]


def test_verify_robust_needs_a_bound():
    from safefilter.verify.cli import check_verify_args

    args = argparse.Namespace(app="pendulum", horizon=None, interpolate=1, dt=None, duration=2.0,
                              adversaries="max", trials=4, robust=True, mismatch=0.0, disturbance=0.0)
    with pytest.raises(argparse.ArgumentTypeError, match="declared bound"):
        check_verify_args(args)


def test_deviation_tightened_filter_for_a_small_bound(pend):
    """Route 2: the per-time tightening from the deviation bound, a fixed point on sampled states."""
    b = robust.DisturbanceBound([0.0, 0.005])
    filt = robust.tightened_filter(pend.system, pend.safety, pend.backup, pend.backup_set, b, 1.0, 0.05, samples=400)
    t = filt.robust
    assert t.profile.shape == (21, 4) and np.all(t.profile >= 0) and np.max(t.profile) > 0
    assert 0 < t.members <= t.nominal_members
    assert filt.backup_set.level < pend.backup_set.level  # the terminal deviation eats into S_b
    u, info = filt(np.array([0.2, 0.1]), np.array([1.5]))
    assert np.all(np.isfinite(u)) and abs(u[0]) <= 1.5
    with pytest.raises(ValueError, match="robustly invariant|robust SBI is empty"):  # too large a bound
        robust.robust_tightening(pend.system, pend.safety, pend.backup, pend.backup_set,
                                 robust.DisturbanceBound([0.0, 1.0]), 1.0, 0.05, samples=200)


def test_robust_blending_filter_uses_u_b_outside_the_robust_sbi_and_keeps_corner_plants_safe(pend):
    """The robust BlendingFilter: h is the least vertex SBI value (= RobustSBI), u = u_b where it is <= 0,
    and from robust-SBI states every corner plant's filtered loop under u_des = +-u_max stays safe."""
    lo, hi = [0.9, 0.9], [1.1, 1.1]
    bound = robust.parameter_bound(pendulum.plant, pend.system, lo, hi, backup=pend.backup, interior=2)
    ro = robust.parameter_vertices(pendulum.plant, pend.system, pend.backup, lo, hi)
    filt = robust.robust_blending_filter(pend.system, pend.safety, pend.backup, pend.backup_set, bound, 2.0, 0.05,
                                         rollout=ro, scale=1.0, scale_b=0.05)
    assert filt.robust.level < filt.robust.nominal_level and filt.backup_set.level == filt.robust.level
    sbi = robust.RobustSBI(pend.system, pend.safety, pend.backup, filt.backup_set, ro, 2.0, 0.05)
    X = np.random.default_rng(5).uniform(-np.pi, np.pi, (300, 2))
    v = sbi(X)
    step = jax.jit(jax.vmap(filt.step))
    ud = np.full((len(X), 1), 1.5)
    u, info = step(jnp.asarray(X), jnp.asarray(ud))
    hs, hb = np.asarray(info.h_min), np.asarray(info.h_backup_end)
    np.testing.assert_allclose(np.minimum(hs, hb), v, atol=1e-10)  # the least over the vertices' rollouts
    ub = np.clip(np.asarray(jax.vmap(pend.backup)(jnp.asarray(X))), -1.5, 1.5)
    out = v <= 0
    assert 0 < out.sum() < len(X)
    np.testing.assert_allclose(np.asarray(u)[out], ub[out], atol=1e-12)  # (45): u_b outside the robust SBI
    assert np.all(np.asarray(info.extra.weight)[out] == 1.0)
    nominal = robust.RobustSBI(pend.system, pend.safety, pend.backup, pend.backup_set,
                               robust.additive_vertices([0.0, 1e-12]), 2.0, 0.05)(X)
    assert np.sum(v > 0) < np.sum(nominal > 0)  # it gives up part of the nominal SBI
    starts = X[v > 0.05][:3]
    assert len(starts) == 3

    min_h = _corner_loop_min_h(filt, pend)

    for x0 in starts:
        for th in ([0.9, 0.9], [1.1, 0.9], [0.9, 1.1], [1.1, 1.1]):
            for ud in (1.5, -1.5):
                assert float(min_h(jnp.asarray(x0), jnp.asarray(th), jnp.array([ud]))) >= -1e-9
    with pytest.raises(TypeError, match="DisturbanceVertices"):
        robust.robust_blending_filter(pend.system, pend.safety, pend.backup, pend.backup_set, bound, 2.0, 0.05,
                                      rollout=None)


def test_sbi_sampler_backup_margin_is_separate(pend):
    """The hand-margin campaigns draw from {h_S_T > eps + 1e-3, h_b(phi_T) > 1e-3}: the two margins apart."""
    from safefilter.analysis import SafeBackwardImage
    from safefilter.verify.campaign import sbi_sampler

    sample = sbi_sampler(pend.system, pend.safety, pend.backup, pend.backup_set, 1.0, 0.05, pend.safety.lower,
                         pend.safety.upper, margin=0.3, backup_margin=1e-3, chunk=256)
    X = sample(np.random.default_rng(0), 64)
    v = SafeBackwardImage(pend.system, pend.safety, pend.backup, pend.backup_set, 1.0, 0.05)(X)
    hs, hb = np.asarray(v.h_trajectory), np.asarray(v.h_backup_end)
    assert X.shape == (64, 2) and np.all(hs > 0.3) and np.all(hb > 1e-3)
    assert np.any(hb < 0.3)  # h_b <= level ~ 0.18: one margin for both would leave no state at all


def _corner_loop_min_h(filt, pend):
    """min h over 3 s of the filtered loop at the filter's 0.05 s, the plant at parameter corner th (jitted)."""

    @jax.jit
    def min_h(x0, th, ud):
        def body(x, _):
            u, _ = filt.step(x, ud)
            x = integrate(lambda y: pendulum.plant(y, u, th), x, 0.0125, 4, "rk4")[-1]
            return x, jnp.min(pend.safety.h(x))

        return jnp.min(jax.lax.scan(body, x0, None, length=60)[1])

    return min_h


def test_vertex_term_matches_the_matrix_form_and_checks_its_shape(pend):
    """parameter_vertices' VertexTerm (one corner plant per vertex) gives the same fields as the earlier
    f_cl + E(x) e_j form, whose E held every corner's difference; a term of the wrong shape is refused."""
    from safefilter.problem import BackupProblem
    from safefilter.rollouts import DisturbanceVertices, over_vertices

    lo, hi = np.array([0.9, 0.95]), np.array([1.1, 1.05])
    ro = robust.parameter_vertices(pendulum.plant, pend.system, pend.backup, lo, hi)
    assert ro.vertices.shape == (4, 2) and "term" in repr(ro)
    thetas = jnp.asarray(ro.vertices)
    f_cl = pend.system.closed_loop(pend.backup)

    def E(x):
        return jax.vmap(lambda th: pendulum.plant(x, pend.backup(x), th) - f_cl(x))(thetas).T

    old = DisturbanceVertices(np.eye(4), matrix=E)
    X = jnp.asarray(np.random.default_rng(3).uniform(-2.5, 2.5, (32, 2)))

    def fields(r):
        return over_vertices(lambda fld: jax.vmap(fld)(X), f_cl, r.vertices, r.matrix)

    np.testing.assert_allclose(np.asarray(fields(ro)), np.asarray(fields(old)), rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match="not both"):
        DisturbanceVertices(np.eye(2), matrix=E, term=lambda x, d: x)
    with pytest.raises(TypeError, match="callable"):
        DisturbanceVertices(np.eye(2), term=3.0)
    bad = DisturbanceVertices(np.eye(2), term=lambda x, d: jnp.concatenate([x, d]))  # (4,), not (2,)
    with pytest.raises(ValueError, match=r"F\(x, d\) must return shape \(2,\)"):
        BackupProblem(pend.system, pend.safety, pend.backup, pend.backup_set, 1.0, 0.05, rollout=bad,
                      check_backup_set=False)


def test_campaign_blocks_reuse_one_compiled_simulation(pend):
    """run_campaign on the same setup object builds its batched closed loop once (the Segway robust campaign's
    blocks recompiled it every block); a new setup object gets its own, and the results do not depend on it."""
    from safefilter.verify import campaign as vc

    setup = vc.as_setup("pendulum", horizon=1.0, dt=0.05)
    kw = dict(trials=6, duration=0.5, adversaries=("max", "min"), chunk=3, progress=False, worst=False, mismatch=0.1)
    a = vc.run_campaign(setup, seed=1, **kw)
    sims = dict(vc._SIMS[setup.filt])
    b = vc.run_campaign(setup, seed=1, **kw)
    assert vc._SIMS[setup.filt] == sims and len(sims) == 1  # the second call found the first one's simulation
    assert (a.min_h, a.mean_abs_du, a.violations) == (b.min_h, b.mean_abs_du, b.violations)
    vc.run_campaign(setup, seed=1, **{**kw, "duration": 0.25})
    assert len(vc._SIMS[setup.filt]) == 2  # another number of steps: another program
