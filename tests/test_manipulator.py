"""The manipulator app (Sec. VII-B): exact backup closed loop, torque rows, human update argument, backup set,
and the filter on the IRB 6640 (one build, small)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safefilter.apps.manipulator.model import irb6640, ur10
from safefilter.apps.manipulator.safety import N_Q, BatchedRows, Human, ManipulatorFilter
from safefilter.filters import FilterStatus
from safefilter.sets import Set


@pytest.fixture(scope="module")
def mf():
    return ManipulatorFilter(irb6640())


def _states(mf, count, seed=0):
    lo, hi = mf.domain()
    return lo + (hi - lo) * np.random.default_rng(seed).random((count, lo.size))


@pytest.mark.parametrize("arm", [irb6640, ur10])
def test_exact_closed_loop_equals_f_plus_g_ub_where_torques_are_feasible(arm):
    mf = ManipulatorFilter(arm())
    X = jnp.asarray(_states(mf, 400))
    rows = jax.jit(jax.vmap(mf.torque_set().h))(X)
    ok = np.all(np.asarray(rows) >= 0, axis=1)
    assert ok.sum() > 50  # the test means something
    full = jax.jit(jax.vmap(mf.system.closed_loop(mf.backup)))(X[ok])
    exact = jax.jit(jax.vmap(mf.closed_loop))(X[ok])
    np.testing.assert_allclose(full, exact, atol=1e-9, rtol=0)
    U = jax.jit(jax.vmap(mf.backup))(X[ok])
    assert np.all(np.abs(U) <= mf.arm.tau_max)  # feasible rows <=> u_b in U


def test_human_update_only_grows_the_safety_set(mf):
    """The paper's update argument: a new measurement c1 within v_max (t1 - t0) of c0 restarts the clock and
    the new complement contains the old one (h_new(q, s) >= h_old(q, s + t1 - t0) for every q, s >= 0)."""
    rng = np.random.default_rng(4)
    hs = jax.jit(lambda x, c: mf.human_set().bind({"human": c}).h(x))
    for _ in range(300):
        x = _states(mf, 1, int(rng.integers(1 << 30)))[0]
        c0, dt, ang = rng.uniform(-4, 4, 2), rng.uniform(0, 1), rng.uniform(0, 2 * np.pi)
        c1 = c0 + rng.uniform(0, 1) * mf.human.v_max * dt * np.array([np.cos(ang), np.sin(ang)])
        s = rng.uniform(0, 1.5)
        x_old, x_new = x.copy(), x.copy()
        x_old[-1], x_new[-1] = s + dt, s
        assert np.all(np.asarray(hs(x_new, c1)) >= np.asarray(hs(x_old, c0)) - 1e-9)


def test_corrected_54_ellipsoid_breaks_the_update_argument():
    """Why the capsule is the default: the ellipsoid's shift by v_max dt is not matched near its top, so a
    point safe for the old measurement can be unsafe for the new one (the safety set shrinks)."""
    hum = Human(shape="ellipsoid")
    r0, H = hum.r0, hum.height
    zeta = 0.9
    p = jnp.asarray([[1.0 + 0.99 * r0 * np.sqrt(1 - zeta ** 2), 0.0, H / 2 * (1 + zeta)]])
    h_old = float(hum.clearance(p, jnp.zeros(1), jnp.zeros(2), 1.0)[0])  # measured at c0 = 0, 1 s ago
    h_new = float(hum.clearance(p, jnp.zeros(1), jnp.asarray([1.0, 0.0]), 0.0)[0])  # now at 1 m = v_max * 1 s
    assert h_old > 0 > h_new
    cap = Human()
    assert float(cap.clearance(p, jnp.zeros(1), jnp.asarray([1.0, 0.0]), 0.0)[0]) >= \
        float(cap.clearance(p, jnp.zeros(1), jnp.zeros(2), 1.0)[0]) - 1e-12


def test_backup_set_invariant_and_inside_the_safety_set(mf):
    S_b = mf.backup_set()
    lo, hi = S_b.bounds()
    X = lo + (hi - lo) * np.random.default_rng(5).random((3000, lo.size))
    X = X[np.asarray(jax.vmap(S_b.contains)(jnp.asarray(X)))]
    assert len(X) > 50
    safe = mf.safety_set().bind({"human": jnp.asarray([0.0, 0.0])})  # human at the base: only the union helps
    f = jax.vmap(mf.closed_loop)

    @jax.jit
    def worst(Y):  # 1.5 s of RK4 at 0.01: the smallest h_b and h along the way
        def step(Y, _):
            k1 = f(Y); k2 = f(Y + 0.005 * k1); k3 = f(Y + 0.005 * k2); k4 = f(Y + 0.01 * k3)  # noqa: E702
            Y = Y + 0.01 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            return Y, (jnp.min(jax.vmap(S_b.h)(Y)), jnp.min(jax.vmap(safe.h)(Y)))

        return jax.lax.scan(step, Y, None, length=150)[1]

    hb, h = worst(jnp.asarray(X))
    assert float(jnp.min(hb)) >= -1e-9 and float(jnp.min(h)) >= -1e-9


@pytest.mark.parametrize("arm, shape", [(irb6640, "capsule"), (ur10, "capsule"), (irb6640, "ellipsoid")])
def test_structure_of_arrays_rows_equal_the_per_state_jvp(arm, shape):
    """The rows' fast path (soa.py: h_batch and rates in one elementwise pass over all states) computes the same
    values and directional derivatives as h of one state through safefilter.robots and its JVP (Set's default)."""
    mf = ManipulatorFilter(arm(), Human(shape=shape))
    X = jnp.asarray(_states(mf, 64, seed=5))
    W = jnp.asarray(np.random.default_rng(6).normal(size=X.shape))
    c = jnp.asarray([1.3, -0.4])
    for part in (mf.human_set().bind({"human": c}), mf.torque_set()):
        h, dh = jax.jit(part.rates)(X, W)
        h0, dh0 = jax.jit(lambda X, W, part=part: Set.rates(part, X, W))(X, W)
        np.testing.assert_allclose(h, h0, rtol=0, atol=1e-12 * (1 + float(jnp.max(jnp.abs(h0)))))
        np.testing.assert_allclose(dh, dh0, rtol=0, atol=1e-10 * (1 + float(jnp.max(jnp.abs(dh0)))))
        np.testing.assert_allclose(jax.jit(part.h_batch)(X), h0, rtol=0, atol=1e-12 * (1 + float(jnp.max(jnp.abs(h0)))))
    with pytest.raises(TypeError):
        mf.human_set().h(X[0])  # parametric: bind the human's position first


@pytest.mark.parametrize("where", ["h", "dh"])
def test_fast_rows_fault_injection_falls_back(mf, monkeypatch, where):
    """A NaN from the fast rows (one component at one constraint time, in h or in its directional derivatives):
    the filter never returns NaN and never answers OK; it applies the backup law and says so, whether the
    command would pass (human far) or the QP acts (human close)."""
    rates = BatchedRows.rates

    def nan_rates(self, X, W):
        h, dh = rates(self, X, W)
        k = X.shape[0] // 2
        return (h.at[0, k].set(jnp.nan), dh) if where == "h" else (h, dh.at[0, k].set(jnp.nan))

    monkeypatch.setattr(BatchedRows, "rates", nan_rates)
    filt = mf.make(horizon=0.3, dt=0.01, epsilon=0.01, check_backup_set=False, stride=3, working_set_rounds=1)
    x = np.concatenate([mf.arm.home, np.zeros(N_Q), [0.0]])
    x[1], x[2], x[7] = 0.5, -0.9, 0.3
    push = np.array([0.0, 4000.0, 2000.0, 0.0, 0.0, 0.0])
    for c in ((2.6, 0.0), (8.0, 8.0)):
        u, info = filt(x, push, params={"human": np.array(c)})
        assert np.all(np.isfinite(u)) and int(info.status) == FilterStatus.FALLBACK_NONFINITE  # fell back, said why
        np.testing.assert_allclose(u, np.clip(info.u_backup, -mf.arm.tau_max, mf.arm.tau_max))


def test_filter_keeps_the_arm_away_and_verifies_every_row(mf):
    filt = mf.make(horizon=0.5, dt=0.01, epsilon=0.01, check_backup_set=False, stride=5,  # S_b: the test above
                   working_set_rounds=1)
    x = np.concatenate([mf.arm.home, np.zeros(N_Q), [0.0]])
    x[1], x[2] = 0.3, -1.4  # just outside the backup box (53), at rest
    u_des = np.asarray(jax.jit(mf.backup)(x))  # the backup torques: they bring it into S_b within T
    u, info = filt(x, u_des, params={"human": np.array([8.0, 8.0])})
    assert int(info.status) == 0 and bool(info.extra.converged)  # nothing near: every row verified, passed
    np.testing.assert_allclose(u, u_des, atol=1e-6 * mf.arm.tau_max.max())
    # the human touching the lower arm (x outside S, and h cannot rise at once from rest): the QP is
    # infeasible, the filter says so and applies the backup law, never u_des as "OK"
    h0 = float(jnp.min(mf.safety_set().bind({"human": jnp.asarray([1.0, 0.0])}).h(jnp.asarray(x))))
    assert h0 < 0
    u, info = filt(x, u_des, params={"human": np.array([1.0, 0.0])})
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= mf.arm.tau_max + 1e-9)
    assert int(info.status) in (2, 3)
    np.testing.assert_allclose(u, np.clip(info.u_backup, -mf.arm.tau_max, mf.arm.tau_max))
    with pytest.raises(ValueError):
        filt(x, u_des, params={"human": np.array([np.nan, 0.0])})


