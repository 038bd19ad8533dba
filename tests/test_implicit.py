"""Implicit filter internals: the propagated directions and the dense-output option."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.flow import rollout


def _reference_interval(filt, x0, u_des):
    """clip(u_des, lo, hi) from rows (21) built the textbook way: Q(t_k) [f(x0), g(x0)] (m + 1 directions)."""
    s, x0 = filt.system, jnp.asarray(x0)
    D = jnp.concatenate([s.f(x0)[:, None], s.g(x0)], 1)
    r = rollout(filt.problem.bind().f_cl, x0, D, filt.dt, filt.steps, filt.integrator)
    J = jax.vmap(filt.safety.jacobian)(r.xs)  # (N + 1, N_s, n)
    h = jax.vmap(filt.safety.h)(r.xs)
    dh = jnp.einsum("kin,knd->kid", J, r.Vs)
    a = dh[..., 1].ravel()
    l = (-(dh[..., 0] + filt.alpha(h - filt.epsilon))).ravel()
    hb = filt.backup_set.h(r.xs[-1])
    dhb = filt.backup_set.jacobian(r.xs[-1]) @ r.Vs[-1]
    a = np.concatenate([a, dhb[:, 1]])
    l = np.concatenate([l, -(dhb[:, 0] + filt.alpha_b(hb))])
    lo = max(np.max(l[a > 1e-12] / a[a > 1e-12], initial=-np.inf), s.u_min[0])
    hi = min(np.min(l[a < -1e-12] / a[a < -1e-12], initial=np.inf), s.u_max[0])
    zero_ok = np.all(l[np.abs(a) <= 1e-12] <= 1e-9)
    return (float(np.clip(u_des, lo, hi)) if lo <= hi and zero_ok else None), hi - lo


def test_m_directions_give_the_rows_of_m_plus_1_directions(pend):
    """Q(t) f_cl(x0) = f_cl(x_t): propagating only Q g(x0) gives the same filter (to integration error)."""
    filt = pend.filter(1.0, 0.01)
    rng = np.random.default_rng(3)
    compared = 0
    for x, ud in zip(rng.uniform(-3, 3, (80, 2)), rng.uniform(-1.5, 1.5, 80)):
        ref, width = _reference_interval(filt, x, ud)
        u, info = filt(x, np.array([ud]))
        if ref is None or width < 1e-6:  # infeasible, or too thin to compare the bounds
            continue
        assert info.status == sf.FilterStatus.OK
        assert abs(u[0] - ref) < 1e-6, (x, ud, u[0], ref)
        compared += 1
    assert compared > 30


@pytest.mark.parametrize("app_name", ["pendulum", "segway"])
def test_interpolated_filter_matches_the_fine_one(app_name):
    """interpolate=5: RK4 steps of 0.05 s, the same constraint times; outputs agree to the integration error."""
    from safefilter.apps import pendulum, segway

    app = pendulum.make() if app_name == "pendulum" else segway.make()
    fine, fast = app.filter(1.0, 0.01), app.filter(1.0, 0.01, interpolate=5)
    assert fast.num_constraint_rows == fine.num_constraint_rows
    # same Theorem 1 margins plus the coarser rollout's integration error (small here)
    assert fine.margins.integration is None and fast.margins.integration is not None
    assert np.allclose(fast.epsilon, fine.epsilon + fast.margins.integration, rtol=0, atol=1e-15)
    assert np.all(fast.margins.integration > 0) and np.all(fast.margins.integration < 0.05 * fine.epsilon)
    rng = np.random.default_rng(4)
    if app_name == "pendulum":
        X = rng.uniform(-3, 3, (150, 2))
    else:  # near the balance point: most box states of the Segway are outside its SBI
        X = app.x_eq + rng.uniform([-0.8, -0.5, -0.3, -0.5], [0.8, 0.5, 0.3, 0.5], (150, 4))
    U = rng.uniform(app.system.u_min, app.system.u_max, (150, app.system.m))
    diffs, same = [], 0
    for x, ud in zip(X, U):
        (u1, i1), (u2, i2) = fine(x, ud), fast(x, ud)
        same += int(i1.status == i2.status)
        if i1.status == i2.status == sf.FilterStatus.OK:
            diffs.append(abs(u1[0] - u2[0]))
    assert same >= 0.95 * len(X)
    # measured: pendulum max 1.4e-6; Segway (|u| <= 20 A, RK4 0.05 s state error ~5e-3) median 1.7e-3, max 0.023 A
    med, worst = (1e-5, 1e-4) if app_name == "pendulum" else (0.01, 0.1)
    assert len(diffs) > 50 and np.median(diffs) < med and max(diffs) < worst


def test_sbi_evaluator_is_reusable_and_interpolation_keeps_the_classification(pend):
    _, _, G = sf.grid_2d(pend.safety.lower, pend.safety.upper, 41)
    G = G.reshape(-1, 2)
    sbi = sf.SafeBackwardImage(pend.system, pend.safety, pend.backup, pend.backup_set, 5.0, 0.01, chunk=300)
    a, b = sbi(G), sbi(G[::-1])
    assert np.array_equal(np.asarray(a.value), np.asarray(b.value)[::-1])
    one_off = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, 5.0, 0.01, G)
    assert np.array_equal(np.asarray(a.value), np.asarray(one_off.value))
    dense = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, 5.0, 0.01, G,
                                   interpolate=10)
    assert np.max(np.abs(np.asarray(dense.value) - np.asarray(a.value))) < 1e-3
    assert np.mean(np.asarray(dense.inside) == np.asarray(a.inside)) > 0.999
    with pytest.raises(ValueError, match="last axis"):
        sbi(np.zeros((3, 3)))


def test_paired_box_rows_equal_the_generic_rows(pend):
    """A two-sided Box is folded pairwise (one division per coordinate); the same box as an
    Intersection goes through the generic row fold: identical outputs and statuses."""
    eps = pend.filter(1.0, 0.01).epsilon
    paired = sf.ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 1.0, 0.01, epsilon=eps)
    generic = sf.ImplicitFilter(pend.system, pend.safety & pend.safety, pend.backup, pend.backup_set, 1.0, 0.01,
                                epsilon=np.concatenate([eps, eps]))
    assert paired._pairs is not None and generic._pairs is None
    rng = np.random.default_rng(11)
    statuses = set()
    for x, ud in zip(rng.uniform(-3.3, 3.3, (300, 2)), rng.uniform(-2, 2, (300, 1))):
        (u1, i1), (u2, i2) = paired(x, ud), generic(x, ud)
        assert i1.status == i2.status and abs(u1[0] - u2[0]) < 1e-12 and abs(i1.h_min - i2.h_min) < 1e-12
        statuses.add(int(i1.status))
    assert {0, 2} <= statuses  # both feasible and infeasible calls were compared


@pytest.mark.parametrize("method, c", [("rk4", 10), ("euler", 1)])
def test_integration_margin_bounds_fresh_samples(pend, method, c):
    """The sampled integration error (x 1.2) is not exceeded by much on 4x as many fresh states."""
    from safefilter.analysis import SAMPLED_SUP_FACTOR, integration_error

    est = integration_error(pend.system, pend.safety, pend.backup, 1.0, 0.01, method, c)
    fresh = integration_error(pend.system, pend.safety, pend.backup, 1.0, 0.01, method, c, samples=8192,
                              seed=9) / SAMPLED_SUP_FACTOR
    assert np.all(fresh <= 1.2 * est)
    fine = integration_error(pend.system, pend.safety, pend.backup, 1.0, 0.01)
    assert np.all(est > 10 * fine)  # the coarser rollout's error is what is measured, not noise
    filt = pend.filter(1.0, 0.01, integrator=method, interpolate=c)
    assert np.allclose(filt.margins.integration, est) and "integration error" in str(filt.margins)
    off = pend.filter(1.0, 0.01, integrator=method, interpolate=c, integration_margin=False)
    assert off.margins.integration is None and np.all(off.epsilon < filt.epsilon)
