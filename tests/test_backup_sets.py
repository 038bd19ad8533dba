"""Backup sets that are really invariant (issue #10, item 4).

``lyapunov_backup_set`` used to test dV/dt < 0 on ~2000 sampled boundary
points only: for n >= 4 the maximum of dV/dt lies in small regions that the
samples miss, and the function returned non-invariant sets (verified=False,
or even verified=True) without complaint. Every set returned here is checked
independently of the library's search: 20 000 fresh boundary samples, a plain
projected-gradient ascent written in this file, and RK4 rollouts from all of
them and from the maximisers.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import safefilter as sf
from safefilter.backup import lyapunov_backup_set
from safefilter.flow import integrate


# ----------------------------------------------------------------------------- systems


def _linear(A, B, u_max, name):
    Aj, Bj = jnp.asarray(A), jnp.asarray(B)
    m = B.shape[1]
    return sf.ControlAffine(f=lambda x: jnp.sum(Aj * x, axis=1), g=lambda x: Bj, u_min=[-u_max] * m,
                            u_max=[u_max] * m, n=A.shape[0], name=name)


def planar_double_integrator(p_max, v_max, R=1.0):
    """x = [px, py, vx, vy], u in [-1, 1]^2, LQR gain (Q = I), saturated smoothly; box safety."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = 1.0
    Rm = R * np.eye(2)
    K = np.linalg.solve(Rm, B.T @ scipy.linalg.solve_continuous_are(A, B, np.eye(4), Rm))
    system = _linear(A, B, 1.0, "planar double integrator")
    safety = sf.Box([-p_max, -p_max, -v_max, -v_max], [p_max, p_max, v_max, v_max])
    return system, sf.LinearBackup(K).saturated(system), safety, np.eye(4) + K.T @ Rm @ K


def integrator_chain(n, box=2.0):
    """n integrators in a row, |u| <= 1, LQR gain (Q = I, R = 1), box |x_i| <= 2 (as benchmarks/blending.py)."""
    A = np.eye(n, k=1)
    B = np.zeros((n, 1))
    B[-1, 0] = 1.0
    K = B.T @ scipy.linalg.solve_continuous_are(A, B, np.eye(n), np.eye(1))
    system = _linear(A, B, 1.0, f"chain{n}")
    return system, sf.LinearBackup(K).saturated(system), sf.Box(-box * np.ones(n), box * np.ones(n)), \
        np.eye(n) + K.T @ K


# ----------------------------------------------------------------------------- independent checks


def _whitened_hb(E, X):
    """level - V(x) via |L^-1 (x - c)|^2 (x^T P x loses ~cond(P) eps to cancellation)."""
    Li = np.linalg.inv(np.linalg.cholesky(np.linalg.inv(E.P)))
    w = np.einsum("ij,...j->...i", Li, np.asarray(X) - E.center)
    return E.level - np.sum(w * w, axis=-1)


