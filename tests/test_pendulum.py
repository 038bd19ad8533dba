"""The implicit filter on the paper's pendulum (Sec. III-C): guarantees and failure behaviour."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.flow import integrate
from safefilter.qp import QPBackend, QPResult, QPStatus

T, DT = 5.0, 0.01


@pytest.fixture(scope="module")
def filt(pend):
    return pend.filter(T, DT)


@pytest.fixture(scope="module")
def sbi_states(pend):
    """A grid of states inside the SBI (T = 5), with a small margin."""
    _, _, G = sf.grid_2d(pend.safety.lower * 0.97, pend.safety.upper * 0.97, 9)
    G = G.reshape(-1, 2)
    v = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, T, DT, G)
    return G[np.asarray(v.value) > 1e-3]


def test_backup_set_is_inside_the_safety_set_and_invariant(pend):
    rep = pend.report
    assert rep.verified and rep.max_vdot_on_boundary < 0
    b = pend.backup_set
    a = np.linspace(0, 2 * np.pi, 720)
    L = np.linalg.cholesky(np.linalg.inv(b.P))
    pts = np.sqrt(b.level) * (L @ np.stack([np.cos(a), np.sin(a)])).T
    assert np.all(np.abs(pts) < np.pi)
    f_cl = pend.system.closed_loop(pend.backup)
    traj = np.asarray(integrate(f_cl, jnp.asarray(pts), 0.01, 2000))
    hb = b.level - np.einsum("bti,ij,btj->bt", traj, b.P, traj)
    assert hb.min() >= -1e-9  # 20 s under u_b from the boundary: never leaves S_b


def test_sbi_is_forward_invariant_under_the_backup_law(pend, sbi_states):
    """Props. 2 and 6: phi_t(x) stays in S_T (and in the safety set) for x in S_T."""
    assert len(sbi_states) > 20
    f_cl = pend.system.closed_loop(pend.backup)
    traj = np.asarray(integrate(f_cl, jnp.asarray(sbi_states), DT, 2000))  # 20 s
    assert np.all(np.abs(traj) <= np.pi)
    later = traj[:, ::100].reshape(-1, 2)  # every 1 s
    v = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, T, DT, later)
    assert float(np.min(v.value)) >= -1e-9


def test_states_outside_the_sbi_exist_and_leave_under_backup(pend):
    """The SBI is a strict subset: some box states are not in it (the check above can fail)."""
    _, _, G = sf.grid_2d(pend.safety.lower, pend.safety.upper, 41)
    v = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, T, DT, G.reshape(-1, 2))
    inside = np.asarray(v.inside)
    assert 0.3 < inside.mean() < 0.9


@pytest.mark.parametrize("interpolate", [1, 10])
def test_closed_loop_stays_safe_under_adversarial_commands(pend, filt, sbi_states, adversarial_inputs, interpolate):
    """From a grid inside the SBI, u_des = +max, -max, random bang-bang: 20 s, never outside the box
    (also with RK4 steps of 0.1 s and Hermite dense output at the 0.01 s constraint times)."""
    filt = filt if interpolate == 1 else pend.filter(T, DT, interpolate=interpolate)
    steps = 2000
    rng = np.random.default_rng(0)
    U = adversarial_inputs(len(sbi_states), steps, rng)
    X0 = np.concatenate([sbi_states] * 3)
    r = sf.simulate_batch(pend.system, filt, X0, U, DT)
    margin = np.pi - np.abs(r.x)
    assert margin.min() >= -1e-6, f"left the safety set by {-margin.min():.2e}"
    assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.5)
    # the adversary is actually resisted: the filter intervened a lot
    assert np.mean(np.abs(r.u - U) > 1e-6) > 0.2


def test_unfiltered_adversary_leaves_the_safety_set(pend):
    """Without the filter the same commands drive the pendulum out (so the test above means something)."""
    r = sf.simulate(pend.system, None, np.array([0.5, 0.0]), 10.0, DT, nominal=lambda t, x: np.array([1.5]))
    assert np.max(np.abs(r.x)) > np.pi


def test_minimally_invasive_far_from_the_boundary(pend, filt):
    """u_act == u_des when the backup trajectory stays far from every boundary."""
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.4, 0.4, size=(300, 2))
    v = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, T, DT, X)
    far = (np.asarray(v.h_trajectory) > 2.0) & (np.asarray(v.h_backup_end) > 0.5 * pend.backup_set.level)
    assert far.sum() > 50
    for x in X[far][:60]:
        ud = rng.uniform(-0.2, 0.2, size=1)
        u, info = filt(x, ud)
        assert info.status == sf.FilterStatus.OK
        assert abs(u[0] - ud[0]) <= 1e-12


def test_intervenes_near_the_boundary(pend, filt):
    u, info = filt(np.array([2.5, 1.0]), np.array([1.5]))
    assert u[0] < 1.5 - 1e-3 or info.status != sf.FilterStatus.OK


def test_infeasible_falls_back_to_the_backup_law(pend, filt):
    x = np.array([3.0, 3.0])  # outside the SBI, heading out of the box
    u, info = filt(x, np.array([1.5]))
    assert info.status == sf.FilterStatus.FALLBACK_INFEASIBLE
    assert u[0] == pytest.approx(float(pend.backup(jnp.asarray(x))[0]), abs=1e-12)
    assert np.allclose(u, info.u_backup)


def test_relaxed_mode_reports_slack(pend):
    f = pend.filter(T, DT, relax=1e4)
    u, info = f(np.array([3.0, 3.0]), np.array([1.5]))
    assert info.status == sf.FilterStatus.RELAXED and info.slack > 0
    assert abs(u[0]) <= 1.5 and np.isfinite(u[0])
    u2, info2 = f(np.array([0.1, 0.0]), np.array([0.1]))
    assert info2.status == sf.FilterStatus.OK and info2.slack == 0


class _Broken(QPBackend):
    """A host solver that claims success with garbage, or fails."""

    name = "broken"

    def __init__(self, mode):
        self.mode = mode

    def solve(self, H, c, A, l, lb, ub):
        if self.mode == "nan":
            return QPResult(np.full(H.shape[0], np.nan), QPStatus.SOLVED, 3)
        if self.mode == "wrong":  # "solved" but violates the constraints: u_des passed through
            return QPResult(-np.asarray(c), QPStatus.SOLVED, 3)
        return QPResult(np.zeros(H.shape[0]), QPStatus.FAILED, 1000)


@pytest.mark.parametrize("mode", ["nan", "wrong", "fail"])
def test_solver_failure_gives_the_backup_law(pend, mode):
    f = pend.filter(T, DT, qp=_Broken(mode))
    x, ud = np.array([2.5, 1.0]), np.array([1.5])  # u_des = 1.5 violates the constraints here
    u, info = f(x, ud)
    assert info.status == sf.FilterStatus.FALLBACK_SOLVER
    assert np.allclose(u, np.clip(np.asarray(pend.backup(jnp.asarray(x))), -1.5, 1.5))
    assert u[0] != ud[0]


def test_no_recompilation_between_calls(filt, xla_compiles):
    rng = np.random.default_rng(2)
    filt(rng.uniform(-3, 3, 2), rng.uniform(-2, 2, 1))
    with xla_compiles() as n:
        for _ in range(20):
            filt(rng.uniform(-3, 3, 2), rng.uniform(-2, 2, 1))
        filt([0.1, 0.2], 0.3)  # lists and a scalar u_des: same shapes after conversion
    assert n[0] == 0


@pytest.mark.parametrize("qp", ["daqp", "qpax"])
def test_backends_agree_on_the_pendulum(pend, filt, qp):
    other = pend.filter(T, DT, qp=qp)
    rng = np.random.default_rng(3)
    n_ok = 0
    for _ in range(40):
        x, ud = rng.uniform(-3, 3, 2), rng.uniform(-1.5, 1.5, 1)
        u1, i1 = filt(x, ud)
        u2, i2 = other(x, ud)
        if i1.status == sf.FilterStatus.OK and i2.status == sf.FilterStatus.OK:
            n_ok += 1
            assert abs(u1[0] - u2[0]) < 1e-6
        elif qp == "daqp":  # an active-set solver certifies infeasibility like the exact solve
            assert i1.status == i2.status
    assert n_ok > 10


def test_theorem1_margin_bounds_fresh_samples(pend, filt):
    m = filt.margins
    assert m.kind == "rate" and m.lipschitz_exact and np.allclose(m.L_h, 1.0)
    assert np.allclose(m.eps, m.rate * DT / 2)
    assert np.all(m.rate <= m.L_h * m.L_phi + 1e-12)
    f_cl = pend.system.closed_loop(pend.backup)
    X = jnp.asarray(np.random.default_rng(9).uniform(-np.pi, np.pi, (50000, 2)))
    speeds = np.asarray(jax.vmap(lambda x: jnp.linalg.norm(f_cl(x)))(X))
    rates = np.asarray(jax.vmap(lambda x: jnp.abs(jax.jacfwd(pend.safety.h)(x) @ f_cl(x)))(X))
    assert speeds.max() <= m.L_phi
    assert np.all(rates.max(axis=0) <= m.rate)
    paper = pend.filter(T, DT, epsilon="theorem1-lipschitz").margins
    assert np.allclose(paper.eps, paper.L_h * paper.L_phi * DT / 2) and np.all(paper.eps >= m.eps)


def test_simulate_batch_matches_simulate(pend, filt):
    x0 = np.array([1.0, -0.5])
    U = np.full((1, 200, 1), 0.8)
    rb = sf.simulate_batch(pend.system, filt, x0[None], U, DT)
    rs = sf.simulate(pend.system, filt, x0, 2.0, DT, nominal=U[0])
    assert np.allclose(rb.x[0], rs.x, atol=1e-10)
    assert np.allclose(rb.u[0], rs.u, atol=1e-10)
