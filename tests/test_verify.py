"""Verification campaigns (safefilter.verify) and fault injection on the core filters.

CI-sized: few trials, short durations. The large campaigns are in docs/verification.md.
"""

import argparse

import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter.apps import pendulum
from safefilter.qp import QPBackend, QPResult, QPStatus
from safefilter.verify import as_setup, replay, run_campaign
from safefilter.verify.cli import add_parser

SMALL = dict(trials=32, duration=0.6, chunk=64, cem_population=4, cem_iterations=2, progress=False)


@pytest.fixture(scope="module")
def pend_setup():
    return as_setup("pendulum")


@pytest.fixture(scope="module")
def pend_campaign(pend_setup, tmp_path_factory):
    out = tmp_path_factory.mktemp("verify")
    return run_campaign(pend_setup, out=out, seed=1, **SMALL), out


# --------------------------------------------------------------------------- campaigns


def test_pendulum_campaign_has_no_violation(pend_campaign):
    r, _ = pend_campaign
    assert r.trials == 32 and r.nominal_setting
    assert r.simulations == 24 + 8 * 4 * 2  # fixed adversaries + CEM population x iterations
    assert r.violations == 0 and r.ok and not r.failed, r.summary()
    assert r.min_h >= -1e-6
    assert r.bad_outputs == 0
    assert set(r.min_h_by_adversary) == {"max", "min", "bangbang", "cem"}
    assert 0.0 < r.intervention_fraction <= 1.0 and r.mean_abs_du > 0  # the adversary is resisted
    assert sum(r.status_counts.values()) == 32 * 60
    assert r.min_h_per_trial.shape == (32,) and np.isclose(r.min_h, r.min_h_per_trial.min())
    assert "PASS" in r.summary()


def test_worst_case_is_saved_and_replay_reproduces_it(pend_campaign, pend_setup):
    r, out = pend_campaign
    d = np.load(r.worst_path)
    assert d["x"].shape == (61, 2) and d["u_des"].shape == (60, 1)
    assert float(d["min_h"]) == pytest.approx(r.min_h)
    rp = replay(r.worst_path, pend_setup)
    assert np.allclose(rp["x"], d["x"], atol=1e-12, rtol=0)
    assert np.allclose(rp["u"], d["u"], atol=1e-12, rtol=0)
    assert float(np.min(rp["h"])) == pytest.approx(r.min_h, abs=1e-12)
    rp2 = replay(r.worst_path)  # setup rebuilt from the stored app name
    assert np.allclose(rp2["x"], d["x"], atol=1e-12, rtol=0)


def test_figure_and_json_written(pend_campaign):
    r, out = pend_campaign
    from pathlib import Path

    fig = Path(r.figure_path)
    assert fig.exists() and fig.stat().st_size < 200_000
    assert (out / "campaign_pendulum.json").exists()


def test_cem_finds_lower_margins_than_random_commands(pend_setup):
    """The search is not a no-op: with the same states, CEM's best is at most the constant extremes'."""
    r = run_campaign(pend_setup, trials=8, duration=0.6, adversaries=("cem",), cem_population=6, cem_iterations=2,
                     progress=False, seed=3)
    # the first CEM round contains the constant +max and -max sequences
    assert r.simulations == 8 * 6 * 2
    r2 = run_campaign(pend_setup, trials=8, duration=0.6, adversaries=("max",), progress=False, seed=3)
    assert np.all(r.min_h_per_trial <= r2.min_h_per_trial + 1e-12)


def test_stressed_settings_report_not_fail(pend_setup):
    r = run_campaign(pend_setup, trials=12, duration=0.5, adversaries=("max", "min", "bangbang"), mismatch=0.2,
                     noise=0.02, delay=True, progress=False, seed=4)
    assert not r.nominal_setting and not r.failed
    assert r.margin_needed == max(0.0, -r.min_h)
    assert r.bad_outputs == 0
    assert "margin needed" in r.summary()


def test_noise_and_delay_replay(pend_setup, tmp_path):
    r = run_campaign(pend_setup, trials=6, duration=0.3, adversaries=("bangbang", "max"), noise=0.05, delay=True,
                     mismatch=0.1, progress=False, seed=5, out=tmp_path)
    d = np.load(r.worst_path)
    assert np.any(d["noise"] != 0) and bool(d["delay"])
    rp = replay(r.worst_path, pend_setup)
    assert np.allclose(rp["x"], d["x"], atol=1e-12, rtol=0)
    assert np.allclose(rp["u_applied"][1:], rp["u"][:-1])  # one-step delay


