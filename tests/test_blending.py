"""The scalable (blending) filter of Sec. VI on the pendulum: (45), safety, info, errors, conservativeness.

Setup: pendulum.make((3, 3)), T = 5, dt = 0.01 for every closed loop (no coarser filter steps),
normalisation of apps/pendulum/blending.py (scale = 1 rad, scale_b = level / 2).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.apps.pendulum import blending as pb
from safefilter.filters.base import FilterStatus
from safefilter.filters.blending import BlendingFilter, _check_switching

T, DT = 5.0, 0.01
SWITCHINGS = ["ramp6", "damped", "exp"]


@pytest.fixture(scope="module")
def filters(pend):
    return {sw: pb.blending_filter(pend, T, DT, sw) for sw in SWITCHINGS}


@pytest.fixture(scope="module")
def qp(pend):
    return pend.filter(T, DT)


@pytest.fixture(scope="module")
def box_values(pend):
    """Box grid states with (normalised SBI value H, h_{S_T}, h_b(x_T)) from the analysis module."""
    _, _, G = sf.grid_2d(pend.safety.lower, pend.safety.upper, 41)
    G = G.reshape(-1, 2)
    v = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, T, DT, G)
    hs, hb = np.asarray(v.h_trajectory), np.asarray(v.h_backup_end)
    H = np.minimum(hs / pb.SCALE, hb / (pb.SCALE_B_FRACTION * pend.backup_set.level))
    return G, H, hs, hb


def _backup(pend, x):
    return np.clip(np.asarray(pend.backup(jnp.asarray(x))), -1.5, 1.5)


# --------------------------------------------------------------------------- (45) and the switching functions

@pytest.mark.parametrize("sw", SWITCHINGS)
def test_switching_functions_satisfy_45_and_stay_in_0_1(filters, sw):
    lam = filters[sw]._lambda
    for d in (-50.0, -1.0, 0.0, 1.0, 50.0):
        assert float(lam(jnp.float64(0.0), jnp.float64(d))) == 1.0
    _check_switching(lam)  # the construction-time check of callables accepts the built-ins


def test_switching_formulas(filters):
    h = jnp.float64(0.3)
    assert float(filters["ramp6"]._lambda(h, 0.0)) == pytest.approx(0.7 ** 6, rel=1e-14)
    assert float(filters["ramp6"]._lambda(jnp.float64(1.2), 0.0)) == 0.0
    assert float(filters["exp"]._lambda(h, 0.0)) == pytest.approx(np.exp(-3 * 0.3 / 1.0), rel=1e-14)
    z = filters["damped"].zeta
    lam = 0.7 ** 6
    assert float(filters["damped"]._lambda(h, jnp.float64(-0.5))) == pytest.approx(lam + (1 - lam) * 0.5 * z)
    assert float(filters["damped"]._lambda(h, jnp.float64(+100.0))) == 0.0  # saturated at 0
    assert float(filters["damped"]._lambda(h, jnp.float64(-100.0))) == 1.0  # saturated at 1


@pytest.mark.parametrize("bad,msg", [
    (lambda h, d: 0.9 * (1.0 - jnp.minimum(h, 1.0)) ** 6, r"violates \(45\).*dhdt=-100"),
    (lambda h, d: jnp.clip(1.0 - h - 0.1 * d, 0.0, 1.0), r"violates \(45\): lambda\(h=0, dhdt=0.1\)"),
    (lambda h, d: jnp.where(h > 0, 1.5, 1.0), r"values in \[0, 1\]"),
    (lambda h, d: float(h) < 1.0, r"failed on scalar jax arrays"),
    (lambda h, d: jnp.ones(3), r"must return a scalar"),
])
def test_callable_violating_45_or_range_is_rejected(pend, bad, msg):
    with pytest.raises(ValueError, match=msg):
        pb.blending_filter(pend, 1.0, DT, bad)


def test_valid_callable_is_used_with_the_rate(pend, filters):
    fn = lambda h, d: jnp.clip(jnp.exp(-2.0 * h) * (1.0 + 0.1 * d) - 0.1 * d, 0.0, 1.0)  # noqa: E731  (45) holds
    f = pb.blending_filter(pend, T, DT, fn)
    d = filters["damped"]  # same rollout and rate definition
    x, ud = np.array([1.0, 0.5]), np.array([1.0])
    s = pend.system
    (H, _, _), (dH, _, _) = jax.jvp(d._h_scaled, (jnp.asarray(x),), (s.dynamics(jnp.asarray(x), jnp.asarray(ud)),))
    u, info = f(x, ud)
    e = np.exp(-2.0 * max(float(H), 0.0))
    lam = float(np.clip(e * (1.0 + 0.1 * float(dH)) - 0.1 * float(dH), 0.0, 1.0))
    assert 0.0 < lam < 1.0 and info.extra.weight == pytest.approx(lam, abs=1e-12)
    assert u[0] == pytest.approx(lam * info.u_backup[0] + (1 - lam) * ud[0], abs=1e-12)


# --------------------------------------------------------------------------- behaviour on the pendulum

def test_equals_u_des_where_h_is_large(pend, filters, box_values):
    """ramp6: h/scale >= 1 -> lambda = 0 exactly -> u == u_des bit for bit; damped with zeta = 0 is ramp6."""
    G, H, _, _ = box_values
    far = G[H >= 1.0 + 1e-9]
    assert len(far) > 50
    rng = np.random.default_rng(4)
    d0 = pb.blending_filter(pend, T, DT, "damped", zeta=0.0)
    for x in far[::max(1, len(far) // 40)]:
        ud = rng.uniform(-1.5, 1.5, 1)
        u, info = filters["ramp6"](x, ud)
        assert info.status == FilterStatus.OK and info.extra.weight == 0.0 and u[0] == ud[0]
        u0, i0 = d0(x, ud)
        assert u0[0] == u[0] and i0.extra.weight == 0.0
    u, info = filters["ramp6"](far[0], np.array([7.0]))  # u_des outside U is clipped, not passed through
    assert u[0] == 1.5


@pytest.mark.parametrize("sw", SWITCHINGS)
def test_backup_law_where_h_is_not_positive(pend, filters, box_values, sw):
    """Outside the SBI (h <= 0): u = u_b(x) exactly, lambda (info.extra.weight) = 1, whatever u_des."""
    G, H, _, _ = box_values
    out = G[H <= 0.0]
    assert len(out) > 100
    rng = np.random.default_rng(5)
    for x in out[::max(1, len(out) // 30)]:
        u, info = filters[sw](x, rng.uniform(-3, 3, 1))
        assert info.status == FilterStatus.OK and info.extra.weight == 1.0
        assert u[0] == info.u_backup[0]  # bit for bit the backup input the filter evaluated
        assert u[0] == pytest.approx(_backup(pend, x)[0], abs=1e-12)  # = u_b(x) evaluated outside jit (ulp-level)


@pytest.mark.parametrize("sw", SWITCHINGS)
def test_blend_formula_and_info_fields(pend, filters, box_values, sw):
    G, H, hs, hb = box_values
    idx = np.nonzero((H > 0.05) & (H < 0.95))[0][::25]
    assert len(idx) > 5
    f = filters[sw]
    for i in idx:
        ud = np.array([0.7])
        u, info = f(G[i], ud)
        assert info.h_min == pytest.approx(hs[i], abs=1e-12) and info.h_backup_end == pytest.approx(hb[i], abs=1e-12)
        assert info.n_active == 0 and info.qp_iterations == 0 and info.status == FilterStatus.OK
        lam = info.extra.weight
        assert 0.0 <= lam <= 1.0
        if sw == "ramp6":
            assert lam == pytest.approx((1 - H[i]) ** 6, rel=1e-9)
        assert u[0] == pytest.approx(lam * _backup(pend, G[i])[0] + (1 - lam) * ud[0], abs=1e-12)


def test_damped_rate_is_the_time_derivative_of_h(pend, filters):
    """dh/dt from the single jvp equals a finite difference of h along f(x) + g(x) u_des."""
    f = filters["damped"]
    x, ud = jnp.array([1.0, 0.5]), jnp.array([1.0])
    v = pend.system.dynamics(x, ud)
    _, info = f(np.asarray(x), np.asarray(ud))
    H0 = float(f._h_scaled(x)[0])
    assert H0 >= 1.0  # so lam = 0 and lambda = sat(-zeta dh/dt)
    eps = 1e-6
    fd = (float(f._h_scaled(x + eps * v)[0]) - float(f._h_scaled(x - eps * v)[0])) / (2 * eps)
    assert fd < -0.5 and info.extra.weight < 1.0
    assert info.extra.weight == pytest.approx(-f.zeta * fd, rel=1e-5)


def test_step_is_pure_jax_and_matches_the_call(pend, filters, xla_compiles):
    f = filters["damped"]
    rng = np.random.default_rng(6)
    X, U = rng.uniform(-3, 3, (20, 2)), rng.uniform(-2, 2, (20, 1))
    ub, ib = jax.jit(jax.vmap(f.step))(jnp.asarray(X), jnp.asarray(U))
    for k in range(20):
        u, info = f(X[k], U[k])
        assert u[0] == pytest.approx(float(ub[k, 0]), abs=1e-13)
        assert info.extra.weight == pytest.approx(float(ib.extra.weight[k]), abs=1e-13) and info.status == int(ib.status[k])
    with xla_compiles() as n:
        f([0.1, 0.2], 0.3)  # lists and a scalar u_des: the compiled call, not a new one
    assert n[0] == 0
    x0, Useq = np.array([1.0, -0.5]), np.full((1, 150, 1), 0.8)
    rb = sf.simulate_batch(pend.system, f, x0[None], Useq, DT)
    rs = sf.simulate(pend.system, f, x0, 1.5, DT, nominal=Useq[0])
    assert np.allclose(rb.x[0], rs.x, atol=1e-10) and np.allclose(rb.u[0], rs.u, atol=1e-10)


def test_nonfinite_rollout_falls_back_to_the_backup_law():
    """x' = x^3 + u blows up within the horizon from x = 5: status FALLBACK_NONFINITE, u = u_b(x)."""
    s = sf.ControlAffine(lambda x: x ** 3, lambda x: jnp.ones((1, 1)), [-1.0], [1.0], n=1)
    backup = sf.LinearBackup([[2.0]]).saturated(s)
    f = BlendingFilter(s, sf.Box([-10.0], [10.0]), backup, sf.Box([-0.2], [0.2]), 1.0, 0.01, switching="damped")
    u, info = f(np.array([5.0]), np.array([1.0]))
    assert info.status == FilterStatus.FALLBACK_NONFINITE and info.fell_back and info.extra.weight == 1.0
    assert u[0] == pytest.approx(float(backup(jnp.array([5.0]))[0]), abs=1e-15) and -1.0 <= u[0] < 0
    u, info = f(np.array([0.05]), np.array([0.3]))  # near the origin all is finite
    assert info.status == FilterStatus.OK and np.isfinite(info.h_min)