def independent_check(system, backup, E, count=20000, starts=128, steps=200, horizon=5.0, rollouts=500, seed=123):
    """(max dV/dt found on the boundary of E, min h_b along rollouts / level), not using the library's search.

    dV/dt on ``count`` fresh uniform boundary points, then plain projected
    gradient ascent on the sphere (per-start adaptive step, x1.5 / x0.5) from
    the best ``starts``; RK4 rollouts for ``horizon`` s from the first
    ``rollouts`` samples and all maximisers.
    """
    n = E.n
    f_cl = system.closed_loop(backup)
    L = jnp.asarray(np.linalg.cholesky(np.linalg.inv(E.P)))
    P, c0, r = jnp.asarray(E.P), jnp.asarray(E.center), np.sqrt(E.level)

    def point(z):
        return c0 + r * (L @ (z / jnp.linalg.norm(z)))

    def vdot(z):
        x = point(z)
        return 2.0 * (x - c0) @ (P @ f_cl(x))

    Z = np.random.default_rng(seed).standard_normal((count, n))
    Z /= np.linalg.norm(Z, axis=1, keepdims=True)
    v = np.asarray(jax.jit(jax.vmap(vdot))(jnp.asarray(Z)))
    vg = jax.vmap(jax.value_and_grad(vdot))

    @jax.jit
    def ascend(W):
        def body(carry, _):
            w, f, g, eta = carry
            gt = g - jnp.sum(g * w, axis=1, keepdims=True) * w
            wc = w + eta[:, None] * gt / jnp.maximum(jnp.linalg.norm(gt, axis=1, keepdims=True), 1e-300)
            wc = wc / jnp.linalg.norm(wc, axis=1, keepdims=True)
            fc, gc = vg(wc)
            up = fc > f
            return (jnp.where(up[:, None], wc, w), jnp.where(up, fc, f), jnp.where(up[:, None], gc, g),
                    jnp.where(up, jnp.minimum(1.5 * eta, 0.5), 0.5 * eta)), None

        f, g = vg(W)
        (w, f, _, _), _ = jax.lax.scan(body, (W, f, g, jnp.full(W.shape[0], 0.1)), None, length=steps)
        return w, f

    w, f = ascend(jnp.asarray(Z[np.argsort(-v)[:starts]]))
    X0 = np.asarray(jax.vmap(point)(jnp.concatenate([jnp.asarray(Z[:rollouts]), w])))
    traj = np.asarray(integrate(f_cl, jnp.asarray(X0), 0.01, int(round(horizon / 0.01))))
    return max(float(v.max()), float(np.max(f))), float(_whitened_hb(E, traj).min()) / E.level


def assert_really_invariant(system, backup, E, rep):
    max_vdot, min_hb = independent_check(system, backup, E)
    assert max_vdot < 0, f"dV/dt = {max_vdot:.3g} > 0 on the boundary of the returned set"
    assert min_hb >= -1e-9, f"a rollout from the boundary leaves the returned set (h_b / level = {min_hb:.3g})"
    # and the library's own numbers agree with what was found independently
    assert rep.max_vdot_on_boundary >= max_vdot - 1e-9 * abs(max_vdot)


# ----------------------------------------------------------------------------- lyapunov_backup_set


@pytest.mark.parametrize("case", [
    # returned verified=False before: dV/dt up to +0.0033 on its level set 0.483
    dict(p_max=5.0, v_max=2.0, Q="I"),
    # returned verified=True before, with dV/dt up to +0.82 on its level set 35.6
    dict(p_max=10.0, v_max=3.0, R=0.1, Q="I + 10 K^T K"),
], ids=["Q=I", "falsely-verified-before"])
def test_planar_double_integrator_set_is_verified_and_invariant(case):
    system, backup, safety, _ = planar_double_integrator(case["p_max"], case["v_max"], case.get("R", 1.0))
    Q = None if case["Q"] == "I" else np.eye(4) + 10.0 * backup.law.K.T @ backup.law.K
    E, rep = lyapunov_backup_set(system, backup, safety, np.zeros(4), Q=Q)
    assert rep.verified and rep.max_vdot_on_boundary < 0
    assert_really_invariant(system, backup, E, rep)
    assert rep.max_vdot_ratio < 0 and 0 < rep.level < rep.level_decrease <= rep.level_inside_safety
    assert rep.vdot_method and rep.rollout_samples > 256
    inv = sf.backup.check_backup_set_invariance(system, backup, E, 5.0, 0.01, safety=safety)
    assert inv.ok, str(inv)


@pytest.mark.parametrize("Q", ["I", "lqr"])
def test_eight_state_chain_set_is_verified_and_invariant(Q):
    """verified=False before, for both Lyapunov weights (rollouts left the set by up to 1.1 % of its level)."""
    system, backup, safety, LQ = integrator_chain(8)
    E, rep = lyapunov_backup_set(system, backup, safety, np.zeros(8), Q=None if Q == "I" else LQ)
    assert rep.verified and rep.max_vdot_on_boundary < 0
    assert_really_invariant(system, backup, E, rep)
    if Q == "lqr":  # the cost-to-go set is a usable size; with Q = I the decrease limits it to ~4e-4
        assert rep.level > 0.5


