"""The implicit filter holding the state at the SBI boundary (issue #17): no fallback chattering.

Fig. 5's pendulum (u_des = 0 from rest) falls until the filter holds it near theta = pi. With (21b)
as printed (``initial_rows='paper'``) the t_0 row of the angle bound has no input in it, the state
held by the t_1 row sits just outside it, and the QP flips between infeasible (u_b = -1.5) and
feasible (u ~ 0). The default shifted rows remove that cause; the verified fallback replaces u_b
by a nearby input only when its own rollout proves it safe.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.filters import FilterStatus
from safefilter.flow import integrate

THETA0, DURATION, DT = 2.98, 10.0, 0.01


@pytest.fixture(scope="module")
def runs(pend):
    """Fig. 5's outermost run under the default rows and under (21b) as printed, and the blending ramp."""
    from safefilter.apps.pendulum.blending import blending_filter, run_from_rest

    x0 = np.array([THETA0, 0.0])
    out = {mode: sf.simulate(pend.system, pend.filter(5.0, DT, initial_rows=mode), x0, DURATION, DT)
           for mode in ("shifted", "paper")}
    out["blend"] = run_from_rest(pend, blending_filter(pend, 5.0, DT), [THETA0], DURATION, DT)
    return out


def _tv(u):
    return float(np.abs(np.diff(np.asarray(u).reshape(-1))).sum())


def test_default_rows_hold_the_boundary_without_fallback(pend, runs):
    r = runs["shifted"]
    status = np.asarray(r.info.status)
    assert np.mean(status != FilterStatus.OK) < 0.005
    assert np.all(np.abs(r.x) <= np.pi)  # safe, and it did reach the boundary region and stay there
    assert r.x[-1, 0] > 3.0
    assert _tv(r.u) <= 3.0 * _tv(runs["blend"].u[0])


def test_paper_rows_chatter_and_the_cause_is_the_input_free_t0_row(pend, runs):
    r = runs["paper"]
    status = np.asarray(r.info.status)
    bad = np.nonzero(status == FilterStatus.FALLBACK_INFEASIBLE)[0]
    assert bad.size > 10 and _tv(r.u) > 10 * _tv(runs["shifted"].u)
    # at a fallback state the QP of every row but the t_0 angle row is feasible: that row alone is violated
    full = pend.filter(5.0, DT, initial_rows="paper", qp="active_set")
    asm = jax.jit(full._assemble)(jnp.asarray(r.x[bad[-1]]), jnp.zeros(1))
    a, l = np.asarray(asm.A)[:, 0], np.asarray(asm.l)
    free = np.abs(a) <= 1e-12
    violated = np.nonzero(free & (l > 0))[0]
    assert violated.tolist() == [2]  # row 2: upper angle bound at t_0 (components lower th, thd, upper th, thd)
    lo = np.max(np.where(a > 1e-12, l / np.where(free, 1, a), -np.inf))
    hi = np.min(np.where(a < -1e-12, l / np.where(free, 1, a), np.inf))
    assert lo <= hi


def test_shifted_rows_are_inside_the_sbi(pend):
    """A state the shifted rows accept has a backup rollout inside S at every integration substep."""
    filt = pend.filter(5.0, DT)
    rng = np.random.default_rng(3)
    f_cl = jax.jit(pend.system.closed_loop(pend.backup))
    X = np.column_stack([rng.uniform(2.9, np.pi, 200), rng.uniform(-0.3, 0.3, 200)])
    accepted = [x for x in X if filt(x, np.zeros(1))[1].status == FilterStatus.OK]
    assert len(accepted) > 20
    traj = np.asarray(integrate(f_cl, jnp.asarray(np.array(accepted)), DT / 8, int(round(8 * 5.0 / DT))))
    assert np.all(np.abs(traj) <= np.pi)