def test_segway_campaign_small():
    r = run_campaign("segway", trials=8, duration=0.4, chunk=32, cem_population=4, cem_iterations=1, progress=False)
    assert r.violations == 0 and r.bad_outputs == 0 and not r.failed, r.summary()


def test_generic_tuple_setup(pend_setup):
    p = pendulum.make()
    X0 = np.array([[0.3, 0.0], [-0.5, 0.2]])
    r = run_campaign((p.system, pend_setup.filt, X0), trials=4, duration=0.3, adversaries=("max", "min"),
                     progress=False)
    assert r.trials == 4 and r.violations == 0
    with pytest.raises(ValueError, match="no plant parameters"):
        run_campaign((p.system, pend_setup.filt, X0), trials=4, duration=0.3, adversaries=("max",), mismatch=0.1,
                     progress=False)


def test_bad_arguments(pend_setup):
    with pytest.raises(ValueError, match="unknown adversary"):
        run_campaign(pend_setup, trials=4, adversaries=("nope",), progress=False)
    with pytest.raises(ValueError, match="at least one trial per adversary"):
        run_campaign(pend_setup, trials=2, progress=False)
    with pytest.raises(ValueError, match="in-JAX QP backend"):
        run_campaign((pend_setup.system, pendulum.make().filter(1.0, 0.01, qp="daqp"), np.zeros((1, 2))),
                     trials=4, progress=False)


def test_cli_exit_status(tmp_path):
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers(dest="command"))
    args = ap.parse_args(["verify", "pendulum", "--trials", "4", "--duration", "0.2", "--adversaries", "max,min",
                          "--out", str(tmp_path)])
    assert args.func(args) == 0
    assert (tmp_path / "summary_pendulum.txt").exists()
    # an impossible tolerance (h must stay above +10) makes the nominal campaign fail
    args = ap.parse_args(["verify", "pendulum", "--trials", "2", "--duration", "0.1", "--adversaries", "max,min",
                          "--tol", "-10", "--out", str(tmp_path)])
    assert args.func(args) == 1


# --------------------------------------------------------------------------- fault injection (core as it is)

T, DT = 1.0, 0.01


@pytest.fixture(scope="module")
def pend():
    return pendulum.make()


class _Fake(QPBackend):
    """A host solver that raises, fails, times out, or returns garbage."""

    name = "fake"

    def __init__(self, mode):
        self.mode = mode

    def solve(self, H, c, A, l, lb, ub):
        d = H.shape[0]
        if self.mode == "raise":
            raise RuntimeError("solver crashed")
        if self.mode == "failed":
            return QPResult(np.zeros(d), QPStatus.FAILED, 0)
        if self.mode == "timeout":  # max iterations: reports FAILED with a half-way iterate
            return QPResult(np.full(d, 0.3), QPStatus.FAILED, 10_000)
        if self.mode == "nan":
            return QPResult(np.full(d, np.nan), QPStatus.SOLVED, 3)
        if self.mode == "inf":
            return QPResult(np.full(d, np.inf), QPStatus.SOLVED, 3)
        if self.mode == "passthrough":  # claims success, returns u_des (unsafe here)
            return QPResult(-np.asarray(c, float), QPStatus.SOLVED, 3)
        if self.mode == "huge":  # claims success far outside U
            return QPResult(np.full(d, 1e6), QPStatus.SOLVED, 3)
        raise AssertionError(self.mode)


UNSAFE = (np.array([2.5, 1.0]), np.array([1.5]))  # u_des = 1.5 violates (21) here


@pytest.mark.parametrize("mode", ["failed", "timeout", "nan", "inf", "passthrough", "huge"])
def test_solver_failure_gives_backup_law(pend, mode):
    f = pend.filter(T, DT, qp=_Fake(mode))
    x, ud = UNSAFE
    u, info = f(x, ud)
    assert info.status == sf.FilterStatus.FALLBACK_SOLVER
    ub = np.clip(np.asarray(pend.backup(jnp.asarray(x))), -1.5, 1.5)
    assert np.allclose(u, ub) and np.all(np.isfinite(u)) and abs(u[0]) <= 1.5
    assert u[0] != ud[0]  # never pass-through of the unsafe u_des
    ft_u, ft_info = sf.FaultTolerant(f)(x, ud)
    assert ft_info.status == sf.FilterStatus.FALLBACK_SOLVER and np.allclose(ft_u, u)


