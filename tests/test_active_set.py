"""The in-JAX dual active-set QP (qp/active_set.py) against quadprog and DAQP and against
KKT conditions checked here, on diagonal-H problems like the filters': random,
box-clipped start infeasible, degenerate (duplicate rows, rows parallel to
bounds, more than d constraints active); infeasible problems; jit + vmap; NaN
data; iteration exhaustion; warm starts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import nnls
from test_qp import infeasible_qp, random_qp

from safefilter.qp import QPStatus, get_backend
from safefilter.qp.active_set import active_set_solve

AGREE_TOL = 1e-8  # |z - z_oracle|_inf
KKT_TOL = 1e-8  # stationarity, complementarity (relative to 1 + |grad|), primal feasibility
DIMS = (2, 3, 6, 13)
ROWS = (5, 20, 60)
KINDS = ("interior", "active", "box", "far", "duplicate", "parallel", "overfull")
REPS = 6  # 4 dims x 3 row counts x 7 kinds x 6 = 504 problems

SOLVE = jax.jit(active_set_solve)
BATCH = jax.jit(jax.vmap(active_set_solve))


def diag_qp(rng, d, p, kind):
    """(H, c, A, l, lb, ub) feasible, H diagonal with spread 1..100, and the known answer or None.

    interior/active/box: test_qp's problems with H made diagonal; far: the
    target far outside, so the box-clipped start violates rows; duplicate:
    rows repeated; parallel: rows a multiple of a unit vector, some tight at a
    bound; overfull: d + 2 rows and a bound through the answer z*, multipliers
    >= 0 built in (z* known).
    """
    (H, c, A, l, lb, ub), u0 = random_qp(rng, d, p, kind if kind in ("interior", "active", "box") else "active")
    target, known = np.linalg.solve(H, -c), None
    h = 10.0 ** rng.uniform(0.0, 2.0, d)
    if kind == "far":
        target = u0 + 100.0 * rng.normal(size=d)
    elif kind == "duplicate":
        k = max(1, p // 3)
        A[-k:], l[-k:] = A[:k], l[:k]  # exact copies
    elif kind == "parallel":
        for i in range(min(p, 2 * d)):
            j, s = i % d, rng.uniform(0.5, 3.0) * (1 if i < d else -1)
            A[i] = 0.0
            A[i, j] = s
            l[i] = s * (lb[j] if s > 0 else ub[j]) if i % 3 == 0 else s * u0[j] - rng.exponential(0.3)
    elif kind == "overfull":
        k = min(p, d + 2)
        z = u0.copy()
        z[0] = lb[0]  # a bound active too
        l = A @ z - 0.05 - rng.exponential(0.5, p)
        l[:k] = A[:k] @ z  # k > d rows through z (when p allows)
        lam = rng.uniform(0.0, 2.0, k) * (rng.random(k) < 0.7)
        grad = A[:k].T @ lam + np.eye(d)[0] * rng.uniform(0.0, 1.0)  # = H z + c at the optimum
        target = z - grad / h
        known = z
    return (np.diag(h), -h * target, A, l, lb, ub), known


def kkt(prob, z):
    """Residuals at z: primal (scaled rows, box), stationarity and complementarity of the NNLS multipliers."""
    H, c, A, l, lb, ub = prob
    d = z.shape[0]
    G = np.vstack([A, np.eye(d), -np.eye(d)])
    g = np.concatenate([l, lb, -ub])
    slack = (G @ z - g) / np.maximum(1.0, np.linalg.norm(G, axis=1))
    active = slack <= 1e-9
    grad = H @ z + c
    lam = nnls(G[active].T, grad)[0] if active.any() else np.zeros(0)
    scale = 1.0 + np.max(np.abs(grad))
    return dict(primal=max(0.0, -slack.min()),
                stationarity=np.max(np.abs(G[active].T @ lam - grad)) / scale,
                complementarity=np.max(np.abs(lam * slack[active]), initial=0.0) / scale)


def _jnp(prob):
    return tuple(jnp.asarray(a, jnp.float64) for a in prob)


def _stack(probs):
    return tuple(jnp.asarray(np.stack(x), jnp.float64) for x in zip(*probs))


@pytest.fixture(scope="module")
def suite():
    """{(d, p): (problems, known answers, oracle answers)}; oracle = quadprog, else DAQP, else the known z*."""
    qp, dq = get_backend("quadprog", 2), get_backend("daqp", 2)
    out = {}
    for d in DIMS:
        for p in ROWS:
            rng = np.random.default_rng(100 * d + p)
            probs, known, ref = [], [], []
            for kind in KINDS:
                for _ in range(REPS):
                    prob, z = diag_qp(rng, d, p, kind)
                    a, b = qp.solve(*prob), dq.solve(*prob)
                    if a.status == QPStatus.SOLVED and b.status == QPStatus.SOLVED:
                        np.testing.assert_allclose(a.u, b.u, atol=1e-7)  # the oracles agree
                    r = a.u if a.status == QPStatus.SOLVED else b.u if b.status == QPStatus.SOLVED else z
                    assert r is not None, (d, p, kind)
                    probs.append(prob)
                    known.append(z)
                    ref.append(np.asarray(r))
            out[(d, p)] = (probs, known, ref)
    return out


@pytest.mark.parametrize("d", DIMS)
def test_agrees_with_quadprog_and_daqp_and_meets_kkt(suite, d):
    n = 0
    for p in ROWS:
        probs, known, ref = suite[(d, p)]
        res = BATCH(*_stack(probs))
        for i, prob in enumerate(probs):
            who = (d, p, KINDS[i // REPS])
            assert int(res.status[i]) == QPStatus.SOLVED, who
            z = np.asarray(res.u[i])
            np.testing.assert_allclose(z, ref[i], atol=AGREE_TOL, rtol=0, err_msg=str(who))
            if known[i] is not None:
                np.testing.assert_allclose(z, known[i], atol=AGREE_TOL, rtol=0, err_msg=str(who))
            r = kkt(prob, z)
            assert max(r.values()) <= KKT_TOL, (who, r)
            n += 1
    assert n == len(ROWS) * len(KINDS) * REPS


def test_suite_has_infeasible_starts_and_more_active_than_d(suite):
    """The suite exercises what it claims: box-clipped starts violating rows, > d active constraints."""
    clip_bad = over = 0
    for (d, p), (probs, _, ref) in suite.items():
        for (H, c, A, l, lb, ub), z in zip(probs, ref):
            zc = np.clip(-c / np.diag(H), lb, ub)
            clip_bad += np.min(A @ zc - l) < -1e-6
            G = np.vstack([A, np.eye(d), -np.eye(d)])
            g = np.concatenate([l, lb, -ub])
            over += np.sum(np.abs(G @ z - g) <= 1e-9) > d
    assert clip_bad >= 250 and over >= 40, (clip_bad, over)


def test_single_jit_matches_vmap_on_1000_problems():
    rng = np.random.default_rng(7)
    probs = [diag_qp(rng, 6, 20, KINDS[i % len(KINDS)])[0] for i in range(1000)]
    batch = BATCH(*_stack(probs))
    for i, prob in enumerate(probs):
        one = SOLVE(*_jnp(prob))
        assert int(one.status) == int(batch.status[i]) == QPStatus.SOLVED
        np.testing.assert_allclose(np.asarray(one.u), np.asarray(batch.u[i]), atol=1e-10, rtol=0)  # summation order differs
        if KINDS[i % len(KINDS)] in ("interior", "active", "box", "far"):  # degenerate ones: W is not unique
            assert np.array_equal(np.asarray(one.active), np.asarray(batch.active[i]))


def test_infeasible_is_never_solved():
    rng = np.random.default_rng(4242)
    n_inf = 0
    for d in DIMS:
        for p in (20, 60):
            for kind in ("farkas", "box"):
                H, c, A, l, lb, ub = infeasible_qp(rng, d, p, kind)
                res = SOLVE(*_jnp((np.diag(np.diag(H)), c, A, l, lb, ub)))
                assert int(res.status) in (QPStatus.INFEASIBLE, QPStatus.FAILED), (d, p, kind)
                assert np.all(np.isfinite(np.asarray(res.u)))
                n_inf += int(res.status) == QPStatus.INFEASIBLE
    # hand-made: contradictory rows, a zero row with l > 0, an empty box
    e = np.eye(2)
    for A, l, lb, ub in [(np.array([[1.0, 1.0], [-1.0, -1.0]]), np.array([1.0, 0.0]), -2 * np.ones(2), 2 * np.ones(2)),
                         (np.zeros((1, 2)), np.ones(1), -np.ones(2), np.ones(2)),
                         (np.ones((1, 2)), np.zeros(1), np.ones(2), -np.ones(2))]:
        res = SOLVE(*_jnp((e, np.zeros(2), A, l, lb, ub)))
        assert int(res.status) == QPStatus.INFEASIBLE
        n_inf += 1
    assert n_inf >= 16  # the method certifies these, it does not merely give up


def test_nan_and_bad_data_fail_without_nan_answers():
    rng = np.random.default_rng(3)
    prob, _ = diag_qp(rng, 3, 10, "active")
    H, c, A, l, lb, ub = prob
    bad = []
    for where in ("row", "l", "c", "H"):
        H2, c2, A2, l2 = H.copy(), c.copy(), A.copy(), l.copy()
        {"row": lambda: A2.__setitem__((4, 1), np.nan), "l": lambda: l2.__setitem__(2, np.nan),
         "c": lambda: c2.__setitem__(0, np.inf), "H": lambda: H2.__setitem__((0, 1), 0.5)}[where]()
        bad.append((H2, c2, A2, l2, lb, ub))
    for prob2 in bad:
        for res in (SOLVE(*_jnp(prob2)), BATCH(*_stack([prob2, prob]))):
            status = np.atleast_1d(np.asarray(res.status))
            assert status[0] == QPStatus.FAILED
            assert np.all(np.isfinite(np.asarray(res.u)))
        assert int(BATCH(*_stack([prob2, prob])).status[1]) == QPStatus.SOLVED  # a bad neighbour changes nothing


def test_infinite_bounds_and_rows_are_allowed():
    e = np.eye(2)
    prob = (e, np.array([-3.0, 0.0]), np.array([[-1.0, 0.0], [0.0, 1.0]]), np.array([-1.0, -np.inf]),
            np.array([-np.inf, -np.inf]), np.array([np.inf, np.inf]))
    res = SOLVE(*_jnp(prob))
    assert int(res.status) == QPStatus.SOLVED
    np.testing.assert_allclose(np.asarray(res.u), [1.0, 0.0], atol=1e-14)
    assert list(np.asarray(res.active)) == [True, False]


def test_iteration_exhaustion_fails():
    rng = np.random.default_rng(11)
    prob, _ = diag_qp(rng, 6, 20, "far")
    full = SOLVE(*_jnp(prob))
    assert int(full.status) == QPStatus.SOLVED and int(full.iterations) >= 3
    short = jax.jit(lambda *a: active_set_solve(*a, max_iter=int(full.iterations) - 1))(*_jnp(prob))
    assert int(short.status) == QPStatus.FAILED
    assert np.all(np.isfinite(np.asarray(short.u)))


def test_warm_start_from_the_active_set():
    """The previous answer's active rows as warm start: same answer, no more iterations (usually fewer)."""
    rng = np.random.default_rng(12)
    probs = [diag_qp(rng, 6, 60, "far")[0] for _ in range(50)]
    cold = BATCH(*_stack(probs))
    warm = jax.jit(jax.vmap(lambda *a: active_set_solve(*a[:6], warm=a[6])))(*_stack(probs), cold.active)
    np.testing.assert_allclose(np.asarray(warm.u), np.asarray(cold.u), atol=1e-10)
    assert np.all(np.asarray(warm.status) == QPStatus.SOLVED)
    assert np.all(np.asarray(warm.iterations) <= np.asarray(cold.iterations))
    assert np.sum(warm.iterations) < np.sum(cold.iterations)


def test_registered_backend():
    be = get_backend("active_set", 3)
    assert be.name == "active_set" and be.in_jax
    rng = np.random.default_rng(5)
    prob, _ = diag_qp(rng, 3, 12, "active")
    res = jax.jit(be.solve)(*_jnp(prob))
    assert len(res) == 3 and int(res.status) == QPStatus.SOLVED
    np.testing.assert_allclose(np.asarray(res.u), get_backend("quadprog", 3).solve(*prob).u, atol=AGREE_TOL)


def test_two_input_filter_with_active_set_matches_daqp():
    """qp='active_set' in a filter with m = 2 (the whole call in JAX) gives DAQP's answers and statuses."""
    from test_safety_defects import _filter2

    ours, host = _filter2(qp="active_set"), _filter2(qp="daqp")
    assert ours.step is not None  # in-JAX path
    rng = np.random.default_rng(21)
    for x, u_des in zip(rng.uniform(-0.9, 0.9, (30, 2)), rng.uniform(-2.0, 2.0, (30, 2))):
        (u, info), (u_ref, info_ref) = ours(x, u_des), host(x, u_des)
        assert info.status == info_ref.status
        np.testing.assert_allclose(u, u_ref, atol=1e-7)