# --------------------------------------------------------------------------- errors

def test_bad_inputs_raise(pend, filters):
    f = filters["ramp6"]
    with pytest.raises(ValueError, match=r"x contains NaN or inf"):
        f(np.array([np.nan, 0.0]), np.array([0.0]))
    with pytest.raises(ValueError, match=r"u_des contains NaN or inf"):
        f(np.array([0.0, 0.0]), np.array([np.inf]))
    with pytest.raises(ValueError, match=r"x must have shape \(2,\)"):
        f(np.zeros(3), np.array([0.0]))
    args = (pend.system, pend.safety, pend.backup, pend.backup_set)
    for kw, msg in [
        (dict(switching="bogus"), r"switching must be one of \('ramp6', 'damped', 'exp'\)"),
        (dict(scale=0.0), r"scale must be a positive finite number"),
        (dict(scale_b=np.inf), r"scale_b must be a positive finite number"),
        (dict(zeta=-1.0), r"zeta must be a finite number >= 0"),
        (dict(delta=0.0), r"delta must be a positive finite number"),
        (dict(integrator="rk45"), r"unknown integrator 'rk45'"),
    ]:
        with pytest.raises(ValueError, match=msg):
            BlendingFilter(*args, 1.0, 0.01, **kw)
    with pytest.raises(ValueError, match=r"horizon must be positive"):
        BlendingFilter(*args, -1.0, 0.01)
    with pytest.raises(ValueError, match=r"dt = 0.5 is larger than the horizon"):
        BlendingFilter(*args, 0.2, 0.5)
    with pytest.raises(ValueError, match=r"not a whole number of steps"):
        BlendingFilter(*args, 1.005, 0.01)
    with pytest.raises(ValueError, match=r"backup law leaves the input box U"):
        BlendingFilter(pend.system, pend.safety, sf.LinearBackup([[3.0, 3.0]]), pend.backup_set, 1.0, 0.01)
    with pytest.raises(ValueError, match=r"does not intersect the safety set"):
        BlendingFilter(pend.system, pend.safety, pend.backup, sf.Ellipsoid(np.eye(2), 0.01, [5.0, 5.0]), 1.0, 0.01)


