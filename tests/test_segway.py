"""The Segway application (paper Sec. VII-A, Fig. 13): model checks, LQR, backup set, scenario."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.apps import segway
from safefilter.flow import integrate

PSI_EQ = 0.13832
TOL = 1e-6


@pytest.fixture(scope="module")
def seg():
    return segway.make()


@pytest.fixture(scope="module")
def filt(seg):
    return seg.filter(1.0, 0.01)


@pytest.fixture(scope="module")
def fig13_runs(seg, filt):
    r0, tr = segway.run(seg, None)
    r1, _ = segway.run(seg, filt)
    return tr, r0, r1


# ----------------------------------------------------------------------------- model (segway.md checks)

def test_equilibrium_pitch():
    psi_eq = segway.equilibrium_pitch()
    assert abs(psi_eq - PSI_EQ) < 1e-4
    # f(x_eq) = 0 exactly (to round-off), and the CoM is then straight above the axle
    sys = segway.system()
    x_eq = segway.equilibrium()
    assert np.allclose(np.asarray(sys.f(jnp.asarray(x_eq))), 0.0, atol=1e-12)
    P = segway.params()
    assert abs(psi_eq - np.arctan2(-P.a2, P.c2)) < 1e-10


def test_input_matrix_at_zero():
    g0 = np.asarray(segway.system().g(jnp.zeros(4)))[:, 0]
    assert np.allclose(g0, [0.0, 0.398, 0.0, -1.077], atol=2e-3)


def _central_jacobian(F, x, h=1e-6):
    return np.stack([(F(x + h * e) - F(x - h * e)) / (2 * h) for e in np.eye(len(x))], 1)


def test_published_gain_closed_loop_eigenvalues():
    sys = segway.system()
    x_eq = segway.equilibrium()
    Kb = np.asarray(segway.PUBLISHED_K)
    F = lambda x: np.asarray(sys.dynamics(jnp.asarray(x), jnp.array([Kb @ (x - x_eq)])))  # noqa: E731
    ev = np.sort_complex(np.linalg.eigvals(_central_jacobian(F, x_eq)))
    want = np.sort_complex(np.array([-16.64, -5.28, -0.83 + 1.26j, -0.83 - 1.26j]))
    assert np.allclose(ev, want, atol=2e-2)


def test_autodiff_linearisation_matches_central_differences():
    sys = segway.system()
    x = np.array([0.3, -0.4, 0.25, 0.7])
    u = np.array([3.0])
    A, B = sys.linearize(x, u)
    F = lambda z: np.asarray(sys.dynamics(jnp.asarray(z), jnp.asarray(u)))  # noqa: E731
    assert np.allclose(A, _central_jacobian(F, x), atol=1e-6)
    assert np.allclose(B[:, 0], np.asarray(sys.g(jnp.asarray(x)))[:, 0], atol=1e-12)


# ----------------------------------------------------------------------------- LQR backup law

def test_lqr_gain_stabilises_and_solves_the_riccati_equation(seg):
    A, B = seg.system.linearize(seg.x_eq, np.zeros(1))
    Q = np.diag(segway.Q_BACKUP)
    R = np.array([[segway.R_BACKUP]])
    K, P = segway.lqr(seg.system, seg.x_eq, Q, R)
    assert np.allclose(K, seg.K)
    res = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    assert np.max(np.abs(res)) < 1e-8 * max(1.0, np.max(np.abs(P)))
    assert np.all(np.linalg.eigvalsh(P) > 0)
    ev = np.linalg.eigvals(A - B @ K)
    assert np.max(ev.real) < -0.1
    assert np.all(np.abs(ev.imag) < 1e-9 * np.abs(ev).max() + 1e-9)  # these weights: all poles real
    # the saturated law is the linear law near x_eq and never leaves |u| <= 20
    dx = np.array([0.01, -0.02, 0.005, 0.01])
    assert np.allclose(np.asarray(seg.backup(jnp.asarray(seg.x_eq + dx))), -K @ dx, rtol=1e-3)  # tanh: slope 1
    X = seg.x_eq + np.random.default_rng(0).normal(size=(200, 4)) * [5, 5, 2, 10]
    U = np.asarray(jax.vmap(seg.backup)(jnp.asarray(X)))
    assert np.all(np.abs(U) <= 20.0) and np.all(np.isfinite(U))  # tanh reaches 20 in float64


# ----------------------------------------------------------------------------- backup set

def _ellipsoid_boundary(E, count, seed=0):
    z = np.random.default_rng(seed).standard_normal((count, E.n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    L = np.linalg.cholesky(np.linalg.inv(E.P))
    return E.center + np.sqrt(E.level) * z @ L.T


def test_backup_set_is_inside_the_safety_set_and_verified(seg):
    E, rep = seg.backup_set, seg.report
    assert rep.verified and rep.max_vdot_on_boundary < 0
    assert np.allclose(E.center, seg.x_eq)
    # exact: the ellipsoid's extent along each constrained axis (support function)
    ext = np.sqrt(E.level * np.diag(np.linalg.inv(E.P)))
    assert seg.x_eq[0] + ext[0] < 1.0 and seg.x_eq[0] - ext[0] > -1.0
    assert seg.x_eq[2] + ext[2] < np.pi / 6 and seg.x_eq[2] - ext[2] > -np.pi / 6
    assert segway.exact_inside_level(E.P, E.center, seg.safety) >= E.level
    # sampled boundary: inside the safety set, V decreasing, and invariant under u_b for 5 s
    xb = _ellipsoid_boundary(E, 4000, seed=1)
    assert float(np.min(np.asarray(jax.vmap(seg.safety.value)(jnp.asarray(xb))))) > 0
    f_cl = seg.system.closed_loop(seg.backup)
    vdot = np.asarray(jax.vmap(lambda x: 2.0 * (x - E.center) @ (E.P @ f_cl(x)))(jnp.asarray(xb)))
    assert vdot.max() < 0
    traj = np.asarray(integrate(f_cl, jnp.asarray(xb[:500]), 0.01, 500))
    d = traj - E.center
    assert np.min(E.level - np.einsum("bti,ij,btj->bt", d, E.P, d)) >= -1e-9 * E.level
    # and it is a usable size: at rest it reaches well beyond half the safe positions
    assert np.sqrt(E.level / E.P[0, 0]) > 0.5


def test_published_backup_gain_variant():
    s = segway.make("published", samples=1024)
    assert np.allclose(s.K, -np.asarray(segway.PUBLISHED_K)[None, :])
    assert s.report.verified
    ext = np.sqrt(s.backup_set.level * np.diag(np.linalg.inv(s.backup_set.P)))
    assert s.x_eq[2] + ext[2] < np.pi / 6 and ext[0] < 1.0


def test_filter_needs_a_finite_sampling_domain(seg):
    with pytest.raises(ValueError, match="unbounded"):
        sf.ImplicitFilter(seg.system, seg.safety, seg.backup, seg.backup_set, 1.0, 0.01)
    lo, hi = seg.domain
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    assert np.allclose([lo[0], hi[0], lo[2], hi[2]], [-1, 1, -np.pi / 6, np.pi / 6])


# ----------------------------------------------------------------------------- Fig. 13 scenario

def _assert_inside(seg, x):
    assert np.all(np.abs(x[:, 0]) <= 1.0 + TOL)
    assert np.all(np.abs(x[:, 2]) <= np.pi / 6 + TOL)


def test_fig13_with_filter_stays_inside(seg, filt, fig13_runs):
    tr, _, r1 = fig13_runs
    _assert_inside(seg, r1.x)
    d = segway.summarize_run(seg, r1, tr)
    assert not d["left_safety_set"] and not d["fell"] and d["inside_domain"]
    counts = r1.status_counts()
    assert counts.get("OK", 0) > 0.5 * len(r1.u)
    assert np.all(np.abs(r1.u) <= 20.0 + 1e-12)
    # where the command is inside the safety set the filter lets the nominal LQR track it
    assert d["tracking_err_inside_rms"] < 0.15
    # and it actually had to intervene: the command leaves the set
    assert np.max(np.abs(tr.p_ref(r1.t))) > 1.0
    assert np.max(np.abs(r1.u - r1.u_des)) > 1.0


def test_fig13_without_filter_leaves_and_falls(seg, fig13_runs):
    tr, r0, _ = fig13_runs
    d = segway.summarize_run(seg, r0, tr)
    assert d["left_safety_set"] and d["max_violation"] > 0.2
    assert d["fell"] and d["fall_time"] > segway.SCHEDULE[-1][0]  # falls on the aggressive last command
    k = segway.fall_index(seg, r0.x)
    assert np.abs(r0.x[k, 2] - seg.psi_eq) > np.pi / 2


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_commands_with_filter_stay_inside(seg, filt, seed):
    sch = segway.random_schedule(seed, 8.0)
    r, tr = segway.run(seg, filt, sch, 8.0)
    _assert_inside(seg, r.x)
    assert segway.fall_index(seg, r.x) is None


def test_fig13_default_meets_issue17_targets_against_the_blending_filter(seg, fig13_runs):
    """Issue #17 on Fig. 13's own run: fallbacks < 0.5 %, total variation of u within 3x the blending
    filter's on the same commands, and still inside the box (closest approach > 0 in p and psi)."""
    tr, _, r1 = fig13_runs
    m = segway.input_metrics(seg, r1, tr)
    rb, _ = segway.run(seg, segway.blending_filter(seg))
    mb = segway.input_metrics(seg, rb, tr)
    assert m["steps"] == 2600 and m["fallback_rate"] < 0.005 and m["relaxed"] == 0
    assert m["total_variation_A"] <= 3.0 * mb["total_variation_A"]
    assert m["min_distance_p_m"] > 0.0 and m["min_distance_psi_rad"] > 0.0 and not m["fell"]
    assert mb["min_distance_p_m"] > 0.0 and mb["fallbacks"] == 0