def test_solver_exception_gives_backup_law(pend):
    f = pend.filter(T, DT, qp=_Fake("raise"))
    u, info = f(*UNSAFE)
    assert info.status == sf.FilterStatus.FALLBACK_SOLVER
    assert np.allclose(u, np.clip(np.asarray(pend.backup(jnp.asarray(UNSAFE[0]))), -1.5, 1.5))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_u_des_raises_by_default(pend, bad):
    f = pend.filter(T, DT)
    with pytest.raises(ValueError, match=r"u_des contains NaN or inf"):
        f(np.array([0.1, 0.0]), np.array([bad]))
    with pytest.raises(ValueError, match=r"x contains NaN or inf"):
        f(np.array([bad, 0.0]), np.array([0.0]))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_fault_tolerant_non_finite_u_des_gives_backup_law(pend, bad):
    ft = sf.FaultTolerant(pend.filter(T, DT))
    x = np.array([1.0, 0.5])
    u, info = ft(x, np.array([bad]))
    assert info.status == sf.FilterStatus.FAULT_INPUT == 7
    assert np.allclose(u, np.clip(np.asarray(pend.backup(jnp.asarray(x))), -1.5, 1.5))
    u2, info2 = ft(np.array([np.nan, 0.0]), np.array([0.0]))  # bad x: backup at the last valid state
    assert info2.status == sf.FilterStatus.FAULT_INPUT and np.allclose(u2, u)


def _teleport_loop(f, system, rng, steps=120, jump_at=(40, 80), box=4.0):
    from safefilter.sim import _plant_step

    plant = _plant_step(system, DT, 4)
    x = np.array([0.3, 0.0])
    statuses = []
    for k in range(steps):
        if k in jump_at:
            x = rng.uniform(-box, box, 2)  # teleport anywhere, including outside the safety set
        ud = rng.uniform(-3.0, 3.0, 1)  # also outside U
        u, info = f(x, ud)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.5 + 1e-12), (k, x, u, info)
        if info.fell_back:
            assert np.allclose(u, np.clip(info.u_backup, -1.5, 1.5))
        statuses.append((int(info.status), np.array_equal(u, np.clip(ud, -1.5, 1.5))))
        x = np.asarray(plant(jnp.asarray(x), jnp.asarray(u)))
        if not np.all(np.isfinite(x)):
            break
    return statuses


@pytest.mark.parametrize("qp", ["interval", "daqp", "failed"])
def test_state_jumps_keep_output_finite_and_in_bounds(pend, qp):
    f = pend.filter(T, DT, qp=_Fake("failed") if qp == "failed" else qp)
    out = _teleport_loop(f, pend.system, np.random.default_rng(11))
    statuses = {s for s, _ in out}
    if qp == "failed":
        # a failing solver gives the backup law; OK only where clip(u_des) meets every row (exact, no solve)
        assert int(sf.FilterStatus.FALLBACK_SOLVER) in statuses
        assert statuses <= {int(sf.FilterStatus.OK), int(sf.FilterStatus.FALLBACK_SOLVER)}
        assert all(clipped for s, clipped in out if s == int(sf.FilterStatus.OK))
    else:
        assert int(sf.FilterStatus.OK) in statuses


def test_state_jumps_in_jax_step(pend):
    """The pure step under vmap on random box states (and far outside): finite and in U."""
    import jax

    f = pend.filter(T, DT)
    X = np.random.default_rng(12).uniform(-50, 50, (256, 2))
    U = np.random.default_rng(13).uniform(-10, 10, (256, 1))
    u, info = jax.jit(jax.vmap(f.step))(jnp.asarray(X), jnp.asarray(U))
    u = np.asarray(u)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.5)
    fb = np.asarray(info.status) >= sf.FilterStatus.FALLBACK_INFEASIBLE
    assert np.allclose(u[fb], np.clip(np.asarray(info.u_backup)[fb], -1.5, 1.5))