# --------------------------------------------------------------------------- campaign (safefilter verify manipulator)


def test_campaign_keep_out_puts_the_human_beyond_the_folded_arm(mf):
    """keep_out (tube radius + r0 + 0.1) is what makes the union safety set imply physical clearance: with joints
    2, 3 anywhere in the box (53) and the human's body at keep_out, no sphere touches it (other samples than
    tube_radius's)."""
    from safefilter.apps.manipulator.campaign import tube_radius

    keep = tube_radius(mf) + mf.human.r0 + 0.1
    rng = np.random.default_rng(11)
    Q = rng.uniform(-np.pi, np.pi, (4000, N_Q))
    Q[:, 1:3] = mf.arm.backup_q + mf.arm.backup_half * rng.uniform(-1, 1, (4000, 2))
    body = Human(mf.human.r0, mf.human.height, 0.0)
    ang = rng.uniform(0, 2 * np.pi, 4000)
    C = keep * np.column_stack([np.cos(ang), np.sin(ang)])
    rho = jnp.asarray(mf.arm.sphere_radius)
    clear = jax.jit(jax.vmap(lambda q, c: jnp.min(body.clearance(mf.sphere_centres(q), rho, c, 0.0))))(
        jnp.asarray(Q), jnp.asarray(C))
    assert float(jnp.min(clear)) > 0.0
    assert 1.2 < keep < 2.5  # the IRB's folded arm reaches ~1.5 m