def test_a_p_that_is_not_a_lyapunov_matrix_raises():
    """A^T P + P A with a small positive eigenvalue: V grows near x_eq in a thin cone of directions.

    Before, the samples missed the cone and the set came back with verified=True.
    """
    system, backup, safety, _ = integrator_chain(4)
    f_cl = system.closed_loop(backup)
    A = np.asarray(jax.jacfwd(f_cl)(jnp.zeros(4)))
    P0 = scipy.linalg.solve_continuous_are(np.eye(4, k=1), np.eye(4)[:, -1:], np.eye(4), np.eye(1))
    w, V = np.linalg.eigh(A.T @ P0 + P0 @ A)
    P = P0 + scipy.linalg.solve_continuous_lyapunov(A.T, -(1.001 * w[-1]) * np.outer(V[:, -1], V[:, -1]))
    P = 0.5 * (P + P.T)
    assert np.linalg.eigvalsh(P).min() > 0 and np.linalg.eigvalsh(A.T @ P + P @ A).max() > 0
    with pytest.raises(ValueError, match="not a Lyapunov matrix"):
        lyapunov_backup_set(system, backup, safety, np.zeros(4), P=P)
    for mode in ("warn", "ignore"):  # nothing to return: an error whatever on_unverified says
        with pytest.raises(ValueError, match="not a Lyapunov matrix"):
            lyapunov_backup_set(system, backup, safety, np.zeros(4), P=P, on_unverified=mode)


def test_unverifiable_set_raises_by_default_warns_or_is_returned_on_request():
    """RK4 with dt = 3 s is unstable on this loop: no level survives the rollouts (before: returned silently)."""
    from safefilter.backup import UnverifiedBackupSetWarning

    system, backup, safety, _ = planar_double_integrator(5.0, 2.0)
    kw = dict(verify_dt=3.0, verify_horizon=30.0, max_attempts=2, samples=512)
    with pytest.raises(ValueError, match="no level set of V could be verified.*verify_dt too coarse"):
        lyapunov_backup_set(system, backup, safety, np.zeros(4), **kw)
    with pytest.warns(UnverifiedBackupSetWarning, match="would not make the filter safe"):
        E, rep = lyapunov_backup_set(system, backup, safety, np.zeros(4), on_unverified="warn", **kw)
    assert not rep.verified and rep.attempts == 2 and rep.rollout_min_hb < 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        E2, rep2 = lyapunov_backup_set(system, backup, safety, np.zeros(4), on_unverified="ignore", **kw)
    assert not rep2.verified and E2.level == E.level  # deterministic
    with pytest.raises(ValueError, match="on_unverified"):
        lyapunov_backup_set(system, backup, safety, np.zeros(4), on_unverified="quiet")


def test_pendulum_app_still_builds_a_verified_set(pend):
    rep = pend.report
    assert rep.verified and rep.attempts == 1 and rep.max_vdot_on_boundary < 0 and rep.max_vdot_ratio < 0
    assert np.isclose(rep.level, 0.1762, rtol=1e-3)  # the level of before (0.176205), to the search's resolution
    inv = sf.backup.check_backup_set_invariance(pend.system, pend.backup, pend.backup_set, 5.0, 0.01,
                                                safety=pend.safety)
    assert inv.ok and inv.min_safety_along_rollouts > 0, str(inv)


def test_non_affine_safety_set_level_is_found_by_search(pend):
    """A disk |x| <= 0.5 (a FunctionSet, no exact formula): c_safe = 0.25 / lambda_max(P^-1), from below."""
    disk = sf.FunctionSet(lambda x: 0.25 - x @ x, 2)
    E, rep = lyapunov_backup_set(pend.system, pend.backup, disk, np.zeros(2))
    exact = 0.25 / np.linalg.eigvalsh(np.linalg.inv(E.P)).max()
    assert exact * (1 - 2e-3) <= rep.level_inside_safety <= exact
    assert rep.verified and rep.level <= 0.98 * rep.level_inside_safety


