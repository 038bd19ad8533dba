"""The exoskeleton virtual guides (paper Sec. VII-C, eqs. (58)-(64), issue #15)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import safefilter as sf
from safefilter.apps import exoskeleton as exo
from safefilter.apps.exoskeleton import foot as foot_mod
from safefilter.apps.exoskeleton import gait as gait_mod
from safefilter.apps.exoskeleton import leg as leg_mod
from safefilter.apps.exoskeleton.users import make_user, random_torques


@pytest.fixture(scope="module")
def guides():
    return exo.make_joint_guides("constant")


def _underdamped(hip: exo.JointParams, zeta: float = 0.2) -> exo.JointParams:
    """The hip with the same stiffness and damping ratio zeta (< 1: an oscillating impulse response)."""
    return exo.JointParams(**{**vars(hip), "Kd": 2.0 * zeta * np.sqrt(hip.Kp * hip.J)})


# ----------------------------------------------------------------------------- gait and leg model

def test_gait_fits_its_keypoints_and_derivatives_are_consistent():
    g = exo.Gait()
    for j, kp in enumerate((gait_mod.HIP_KEYPOINTS, gait_mod.KNEE_KEYPOINTS)):
        kp = np.asarray(kp, float)
        t = (kp[:, 0] / 100 - g.toe_off) * g.cycle
        assert np.max(np.abs(np.rad2deg(np.asarray(g.q(j, t))) - kp[:, 1])) < 1.5  # degrees
        ts = np.linspace(0.0, g.swing, 7)
        h = 1e-5
        for k in (1, 2):
            fd = (np.asarray(g.q(j, ts + h, k - 1)) - np.asarray(g.q(j, ts - h, k - 1))) / (2 * h)
            np.testing.assert_allclose(np.asarray(g.q(j, ts, k)), fd, rtol=1e-6, atol=1e-6)
    # periodic over the cycle; swing = 40 % of it; "long steps" stretch about the cycle mean
    assert abs(float(g.q(1, 0.0)) - float(g.q(1, g.cycle))) < 1e-12
    assert g.swing == pytest.approx(0.6)
    mean = g.coefficients(0)[0]
    assert float(g.q(0, 0.3, 0, 1.35)) - mean == pytest.approx(1.35 * (float(g.q(0, 0.3)) - mean))
    with pytest.raises(ValueError, match="keypoints"):
        gait_mod.fourier_fit([(0, 1), (50, 2)], 3)


def test_leg_closed_forms_match_euler_lagrange_and_conserve_energy():
    lp = exo.LegParams()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, qd = jnp.asarray(rng.uniform(-1, 1, 2)), jnp.asarray(rng.uniform(-3, 3, 2))
        M, c, g = leg_mod.dynamics_terms(q, qd, lp)
        np.testing.assert_allclose(M, leg_mod.mass_matrix(q, lp), atol=1e-12)
        np.testing.assert_allclose(c, leg_mod.coriolis(q, qd, lp), atol=1e-12)
        np.testing.assert_allclose(g, leg_mod.gravity(q, lp), atol=1e-12)
    # Winter's fractions: thigh 10 % of 75 kg + 6 kg exoskeleton; segment lengths 0.245 H, 0.246 H
    assert lp.segment(0)[0] == pytest.approx(13.5) and lp.lengths[0] == pytest.approx(0.42875)
    # the unforced pendulum (no torques) conserves energy
    def f(z):  # the closed forms (checked above), unforced
        M, c, g = leg_mod.dynamics_terms(z[:2], z[2:], lp)
        return jnp.concatenate([z[2:], leg_mod.inverse_2x2(M) @ (-c - g)])

    z = jnp.array([0.6, 0.9, 0.0, 0.0])
    e0 = float(leg_mod.energy(z[:2], z[2:], lp))
    z = sf.flow.integrate(f, z, 0.002, 400)[-1]
    assert abs(float(leg_mod.energy(z[:2], z[2:], lp)) - e0) < 1e-6 * abs(e0) + 1e-6
    assert float(jnp.abs(z[0] - 0.6)) > 0.1  # it did swing


# ----------------------------------------------------------------------------- the robust condition of (60)

def test_impulse_response_matches_the_closed_form_and_the_condition():
    J, w = 2.0, 8.0
    t, g, _ = exo.impulse_response(J, J * w ** 2, 2 * J * w, 1.0)
    np.testing.assert_allclose(g, t * np.exp(-w * t) / J, atol=1e-12)  # critically damped: t e^{-wt} / J >= 0
    crit = exo.robust_condition(J, J * w ** 2, 2 * J * w, 1.0)
    assert crit.nonnegative and crit.damping_ratio == pytest.approx(1.0)
    assert crit.int_abs_g == pytest.approx(crit.int_g, rel=0.01)  # nothing to gain from a bang-bang signal
    under = exo.robust_condition(J, J * w ** 2, 2 * 0.2 * J * w, 1.0)
    assert not under.nonnegative and under.g_min < 0
    assert np.pi / (w * np.sqrt(1 - 0.04)) == pytest.approx(under.g_min_time, rel=0.6)
    assert under.int_abs_g > 1.5 * under.int_g
    # a short enough horizon keeps even the under-damped loop monotone (first lobe only)
    assert exo.robust_condition(J, J * w ** 2, 2 * 0.2 * J * w, 0.3).nonnegative


def _error_response(jp: exo.JointParams, w: np.ndarray, dt: float) -> np.ndarray:
    """e(t_k) of J e'' + Kd e' + Kp e = w(t) from rest, w piecewise constant (exact discretisation)."""
    A = np.array([[0.0, 1.0], [-jp.Kp / jp.J, -jp.Kd / jp.J]])
    B = np.array([0.0, 1.0 / jp.J])
    Ad = scipy.linalg.expm(A * dt)
    Bd = np.linalg.solve(A, (Ad - np.eye(2)) @ B)
    x, out = np.zeros(2), [0.0]
    for wk in w:
        x = Ad @ x + Bd * wk
        out.append(x[0])
    return np.array(out)