def test_campaign_scene_walks_at_v_max_outside_keep_out_and_cycles_targets(mf):
    from safefilter.apps.manipulator.campaign import HumanTaskScene

    targets = np.array([np.full(6, 0.1 * j) for j in range(4)])
    scene = HumanTaskScene(mf, targets, keep_out=1.9, box=3.5, leg=0.5, hold=(0.2, 0.4))
    W = scene.draw(np.random.default_rng(3), 800, 0.005)  # 4 s
    assert W.shape == (800, scene.width)
    C, C1 = W[:, :2], W[:, 2:4]
    np.testing.assert_allclose(C1[:-1], C[1:])  # the next row's measurement is this row's "next"
    step = np.linalg.norm(C1 - C, axis=1)
    assert np.all(step <= mf.human.v_max * 0.005 + 1e-12) and np.median(step) > 0.9 * mf.human.v_max * 0.005
    assert np.min(np.linalg.norm(C, axis=1)) >= 1.9 - 1e-9 and np.max(np.abs(C)) <= 3.5 + 1e-9
    assert np.linalg.norm(C[0]) <= 1.9 + 1.5 + 1e-9  # starts near the arm
    seen = [int(round(v * 10)) for v in W[:, 4]]
    assert len(set(seen)) >= 3 and all((b - a) % 4 in (0, 1) for a, b in zip(seen[:-1], seen[1:]))  # cycle order
    # jump restarts the clock; the true h: body at clock 0 (the row does not grow with x[12]), torque rows last
    x = jnp.concatenate([jnp.asarray(mf.arm.home), jnp.zeros(N_Q), jnp.array([0.7])])
    assert float(scene.jump(x, W[0])[12]) == 0.0
    h = scene.h(x, jnp.asarray(W[0]), 0.5)
    assert h.shape == (len(mf.arm.sphere_radius) + 6,)
    np.testing.assert_allclose(h, scene.h(x.at[12].set(0.0), jnp.asarray(W[0]), 0.5), atol=0)


def test_tiny_manipulator_campaign_through_the_runner():
    """Two trials of 0.05 s through run_campaign (T = 0.5 s, numeric eps: the CI-sized filter)."""
    from safefilter.verify import run_campaign

    from safefilter.apps.manipulator.campaign import setup

    s = setup(horizon=0.5, dt=0.01, stride=5, epsilon=0.01, check_backup_set=False)
    r = run_campaign(s, trials=2, duration=0.05, dt=0.005, adversaries=("nominal",), chunk=2, progress=False,
                     worst=False)  # one compile: the worst trial's re-simulation is tested in test_verify_scene
    assert r.trials == 2 and sum(r.status_counts.values()) == 2 * 10 and r.bad_outputs == 0
    assert r.violations == 0 and r.min_h > 0  # starts at rest in S_b with the human beyond keep_out
    assert r.settings["scene"].startswith("HumanTaskScene(irb6640")
    w = r.worst
    assert w["scene"].shape == (10, 10) and w["feedback"] == 1.0
    assert np.min(np.linalg.norm(w["scene"][:, :2], axis=1)) >= s.meta["keep_out"] - 1e-9
