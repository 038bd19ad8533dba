"""QP backends agree with an independent oracle (quadprog) and with KKT conditions
checked here; infeasibility is reported; the relaxed 1-D solve and the interval
backend under vmap are checked against brute force / per-problem calls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar, nnls

from safefilter.qp import QPStatus, get_backend, interval_relaxed_solve

AGREE_TOL = 1e-6  # |u - u_quadprog|_inf
FEAS_TOL = 1e-7  # primal feasibility of every returned answer
ACTIVE_TOL = 1e-6  # (scaled) slack below which a row counts as active
STAT_TOL = 1e-6  # stationarity residual, relative to 1 + |grad|

# (m, rows) pairs; all m in {1, 2, 3, 6}, rows from 5 to 200.
SHAPES = [(1, 5), (1, 37), (1, 200), (2, 5), (2, 40), (2, 200), (3, 12), (3, 200), (6, 5), (6, 120), (6, 200)]
# qpax recompiles per shape (about 1 s each on CPU): a subset covering every m.
QPAX_SHAPES = [(1, 5), (2, 40), (3, 200), (6, 120)]
KINDS = ("interior", "active", "box")
REPS = 2


# ---------------------------------------------------------------------------
# problem generation and the KKT check
# ---------------------------------------------------------------------------
def random_qp(rng, m, p, kind):
    """A strictly convex, feasible QP (H, c, A, l, lb, ub) and a strictly feasible point u0.

    interior: the unconstrained minimiser is u0 + tiny noise (usually nothing active);
    active:   the unconstrained minimiser is far away (general rows and box active);
    box:      the minimiser is just outside the box, general rows loose.
    """
    R = rng.normal(size=(m, m))
    H = R @ R.T + rng.uniform(0.2, 2.0) * np.eye(m)
    lb = -1.0 - rng.random(m)
    ub = 1.0 + rng.random(m)
    u0 = lb + (ub - lb) * (0.15 + 0.7 * rng.random(m))
    A = rng.normal(size=(p, m))
    if kind == "box":
        l = A @ u0 - 5.0 - rng.exponential(1.0, p)
        target = np.where(rng.random(m) < 0.5, lb - 0.3 * rng.random(m), ub + 0.3 * rng.random(m))
    elif kind == "active":
        l = A @ u0 - rng.exponential(0.4, p)
        target = u0 + 10.0 * rng.normal(size=m)
    else:
        l = A @ u0 - 0.05 - rng.exponential(0.5, p)
        target = u0 + 1e-3 * rng.normal(size=m)
    c = -H @ target
    return (H, c, A, l, lb, ub), u0


def infeasible_qp(rng, m, p, kind):
    """A strictly convex QP whose constraints have no common point.

    farkas: m + 1 rows with sum_i lam_i a_i = 0 but sum_i lam_i l_i > 0 (infeasible
            even without the box), the other rows loose, rows shuffled;
    box:    one row a u >= l with l above max over the box of a u.
    """
    R = rng.normal(size=(m, m))
    H = R @ R.T + 0.5 * np.eye(m)
    c = rng.normal(size=m)
    lb = -1.0 - rng.random(m)
    ub = 1.0 + rng.random(m)
    A = rng.normal(size=(p, m))
    l = A @ (0.5 * (lb + ub)) - 1.0 - rng.exponential(1.0, p)
    if kind == "farkas":
        k = m + 1
        assert p >= k
        lam = rng.uniform(0.5, 2.0, k)
        A[k - 1] = -(lam[:-1] @ A[: k - 1]) / lam[-1]
        l[:k] = rng.normal(size=k)
        l[:k] += (1.0 - lam @ l[:k]) / lam.sum()  # now lam . l = 1 > 0 = lam . (A u)
    else:
        a = rng.normal(size=m)
        A[0] = a
        l[0] = np.sum(np.maximum(a * lb, a * ub)) + 0.5 + rng.random()
    perm = rng.permutation(p)
    return H, c, A[perm], l[perm], lb, ub


def kkt_residuals(H, c, A, l, lb, ub, u):
    """Primal infeasibility, stationarity and complementarity residuals of u.

    All constraints as G u >= g; multipliers on the active set (scaled slack <=
    ACTIVE_TOL) by non-negative least squares on grad = G_act^T lam, lam >= 0.
    """
    m = u.shape[0]
    G = np.vstack([A, np.eye(m), -np.eye(m)])
    g = np.concatenate([l, lb, -ub])
    slack = G @ u - g
    scale = np.maximum(1.0, np.linalg.norm(G, axis=1))
    active = slack / scale <= ACTIVE_TOL
    grad = H @ u + c
    if active.any():
        lam, _ = nnls(G[active].T, grad)
        stat = np.max(np.abs(G[active].T @ lam - grad))
        comp = np.max(np.abs(lam * slack[active]))
    else:
        stat = np.max(np.abs(grad))
        comp = 0.0
    return dict(
        primal=float(max(0.0, -slack.min())),
        stationarity=float(stat / (1.0 + np.max(np.abs(grad)))),
        complementarity=float(comp / (1.0 + np.max(np.abs(grad)))),
        n_active_rows=int(active[: A.shape[0]].sum()),
        n_active_box=int(active[A.shape[0]:].sum()),
    )


def assert_kkt(problem, u, who=""):
    r = kkt_residuals(*problem, np.asarray(u, dtype=np.float64))
    assert r["primal"] <= FEAS_TOL, (who, r)
    assert r["stationarity"] <= STAT_TOL, (who, r)
    assert r["complementarity"] <= STAT_TOL, (who, r)
    return r


def problems_for(m, p):
    rng = np.random.default_rng(1000 * m + p)
    return [random_qp(rng, m, p, kind) + (kind,) for kind in KINDS for _ in range(REPS)]


@pytest.fixture(scope="module")
def oracle_solutions():
    """quadprog solutions of every problem, keyed by (m, p); each KKT-checked."""
    qp = get_backend("quadprog", 1)
    out = {}
    for m, p in SHAPES:
        rows = []
        for prob, u0, kind in problems_for(m, p):
            sol = qp.solve(*prob)
            assert sol.status == QPStatus.SOLVED, (m, p, kind)
            assert_kkt(prob, sol.u, f"quadprog m={m} p={p} {kind}")
            rows.append((prob, u0, kind, np.asarray(sol.u)))
        out[(m, p)] = rows
    return out


def _jnp(prob):
    return tuple(jnp.asarray(a, dtype=jnp.float64) for a in prob)


# ---------------------------------------------------------------------------
# the oracle itself, and the checker's ability to fail
# ---------------------------------------------------------------------------
def test_problem_suite_exercises_active_and_inactive_sets(oracle_solutions):
    rows = act_box = none = 0
    for sols in oracle_solutions.values():
        for prob, _, _, u in sols:
            r = kkt_residuals(*prob, u)
            rows += r["n_active_rows"] > 0
            act_box += r["n_active_box"] > 0
            none += r["n_active_rows"] + r["n_active_box"] == 0
    assert rows >= 10 and act_box >= 10 and none >= 5, (rows, act_box, none)


def test_kkt_check_rejects_suboptimal_and_infeasible_points(oracle_solutions):
    checked = 0
    for sols in oracle_solutions.values():
        for prob, u0, kind, u in sols:
            if kind != "active":
                continue
            # feasible but not optimal: a step toward the strictly feasible u0
            bad = 0.999 * u + 0.001 * u0
            r = kkt_residuals(*prob, bad)
            assert r["primal"] <= FEAS_TOL
            assert r["stationarity"] > STAT_TOL, r
            # infeasible: push past the box
            r = kkt_residuals(*prob, prob[5] + 1e-3)
            assert r["primal"] > FEAS_TOL
            checked += 1
    assert checked >= 10


def test_quadprog_matches_scipy_on_small_problems(oracle_solutions):
    """A second, unrelated solver (SLSQP) lands on the same minimiser for m > 1."""
    from scipy.optimize import minimize

    for (m, p) in [(2, 5), (3, 12), (6, 5)]:
        for prob, u0, kind, u in oracle_solutions[(m, p)]:
            H, c, A, l, lb, ub = prob
            res = minimize(
                lambda v: 0.5 * v @ H @ v + c @ v, u0, jac=lambda v: H @ v + c, method="SLSQP",
                bounds=list(zip(lb, ub)),
                constraints=[dict(type="ineq", fun=lambda v: A @ v - l, jac=lambda v: A)],
                options=dict(ftol=1e-12, maxiter=500),
            )
            # SLSQP may stop with "positive directional derivative" once at the optimum;
            # judge its point, not its flag: feasible, no better than quadprog's, and close.
            assert np.min(A @ res.x - l) >= -1e-8 and res.status in (0, 8), res.message
            fq = 0.5 * u @ H @ u + c @ u
            assert fq <= res.fun + 1e-9 * (1 + abs(fq)), (fq, res.fun)
            np.testing.assert_allclose(res.x, u, atol=1e-5, err_msg=f"m={m} p={p} {kind}")


# ---------------------------------------------------------------------------
# backends vs the oracle
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("m,p", SHAPES)
def test_daqp_matches_quadprog(oracle_solutions, m, p):
    be = get_backend("daqp", m)
    for prob, _, kind, u_ref in oracle_solutions[(m, p)]:
        sol = be.solve(*prob)
        assert sol.status == QPStatus.SOLVED, kind
        np.testing.assert_allclose(sol.u, u_ref, atol=AGREE_TOL, rtol=0, err_msg=kind)
        assert_kkt(prob, sol.u, f"daqp {kind}")


@pytest.mark.parametrize("m,p", [s for s in SHAPES if s[0] == 1])
def test_interval_matches_quadprog(oracle_solutions, m, p):
    be = get_backend("interval", 1)
    jsolve = jax.jit(be.solve)
    for prob, _, kind, u_ref in oracle_solutions[(m, p)]:
        for sol in (be.solve(*_jnp(prob)), jsolve(*_jnp(prob))):
            assert int(sol.status) == QPStatus.SOLVED, kind
            np.testing.assert_allclose(np.asarray(sol.u), u_ref, atol=AGREE_TOL, rtol=0, err_msg=kind)
            assert_kkt(prob, sol.u, f"interval {kind}")


def test_auto_backend_choice():
    assert get_backend("auto", 1).name == "interval"
    assert get_backend("auto", 3).name == "enumerate"
    assert get_backend("auto", 6).name == "active_set"
    with pytest.raises(ValueError, match="one decision variable"):
        get_backend("interval", 2)
    with pytest.raises(ValueError, match="unknown QP backend"):
        get_backend("osqp-nope", 2)


_QPAX_JIT = {}


def _qpax_jit(m):
    if m not in _QPAX_JIT:
        _QPAX_JIT[m] = jax.jit(get_backend("qpax", m).solve)
    return _QPAX_JIT[m]


@pytest.mark.parametrize("m,p", QPAX_SHAPES)
def test_qpax_jit_matches_quadprog(oracle_solutions, m, p):
    jsolve = _qpax_jit(m)
    for prob, _, kind, u_ref in oracle_solutions[(m, p)]:
        sol = jsolve(*_jnp(prob))
        u = np.asarray(sol.u)
        np.testing.assert_allclose(u, u_ref, atol=AGREE_TOL, rtol=0, err_msg=kind)
        assert_kkt(prob, u, f"qpax {kind}")


@pytest.mark.parametrize("m,p", QPAX_SHAPES)
def test_qpax_jit_close_to_quadprog_and_feasible(oracle_solutions, m, p):
    """Always (polished or not): within 1e-4 of the exact solvers and feasible to 1e-7."""
    jsolve = _qpax_jit(m)
    for prob, _, kind, u_ref in oracle_solutions[(m, p)]:
        u = np.asarray(jsolve(*_jnp(prob)).u)
        np.testing.assert_allclose(u, u_ref, atol=1e-4, rtol=0, err_msg=kind)
        assert kkt_residuals(*prob, u)["primal"] <= FEAS_TOL, kind


@pytest.mark.parametrize("m,p", [(1, 5), (3, 12)])
def test_qpax_eager_matches_quadprog_and_jit(oracle_solutions, m, p):
    """Outside jit (slow: qpax retraces its loop per call, so one problem per shape)."""
    be = get_backend("qpax", m)
    prob, _, kind, u_ref = oracle_solutions[(m, p)][2]
    assert kind == "active"
    sol = be.solve(*_jnp(prob))
    np.testing.assert_allclose(np.asarray(sol.u), u_ref, atol=AGREE_TOL, rtol=0, err_msg=kind)
    assert_kkt(prob, sol.u, f"qpax eager {kind}")
    jsol = jax.jit(be.solve)(*_jnp(prob))
    np.testing.assert_allclose(np.asarray(sol.u), np.asarray(jsol.u), atol=1e-12, rtol=0)
    assert int(sol.status) == int(jsol.status)


def _one_var_qp(c):
    """min 1/2 u^2 + c u s.t. u >= -1 (one row), -1 <= u <= 1: the optimum u = 1 for c < -1,
    with multiplier -c - 1 on the upper bound."""
    return tuple(jnp.asarray(a, dtype=jnp.float64) for a in
                 (np.eye(1), np.array([c]), np.ones((1, 1)), -np.ones(1), -np.ones(1), np.ones(1)))


def test_qpax_reports_solved_with_moderate_multiplier():
    sol = _qpax_jit(1)(*_one_var_qp(-1.5))
    assert int(sol.status) == QPStatus.SOLVED
    np.testing.assert_allclose(np.asarray(sol.u), [1.0], atol=1e-6)


@pytest.mark.parametrize("c", [-200.0, -1000.0])
def test_qpax_reports_solved_with_large_multiplier(c):
    sol = _qpax_jit(1)(*_one_var_qp(c))
    np.testing.assert_allclose(np.asarray(sol.u), [1.0], atol=1e-6)  # the iterate is right...
    assert int(sol.status) == QPStatus.SOLVED  # ...but the status says FAILED


# ---------------------------------------------------------------------------
# infeasible problems
# ---------------------------------------------------------------------------
INFEASIBLE = [(m, p, kind) for m, p in QPAX_SHAPES + [(1, 200), (6, 200)] for kind in ("farkas", "box")]


def _infeasible_problems():
    rng = np.random.default_rng(4242)
    probs = [(m, p, kind, infeasible_qp(rng, m, p, kind)) for m, p, kind in INFEASIBLE]
    # hand-made one-variable cases: contradictory rows, a zero row with l > 0, an unreachable row
    e = np.eye(1)
    probs += [
        (1, 2, "contradictory", (e, np.zeros(1), np.array([[1.0], [-1.0]]), np.array([1.0, 0.0]), -2 * np.ones(1), 2 * np.ones(1))),
        (1, 1, "zero-row", (e, np.zeros(1), np.zeros((1, 1)), np.ones(1), -2 * np.ones(1), 2 * np.ones(1))),
        (1, 1, "unreachable", (e, np.zeros(1), np.ones((1, 1)), 3 * np.ones(1), -2 * np.ones(1), 2 * np.ones(1))),
    ]
    return probs


@pytest.mark.parametrize("name", ["quadprog", "daqp", "interval"])
def test_host_and_interval_backends_report_infeasible(name):
    n = 0
    for m, p, kind, prob in _infeasible_problems():
        if name == "interval" and m != 1:
            continue
        be = get_backend(name, m)
        sol = be.solve(*(_jnp(prob) if be.in_jax else prob))
        assert int(sol.status) == QPStatus.INFEASIBLE, (name, m, p, kind, sol)
        n += 1
    assert n >= 5


def test_qpax_does_not_report_solved_on_infeasible():
    for m, p, kind, prob in _infeasible_problems():
        if (m, p) not in QPAX_SHAPES:
            continue
        sol = _qpax_jit(m)(*_jnp(prob))
        assert int(sol.status) != QPStatus.SOLVED, (m, p, kind)


def test_infeasible_constructions_are_infeasible():
    """The Farkas certificate is real: no point of the box satisfies all rows (sampled check)."""
    rng = np.random.default_rng(5)
    for m, p, kind, (H, c, A, l, lb, ub) in _infeasible_problems():
        U = lb + (ub - lb) * rng.random((2000, m))
        assert not np.any(np.all(U @ A.T >= l, axis=1)), (m, p, kind)


# ---------------------------------------------------------------------------
# interval_relaxed_solve vs brute force
# ---------------------------------------------------------------------------
def _relaxed_objective(a, l, u_des, M):
    """(u - u_des)^2 + M max(0, max_i(l_i - a_i u))^2, for a scalar or an array of u."""

    def f(u):
        scalar = np.ndim(u) == 0
        uu = np.atleast_1d(np.asarray(u, dtype=np.float64))
        s = np.maximum(0.0, (l[None, :] - uu[:, None] * a[None, :]).max(axis=1))
        val = (uu - u_des) ** 2 + M * s ** 2
        return float(val[0]) if scalar else val

    return f


def _relaxed_reference(a, l, lb, ub, u_des, M):
    """Fine grid, then scipy bounded Brent around the best grid point; plus the
    piecewise-quadratic stationary points/breakpoints as exact candidates."""
    f = _relaxed_objective(a, l, u_des, M)
    grid = np.linspace(lb, ub, 200_001)
    vals = f(grid)
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 2, 0)], grid[min(i + 2, grid.size - 1)]
    res = minimize_scalar(f, bounds=(lo, hi), method="bounded", options=dict(xatol=1e-14, maxiter=1000))
    cands = [lb, ub, u_des, res.x, grid[i]]
    nz = np.abs(a) > 1e-12
    cands += list(l[nz] / a[nz])
    cands += list((u_des + M * a * l) / (1.0 + M * a * a))
    for j in range(a.size):
        for k in range(j):
            if abs(a[j] - a[k]) > 1e-12:
                cands.append((l[j] - l[k]) / (a[j] - a[k]))
    cands = np.clip(np.array(cands, dtype=np.float64), lb, ub)
    cv = f(cands)
    best = cands[int(np.argmin(cv))]
    # the exact candidate and the numerical search agree
    assert abs(best - res.x) <= 1e-6, (best, res.x)
    assert f(best) <= f(res.x) + 1e-12 * (1.0 + abs(f(res.x)))
    return best, f


def _relaxed_cases():
    rng = np.random.default_rng(77)
    cases = []
    for k in range(40):
        p = int(rng.integers(1, 16))
        a = rng.normal(size=p)
        if k % 5 == 0:
            a[0] = 0.0  # a zero row (its violation does not depend on u)
        l = rng.normal(size=p) * rng.choice([0.3, 1.0, 2.0])
        lb = -rng.uniform(0.5, 3.0)
        ub = rng.uniform(0.5, 3.0)
        u_des = rng.uniform(-5.0, 5.0)
        M = float(rng.choice([0.5, 1.0, 10.0, 100.0, 1000.0]))
        cases.append((a, l, lb, ub, u_des, M))
    return cases


def test_interval_relaxed_solve_matches_brute_force():
    solve = jax.jit(interval_relaxed_solve)
    n_slack = 0
    for a, l, lb, ub, u_des, M in _relaxed_cases():
        u_ref, f = _relaxed_reference(a, l, lb, ub, u_des, M)
        u, s = solve(jnp.asarray(a), jnp.asarray(l), jnp.array([lb]), jnp.array([ub]), jnp.array([u_des]), M)
        u = float(u[0])
        assert lb <= u <= ub
        assert abs(u - u_ref) <= 1e-7, (u, u_ref, M)
        assert f(u) <= f(u_ref) + 1e-12 * (1.0 + f(u_ref))
        s_ref = max(0.0, float(np.max(l - a * u)))
        assert abs(float(s) - s_ref) <= 1e-9
        n_slack += s_ref > 1e-6
    assert n_slack >= 10  # the relaxation is exercised, not only feasible cases


def test_interval_relaxed_solve_eager_equals_jit():
    a, l, lb, ub, u_des, M = _relaxed_cases()[3]
    args = (jnp.asarray(a), jnp.asarray(l), jnp.array([lb]), jnp.array([ub]), jnp.array([u_des]))
    u1, s1 = interval_relaxed_solve(*args, M)
    u2, s2 = jax.jit(interval_relaxed_solve)(*args, M)
    np.testing.assert_allclose(u1, u2, atol=1e-12)
    np.testing.assert_allclose(s1, s2, atol=1e-12)


# ---------------------------------------------------------------------------
# interval backend under vmap
# ---------------------------------------------------------------------------
def test_interval_backend_vmap_equals_per_problem_calls():
    rng = np.random.default_rng(9)
    B, p = 48, 12
    probs = []
    for b in range(B):
        if b % 4 == 3:
            prob = infeasible_qp(rng, 1, p, "farkas" if b % 8 == 3 else "box")
        else:
            prob, _ = random_qp(rng, 1, p, KINDS[b % 3])
        probs.append(prob)
    batch = tuple(jnp.asarray(np.stack([pr[k] for pr in probs])) for k in range(6))
    be = get_backend("interval", 1)
    vsol = jax.vmap(be.solve)(*batch)
    jvsol = jax.jit(jax.vmap(be.solve))(*batch)
    assert vsol.u.shape == (B, 1) and vsol.status.shape == (B,)
    single = jax.jit(be.solve)
    statuses = []
    for b, prob in enumerate(probs):
        sol = single(*_jnp(prob))
        statuses.append(int(sol.status))
        for vs in (vsol, jvsol):
            assert int(vs.status[b]) == int(sol.status), b
            np.testing.assert_allclose(np.asarray(vs.u[b]), np.asarray(sol.u), atol=1e-14, rtol=0)
    assert statuses.count(QPStatus.INFEASIBLE) == B // 4
    assert statuses.count(QPStatus.SOLVED) == B - B // 4