@pytest.mark.parametrize("damping", [1.0, 0.2])
def test_bang_bang_beats_constant_extremes_exactly_when_the_condition_fails(guides, damping):
    hip = guides[0].params if damping == 1.0 else _underdamped(guides[0].params, damping)
    T, dt = 0.66, 0.001
    t, g, _ = exo.impulse_response(hip.J, hip.Kp, hip.Kd, T, int(round(T / dt)) + 1)
    r = hip.w_radius
    # the worst signal for e(T): bang-bang w(s) = r sign(g(T - s)); constant extreme: w = r
    bang = r * np.sign(g[::-1][:-1])
    e_bang = _error_response(hip, bang, dt)[-1]
    e_const = _error_response(hip, np.full(len(bang), r), dt)[-1]
    check = exo.robust_condition(hip.J, hip.Kp, hip.Kd, T)
    assert e_bang <= r * check.int_abs_g * (1 + 1e-3)  # the sound bound holds ...
    if damping == 1.0:
        assert check.nonnegative and e_bang == pytest.approx(e_const, rel=1e-3)
    else:  # ... and bang-bang beats both constant extremes by a lot
        assert not check.nonnegative and e_bang > 1.5 * abs(e_const)
        assert e_bang == pytest.approx(r * check.int_abs_g, rel=0.02)  # the bound is tight


def test_vertex_route_refuses_an_under_damped_gain_and_auto_switches_to_the_sound_bound(guides):
    hip = _underdamped(guides[0].params, 0.2)
    with pytest.raises(ValueError, match="impulse response .* < 0 .* bang-bang"):
        exo.JointGuide(hip, robust="vertices")
    with pytest.raises(ValueError, match="robust must be"):
        exo.JointGuide(hip, robust="nope")
    crit = guides[0]
    assert crit.robust_mode == "vertices" and crit.delta_q == 0.0 and crit.check.nonnegative
    assert crit.filter.problem.vertices.shape == (2, 3)  # two rollouts, at w_min and w_max (60)


@pytest.fixture(scope="module")
def underdamped_guide(guides):
    return exo.JointGuide(_underdamped(guides[0].params, 0.2), robust="auto")


def test_sound_bound_route_covers_a_bang_bang_human(underdamped_guide):
    g = underdamped_guide
    assert g.robust_mode == "bound" and g.filter.problem.vertices.shape == (1, 3)  # one rollout at w_mid
    assert g.delta_q == pytest.approx(g.params.w_radius * g.check.int_abs_g)
    assert g.delta_q > 1.5 * g.params.w_radius * g.check.int_g  # wider than the constant extremes' deviation
    # closed loop: a bang-bang human torque in the bounds, the filter every 5 ms: the guide holds
    res = _run_joint(g, "random", seed=3)
    assert res["violation"] <= 1e-6 and res["fallbacks"] == 0 and res["max_u"] > 1.0