# ----------------------------------------------------------------------------- check_backup_set_invariance


def test_invariance_check_flags_a_ball_away_from_the_equilibrium(pend):
    from safefilter.backup import check_backup_set_invariance

    ball = sf.Ellipsoid(np.eye(2), 0.01, [0.3, 0.0])  # everything in it flows to 0, out of it
    r = check_backup_set_invariance(pend.system, pend.backup, ball, 5.0, 0.01, safety=pend.safety)
    assert not r.invariant and not r.ok and r.min_hb < -0.01
    assert r.safety.inside  # it is inside the safety set, just not invariant
    assert float(ball.value(jnp.asarray(r.worst_state))) >= -1e-12 and r.worst_time > 0
    assert "NOT invariant" in str(r)


def test_invariance_check_flags_an_ellipsoid_not_aligned_with_p():
    """{x^T diag(1, 1, 4, 4) x <= c}: d/dt of that form is indefinite under the LQR loop, even near 0."""
    from safefilter.backup import check_backup_set_invariance

    system, backup, safety, _ = planar_double_integrator(5.0, 2.0)
    r = check_backup_set_invariance(system, backup, sf.Ellipsoid(np.diag([1.0, 1.0, 4.0, 4.0]), 0.01), 5.0, 0.01,
                                    safety=safety)
    assert not r.invariant and r.safety.inside
    E, _ = lyapunov_backup_set(system, backup, safety, np.zeros(4), samples=1024)
    assert check_backup_set_invariance(system, backup, E, 5.0, 0.01, safety=safety).ok
    too_big = sf.Ellipsoid(E.P, 25.0 * E.level)  # invariant or not, it crosses the box
    r = check_backup_set_invariance(system, backup, too_big, 1.0, 0.01, safety=safety)
    assert not r.safety.inside and not r.ok and r.safety.min_h < 0


def test_invariance_check_is_deterministic_and_handles_general_sets(pend):
    from safefilter.backup import check_backup_set_in_safety, check_backup_set_invariance, sample_backup_set

    E = pend.backup_set
    a = check_backup_set_invariance(pend.system, pend.backup, E, 2.0, 0.01, samples=64, interior=16, seed=3)
    b = check_backup_set_invariance(pend.system, pend.backup, E, 2.0, 0.01, samples=64, interior=16, seed=3)
    assert a.min_hb == b.min_hb and np.array_equal(a.worst_state, b.worst_state)
    assert (a.boundary_samples, a.interior_samples, a.horizon) == (64, 16, 2.0)
    # the same ellipsoid as a FunctionSet: rejection sampling + bisection along rays
    P = jnp.asarray(E.P)
    fs = sf.FunctionSet(lambda x: E.level - x @ P @ x, 2, bounds=E.bounds())
    Xb, Xi = sample_backup_set(fs, 200, 50)
    hb, hi = (np.asarray(jax.vmap(fs.value)(jnp.asarray(X))) for X in (Xb, Xi))
    assert hb.min() >= 0 and hb.max() < 1e-12 * E.level  # on the boundary, from the inside
    assert hi.min() >= 0 and len(Xi) == 50
    r = check_backup_set_invariance(pend.system, pend.backup, fs, 5.0, 0.01, safety=pend.safety)
    assert r.ok, str(r)
    assert check_backup_set_in_safety(fs, pend.safety).inside
    # an unbounded set needs a sampling domain
    band = sf.FunctionSet(lambda x: 0.01 - x[0] ** 2, 2, bounds=([-0.1, -np.inf], [0.1, np.inf]))
    with pytest.raises(ValueError, match="domain"):
        sample_backup_set(band, 10, 10)
    Xb, _ = sample_backup_set(band, 10, 10, domain=([-1.0, -1.0], [1.0, 1.0]))
    assert np.allclose(np.abs(Xb[:, 0]), 0.1) or np.all(np.abs(Xb[:, 1]) <= 1.0)