# --------------------------------------------------------------------------- closed loops: safety, conservativeness

@pytest.fixture(scope="module")
def adversarial(pend):
    """7 x 7 grid states inside the SBI (value > 1e-3), each under u_des = +1.5, -1.5, random bang-bang, 20 s."""
    _, _, G = sf.grid_2d(pend.safety.lower * 0.97, pend.safety.upper * 0.97, 7)
    G = G.reshape(-1, 2)
    v = sf.safe_backward_image(pend.system, pend.safety, pend.backup, pend.backup_set, T, DT, G)
    S = G[np.asarray(v.value) > 1e-3]
    steps = 2000
    rng = np.random.default_rng(0)
    plus = np.full((len(S), steps, 1), 1.5)
    bang = np.where(rng.random((len(S), steps // 50, 1)) < 0.5, 1.5, -1.5).repeat(50, 1)  # 0.5 s segments
    return np.concatenate([S] * 3), np.concatenate([plus, -plus, bang]), {}


def _runs(pend, adversarial, name, filt):
    X0, U, cache = adversarial
    if name not in cache:
        cache[name] = sf.simulate_batch(pend.system, filt, X0, U, DT)
    return cache[name]


@pytest.mark.parametrize("sw", SWITCHINGS)
def test_closed_loop_stays_safe_under_adversarial_commands(pend, filters, adversarial, sw):
    """20 s from a grid inside the SBI, rollout and filter step 0.01: the box is never left.

    Tolerance 1e-6: the rollout is sampled at dt without the Theorem 1 margin,
    so no exact-zero guarantee between samples; measured minimum margins are
    positive (ramp6 ~4e-9, exp ~5e-6, damped ~1e-3).
    """
    X0, U, _ = adversarial
    assert len(X0) > 60
    r = _runs(pend, adversarial, sw, filters[sw])
    margin = np.pi - np.abs(r.x)
    assert margin.min() >= -1e-6, f"{sw}: left the safety set by {-margin.min():.2e}"
    assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.5)
    assert np.all(r.info.status == FilterStatus.OK)
    assert np.mean(np.abs(r.u - U) > 1e-6) > 0.2  # the adversary was resisted


def test_more_invasive_than_qp_near_the_sbi_boundary(pend, filters, qp, adversarial):
    """The paper's claim (Sec. VI-A), state by state on the states of the adversarial runs.

    Where the blending weight on u_b is >= 0.999 (at the SBI boundary it is 1,
    u = u_b) and the QP is feasible, the QP output is at least as close to
    u_des (u_b lies in the QP's feasible set); where it is >= 0.5 the blending
    filter deviates more from u_des on average.
    """
    r = _runs(pend, adversarial, "ramp6", filters["ramp6"])
    X = jnp.asarray(r.x[:, :-1:20].reshape(-1, 2))  # every 0.2 s
    U = jnp.asarray(adversarial[1][:, ::20].reshape(-1, 1))
    ub, ib = jax.jit(jax.vmap(filters["ramp6"].step))(X, U)
    uq, iq = jax.jit(jax.vmap(qp.step))(X, U)
    db = np.abs(np.asarray(ub - U))[:, 0]
    dq = np.abs(np.asarray(uq - U))[:, 0]
    lam, ok = np.asarray(ib.extra.weight), np.asarray(iq.status) == FilterStatus.OK
    edge, near = (lam >= 0.999) & ok, (lam >= 0.5) & ok
    assert edge.sum() > 20 and near.sum() > 200
    assert np.all(db[edge] >= dq[edge] - 1e-9)
    print(f"\nnear the SBI boundary (lambda >= 0.5, {near.sum()} states): mean |u - u_des| "
          f"blending {db[near].mean():.4f}, QP {dq[near].mean():.4f}")
    assert db[near].mean() > dq[near].mean()


@pytest.mark.parametrize("sw", [
    "damped", "exp"])
def test_closed_loop_invasiveness_vs_qp(pend, filters, qp, adversarial, sw):
    """mean |u_act - u_des| over the same adversarial runs: blending >= QP.

    Not asserted for ramp6: measured LESS invasive than the QP filter on these loops (mean
    |u - u_des| 1.29 vs 1.32, the QP keeps its Theorem 1 margin and acts from further inside);
    the paper's claim holds for it at the SBI boundary and from rest (tests around this one).
    """
    U = adversarial[1]
    d_qp = float(np.mean(np.abs(_runs(pend, adversarial, "qp", qp).u - U)))
    d_bl = float(np.mean(np.abs(_runs(pend, adversarial, sw, filters[sw]).u - U)))
    print(f"\nadversarial closed loops, mean |u - u_des|: {sw} {d_bl:.4f}, QP {d_qp:.4f}")
    assert d_bl >= d_qp


def test_more_invasive_than_qp_from_rest(pend, filters, qp):
    """Figs. 5 vs 9/10 setting (u_des = 0, from rest, 10 s): every switching uses more input than the QP."""
    th = np.linspace(-2.9, 2.9, 7)
    mean_u = {k: float(np.mean(np.abs(pb.run_from_rest(pend, f, th, 10.0, DT).u)))
              for k, f in {"qp": qp, **filters}.items()}
    print(f"\nfrom rest, u_des = 0, mean |u_act|: {mean_u}")
    for sw in SWITCHINGS:
        assert mean_u[sw] > mean_u["qp"]


@pytest.mark.parametrize("switching", ["ramp6", "damped"])
def test_interpolated_rollout_gives_the_same_blend(pend, switching):
    fine = sf.BlendingFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 5.0, 0.01, switching=switching)
    fast = sf.BlendingFilter(pend.system, pend.safety, pend.backup, pend.backup_set, 5.0, 0.01, switching=switching,
                             interpolate=10)
    rng = np.random.default_rng(2)
    out = [(fine(x, u), fast(x, u)) for x, u in zip(rng.uniform(-3, 3, (100, 2)), rng.uniform(-1.5, 1.5, (100, 1)))]
    lam = np.array([a[1].extra.weight for a, _ in out])
    assert np.sum((lam > 0) & (lam < 1)) > 30  # most states really blend
    assert max(abs(a[0][0] - b[0][0]) for a, b in out) < 1e-4  # measured 1.2e-5 (ramp6), 3.5e-5 (damped)


def test_damped_rate_with_disturbance_vertices_is_the_rate_of_the_min(pend):
    """With vertices only the active vertex's rollout is differentiated: the rate still equals a finite
    difference of h = min over vertices along f(x) + g(x) u_des, and the weight follows from it."""
    V = np.array([[0.0, -0.3], [0.0, 0.3], [0.0, 0.05]])
    f = pb.blending_filter(pend, T, DT, "damped", rollout=sf.DisturbanceVertices(V), check_backup_set=False)
    nominal = pb.blending_filter(pend, T, DT, "damped", check_backup_set=False)
    rng = np.random.default_rng(3)
    s, checked = pend.system, 0
    for x in rng.uniform([-1.5, -1.0], [1.5, 1.0], (40, 2)):
        ud = np.array([0.7])
        _, info = f(x, ud)
        H = float(info.extra.h)
        if not 0.05 < H:
            continue
        v = s.dynamics(jnp.asarray(x), jnp.asarray(ud))
        eps = 1e-6
        fd = (float(f._h_scaled(jnp.asarray(x) + eps * v)[0]) - float(f._h_scaled(jnp.asarray(x) - eps * v)[0])) / (2 * eps)
        assert float(info.extra.dhdt) == pytest.approx(fd, rel=1e-4, abs=1e-6)
        assert H <= float(nominal(x, ud)[1].extra.h) + 1e-12  # the vertices can only lower h
        checked += 1
    assert checked >= 10


def test_nonfinite_vertex_rollout_falls_back(pend):
    """A vertex whose rollout blows up makes the filter fall back to u_b with FALLBACK_NONFINITE."""
    V = np.array([[0.0, 0.0], [0.0, 1e308]])
    f = pb.blending_filter(pend, T, DT, "damped", rollout=sf.DisturbanceVertices(V), check_backup_set=False)
    u, info = f(np.array([0.2, 0.0]), np.array([1.0]))
    assert info.status == FilterStatus.FALLBACK_NONFINITE and info.extra.weight == 1.0
    assert np.all(np.isfinite(u)) and u[0] == pytest.approx(info.u_backup[0])