# ----------------------------------------------------------------------------- the filter (62)

def test_filter_is_transparent_on_the_nominal_gait_and_the_backup_law_outside(guides):
    hip = guides[0]
    u, info = hip(hip.start())
    assert abs(u[0]) < 1e-9 and info.status_name == "OK" and info.extra.h > 0.5
    # just inside the guide's edge the weight is large; past it the output is exactly u_b (lambda = 1)
    u, info = hip(hip.start(0.98 * hip.params.width))
    assert info.extra.weight == 1.0 and u[0] == pytest.approx(info.u_backup[0]) and u[0] < -10
    u, info = hip(hip.start(0.5 * hip.params.width))
    assert 0 < info.extra.weight < 1 and u[0] == pytest.approx(info.extra.weight * info.u_backup[0])
    with pytest.raises(ValueError, match="shape"):
        hip(np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        hip(np.array([np.nan, 0.0, 0.0]))


def test_blending_power_and_damping_are_configurable(guides):
    filt = guides[0].filter
    assert filt.power == 3.0 and filt.zeta == 0.05
    for h, d in ((0.3, 0.0), (0.3, -2.0), (0.9, 1.0), (1.5, -0.5)):
        lam = (1 - min(h, 1)) ** 3
        want = np.clip(lam + (1 - lam) * (-0.05 * d), 0, 1)  # (62) with (49)'s sign: decreasing h assists
        assert float(filt._lambda(jnp.float64(h), jnp.float64(d))) == pytest.approx(want, rel=1e-12)
    for bad in (0.0, -1.0, np.nan, True):
        with pytest.raises(ValueError, match="power"):
            sf.BlendingFilter(filt.system, filt.safety, filt.backup, filt.backup_set, 0.66, 0.02, power=bad)


def test_bad_guide_settings_are_refused(guides):
    hip = guides[0].params
    with pytest.raises(ValueError, match="unknown guide shape"):
        exo.tube("zigzag", 0.2)
    with pytest.raises(ValueError, match="positive"):
        exo.JointParams(**{**vars(hip), "J": -1.0})
    with pytest.raises(ValueError, match="w_min <= w_max"):
        exo.JointParams(**{**vars(hip), "w_min": 5.0, "w_max": -5.0})
    narrow = exo.JointParams(**{**vars(hip), "width": 0.01})
    with pytest.raises(ValueError, match="narrower than the robust deviation|SBI"):
        exo.JointGuide(_underdamped(narrow, 0.2))
    with pytest.raises(ValueError, match="horizon"):
        exo.JointGuide(hip, horizon=0.3)


# ----------------------------------------------------------------------------- closed loops, one joint

def _run_joint(g: exo.JointGuide, kind: str, seed: int = 0, filtered: bool = True, steps: int = 2) -> dict:
    """``steps`` swings of one joint with the filter (or u_v = 0) and user ``kind``: worst guide violation etc."""
    jp, gait = g.params, g.gait
    j = g.joint
    rng = np.random.default_rng(seed)
    dt = exo.CONTROL_DT
    K = int(round(g.t_end / dt))
    Jpair = (jp.J, jp.J)
    user = jax.jit(make_user(kind, gait, Jpair, jp.alpha, (jp.width, jp.width)))
    W = random_torques(rng, steps, K, [jp.w_min] * 2, [jp.w_max] * 2, dt)
    plant = jax.jit(lambda z, u, w: sf.flow.rk_step(
        lambda s: jnp.stack([s[1], (u + jp.alpha * jp.J * gait.q(j, s[2], 2) + w) / jp.J, jnp.ones(())]), z, dt,
        "rk4"))
    worst, fallbacks, max_u = np.inf, 0, 0.0
    for b in range(steps):
        z = g.start(0.2 * jp.width * rng.uniform(-1, 1), 0.2 * rng.uniform(-1, 1))
        th = jnp.asarray(rng.random(4))
        for k in range(K):
            if filtered:
                u, info = g(z)
                fallbacks += info.status != 0
            else:
                u = np.zeros(1)
            q2, qd2 = jnp.array([z[0], z[0]]), jnp.array([z[1], z[1]])
            w = float(np.clip(np.asarray(user(q2, qd2, z[2], th, jnp.asarray(W[b, k])))[j], jp.w_min, jp.w_max))
            z = np.asarray(plant(jnp.asarray(z), float(u[0]), w))
            worst = min(worst, float(np.asarray(g.guide.h(jnp.asarray(z)))[0]))
            max_u = max(max_u, abs(float(u[0])))
    return {"violation": max(0.0, -worst), "min_h": worst, "fallbacks": int(fallbacks), "max_u": max_u}


@pytest.mark.parametrize("joint, kind", [(0, "long_steps"), (1, "deviating"), (0, "random")])
def test_users_stay_inside_the_guide_and_leave_it_without_the_filter(guides, joint, kind):
    g = guides[joint]
    with_filter = _run_joint(g, kind, seed=1)
    assert with_filter["violation"] <= 1e-6 and with_filter["fallbacks"] == 0
    assert with_filter["max_u"] > 1.0  # it did assist
    if kind != "random":  # these users leave the guide when nobody holds them
        assert _run_joint(g, kind, seed=1, filtered=False)["violation"] > 0.02


def test_the_guides_contain_the_nominal_gait_robustly(guides):
    for shape in exo.SHAPES:
        q = exo.tube(shape, 0.2)(jnp.linspace(0, 1, 11))
        assert float(jnp.min(q)) >= 0.12 - 1e-12 and float(jnp.max(q)) <= 0.2 + 1e-12
    const = guides[0].coverage()
    assert const.min() > 0.2 and guides[1].coverage().min() > 0.2
    funnel = exo.JointGuide(guides[0].params, shape="funnel")  # the narrowest tube at heel strike
    cov = funnel.coverage()
    assert cov.min() > 0.05 and np.all(cov <= const + 1e-9) and np.min(cov - const) < -0.05


# ----------------------------------------------------------------------------- feature (foot) guide

@pytest.fixture(scope="module")
def foot_guide():
    return exo.FootGuide()


def test_foot_guide_assists_a_lagging_foot_and_lets_a_long_step_through(foot_guide):
    fg = foot_guide
    u, info = fg(fg.start())
    assert np.max(np.abs(u)) < 1e-9 and info.status_name == "OK" and info.h_min > 0
    assert fg.filter.problem.vertices.shape == (4, 2)  # four corners of the human torque box, through M^-1
    # a foot far behind the nominal one (hip extended) is pushed forward at the hip
    lag, _ = fg(fg.start((-0.15, 0.0)))
    assert lag[0] > 5.0
    # ahead of it (a longer step) the guide does not hold the foot back as hard as u_b would
    ahead, info = fg(fg.start((0.1, 0.0)))
    assert info.extra.weight < 0.5 and abs(ahead[0]) < 0.5 * abs(info.u_backup[0])


def test_foot_vertex_assumption_against_monte_carlo_signals(foot_guide):
    """The documented assumption: the four constant corners bound the guide under time-varying torques."""
    fg = foot_guide
    rng = np.random.default_rng(2)
    S = np.array([fg.start(rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.5, 0.5, 2)) for _ in range(8)])
    S[:, 4] = rng.uniform(0.0, 0.4, 8)
    v, s = foot_mod.vertex_gap(fg, S, signals=16, seed=3)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(s))
    assert np.max(v - s) <= 1e-3  # no sampled signal goes below the corners by more than 0.1 % of eps_x
    assert np.any(s < 0.99)  # the signals do push (the comparison is not vacuous)


# ----------------------------------------------------------------------------- campaign, registry

def test_small_campaign_of_bounded_human_torques_has_no_violation():
    from safefilter.apps.exoskeleton import campaign
    from safefilter.verify import run_campaign

    res = run_campaign(campaign.setup(joints="hip"), trials=6, duration=0.4, adversaries=("max", "min", "bangbang"),
                       progress=False, seed=1)
    assert res.trials == 6 and res.violations == 0 and res.bad_outputs == 0 and res.ok
    assert res.intervention_fraction > 0  # the adversarial u_des was filtered
    assert res.status_counts.get("OK", 0) > 0
    with pytest.raises(ValueError, match="interpolate"):
        campaign.setup(interpolate=2)


def test_registry_offers_the_exoskeleton():
    from safefilter.apps import registry
    from safefilter.cli import build_parser

    assert {"exoskeleton", "exoskeleton-foot"} <= set(registry.names(with_setup=True))
    assert registry.get("exoskeleton").defaults == {"horizon": 0.66, "dt": exo.CONTROL_DT}
    assert "exoskeleton" in build_parser().format_help()