def test_unit_class_k_gains_fall_back_on_the_approach(seg):
    """The cause the default gains remove: with alpha = alpha_b = 1 the QP empties while the Segway
    approaches p = 1 (command 1.5 m from t = 7 s), at states well inside the set (|p| < 0.8)."""
    sch = segway.SCHEDULE[:3]
    r, tr = segway.run(seg, seg.filter(1.0, 0.01, alpha=1.0, alpha_b=1.0), sch, 10.0)
    m = segway.input_metrics(seg, r, tr)
    st = np.asarray(r.info.status)
    assert m["fallbacks"] > 20 and np.min(np.abs(r.x[:-1][st >= 2, 0])) < 0.8
    r2, _ = segway.run(seg, seg.filter(1.0, 0.01), sch, 10.0)
    assert segway.input_metrics(seg, r2, tr)["fallbacks"] == 0


def test_comparison_text_lists_every_formulation():
    m = {"steps": 10, "fallbacks": 1, "fallback_rate": 0.1, "relaxed": 2, "total_variation_A": 5.0,
         "min_distance_p_m": 0.1, "min_distance_psi_rad": 0.2, "mean_change_in_step_A": 0.3, "fell": False}
    text = segway.comparison_text({"a": m, "b": m | {"relaxed": 0, "fell": True}})
    assert "a: 1 of 10 (10.0 %; 2 relaxed), TV 5 A, 0.100 m / 0.200 rad, 0.30 A" in text
    assert "b: 1 of 10 (10.0 %), TV 5 A" in text and "(fell)" in text
    assert set(segway.FORMULATIONS) >= {"default (alpha = 3, alpha_b = 0.25)", "blending ramp (46)"}


def test_figure13_writes_png_and_summary(seg, tmp_path):
    d = segway.figure13(tmp_path, seg, duration=22.0)
    png = tmp_path / "fig13_segway.png"
    assert png.exists() and png.stat().st_size > 10_000
    assert d["with_filter"]["left_safety_set"] is False
    assert d["without_filter"]["left_safety_set"] is True and d["without_filter"]["fell"] is True
    text = segway.summary_text(d)
    assert "with filter" in text and "without filter" in text and "psi_eq = 0.1383" in text
    assert "alpha = 3, alpha_b = 0.25" in text and "blending ramp (46), same commands" in text


def test_demo_segway_takes_the_compare_option():
    from safefilter.cli import build_parser

    args = build_parser().parse_args(["demo", "segway", "--compare", "--out", "x"])
    assert args.compare is True and args.out == "x"
    assert build_parser().parse_args(["segway"]).compare is False