def test_verified_fallback_is_safe_and_smooth(pend, runs):
    """With the paper's rows the verified fallback replaces u_b; each verified input is re-checked here."""
    filt = pend.filter(5.0, DT, initial_rows="paper", fallback="verified")
    assert filt.fallback == "verified" and np.all(filt.step_margin > 0)
    r = sf.simulate(pend.system, filt, np.array([THETA0, 0.0]), DURATION, DT)
    status = np.asarray(r.info.status)
    verified = np.nonzero(status == FilterStatus.FALLBACK_VERIFIED)[0]
    assert verified.size > 0 and np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.5)
    assert np.all(np.abs(r.x) <= np.pi)
    assert _tv(r.u) < 0.75 * _tv(runs["paper"].u)  # measured 47 vs 78
    # independent check of a verified input: held for dt, then u_b for T, finely integrated, stays in S
    f_cl = jax.jit(pend.system.closed_loop(pend.backup))
    for k in verified[:: max(1, verified.size // 5)]:
        x0, u = r.x[k], r.u[k]
        x1 = np.asarray(integrate(lambda x: pend.system.f(x) + pend.system.g(x) @ jnp.asarray(u),
                                  jnp.asarray(x0[None]), DT / 8, 8))[0, -1]
        traj = np.asarray(integrate(f_cl, jnp.asarray(x1[None]), DT / 4, int(round(4 * 5.0 / DT))))[0]
        assert np.all(np.abs(traj) <= np.pi) and float(pend.backup_set.h(jnp.asarray(traj[-1])).min()) >= -1e-9


def test_verified_fallback_never_returns_nan_or_an_unchecked_input(pend):
    """NaN model data: FALLBACK_NONFINITE and u_b, never a candidate; a candidate whose own rollout meets
    the NaN region is rejected (u_b, FALLBACK_INFEASIBLE), never passed on."""
    s = pend.system
    edge = 3.05
    sys_nan = sf.ControlAffine(lambda x: s.f(x) * jnp.where(x[0] > edge, jnp.nan, 1.0), s.g, s.u_min, s.u_max, n=2)
    filt = sf.ImplicitFilter(sys_nan, pend.safety, pend.backup, pend.backup_set, 1.0, 0.02, epsilon=0.02,
                             initial_rows="paper", fallback="verified", check_backup_set=False,
                             domain=(np.array([-np.pi, -np.pi]), np.array([np.pi, np.pi])))
    rng = np.random.default_rng(0)
    seen = set()
    for x in np.column_stack([rng.uniform(2.6, np.pi, 400), rng.uniform(-1.0, 1.0, 400)]):
        u, info = filt(x, rng.uniform(-1.5, 1.5, 1))
        assert np.all(np.isfinite(u)) and np.abs(u[0]) <= 1.5
        seen.add(int(info.status))
        if x[0] > edge:
            assert info.status == FilterStatus.FALLBACK_NONFINITE
        if info.status in (FilterStatus.FALLBACK_INFEASIBLE, FilterStatus.FALLBACK_NONFINITE):
            np.testing.assert_allclose(u, np.clip(np.asarray(pend.backup(jnp.asarray(x))), -1.5, 1.5))
    assert FilterStatus.FALLBACK_NONFINITE in seen and FilterStatus.OK in seen


def test_bad_options(pend):
    p = pend
    with pytest.raises(ValueError, match="initial_rows"):
        p.filter(1.0, 0.02, initial_rows="first")
    with pytest.raises(ValueError, match="fallback"):
        p.filter(1.0, 0.02, fallback="blend")


def test_shifted_rows_add_the_tightening_profile_unchanged(pend):
    """Shifted rows: eps_k = (0, 2 eps, eps, ...) at k = 0, 1, 2.. plus the profile's row k, as built."""
    kw = dict(horizon=1.0, dt=0.05, check_backup_set=False)
    K = int(round(1.0 / 0.05)) + 1
    prof = np.tile(np.array([0.0, 0.1, 0.0, 0.2]), (K, 1)) * np.linspace(0.0, 1.0, K)[:, None]
    f = sf.ImplicitFilter(pend.system, pend.safety, pend.backup, pend.backup_set, tightening_profile=prof, **kw)
    eps = np.asarray(f.epsilon)
    got = np.array([np.asarray(f._eps_at(jnp.int32(k))) for k in range(K)])
    want = np.concatenate([np.zeros((1, 4)), 2 * eps[None], np.tile(eps, (K - 2, 1))]) + prof
    np.testing.assert_allclose(got, want, atol=1e-15)
