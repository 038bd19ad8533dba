"""Argument errors are clear errors, raised before any heavy work (issue #10 items 6 and 7).

State-dimension inference from f and g (ControlAffine), ValueError naming the argument in
simulate / simulate_batch / run_campaign, and argparse errors (exit status 2, message on
stderr) for the numeric options of every CLI subcommand.
"""

import re
import types

import jax.numpy as jnp
import numpy as np
import pytest

import safefilter as sf
from safefilter import ControlAffine
from safefilter.cli import build_parser, main
from safefilter.verify import run_campaign

G2 = lambda x: jnp.array([[0.0], [1.0]])  # noqa: E731
SHIFT6 = lambda x: jnp.concatenate([x[3:], jnp.zeros(3)])  # noqa: E731  (maps (n,) -> (n,) for every n >= 3)


# --------------------------------------------------------------------------- state dimension (item 6)


def test_state_dim_inferred_from_f_and_g():
    s = ControlAffine(SHIFT6, lambda x: jnp.zeros((6, 1)), [-1.0], [1.0])
    assert (s.n, s.m) == (6, 1)
    s = ControlAffine(SHIFT6, lambda x: jnp.zeros(5), [-1.0], [1.0])  # g of shape (n,) for m == 1
    assert s.n == 5
    s = ControlAffine(SHIFT6, lambda x: jnp.zeros((4, 2)), [-1.0, -1.0], [1.0, 1.0])  # m from u_min
    assert (s.n, s.m) == (4, 2)


def test_state_dim_ambiguous_lists_candidates():
    def g(x):  # evaluates to (n, 1) only for n = 3 and n = 6
        if x.shape[0] not in (3, 6):
            raise ValueError("no")
        return jnp.zeros((x.shape[0], 1))

    with pytest.raises(ValueError, match=r"state dimension is ambiguous.*n = 3, 6.*pass n="):
        ControlAffine(SHIFT6, g, [-1.0], [1.0])
    assert ControlAffine(SHIFT6, g, [-1.0], [1.0], n=6).n == 6


def test_state_dim_ambiguous_for_shape_polymorphic_f_and_g():
    with pytest.raises(ValueError, match=r"ambiguous.*n = 1, 2, 3.*\(64 values\).*pass n="):
        ControlAffine(lambda x: -x, lambda x: x[:, None], [-1.0], [1.0])


def test_state_dim_g_never_fits_says_n_was_inferred():
    with pytest.raises(ValueError, match=r"g\(x\) must return shape \(n, m\) = \(3, 1\).*got \(2, 2\).*"
                                         r"n = 3 was inferred from f.*pass n="):
        ControlAffine(SHIFT6, lambda x: jnp.zeros((2, 2)), [-1.0], [1.0])


@pytest.mark.parametrize("n", [2.5, True])
def test_state_dim_explicit_must_be_integer(n):
    with pytest.raises(ValueError, match=r"state dimension n must be a positive integer"):
        ControlAffine(lambda x: jnp.array([x[1], x[0]]), G2, [-1.0], [1.0], n=n)


# --------------------------------------------------------------------------- simulate (item 7)


def _other_plant(n, m):
    return ControlAffine(lambda x: -x, lambda x: jnp.ones((n, m)), [-1.0] * m, [1.0] * m, n=n, name="other")


@pytest.mark.parametrize("kw,match", [
    (dict(dt=0.0), r"dt must be positive and finite, got 0"),
    (dict(dt=-0.01), r"dt must be positive and finite"),
    (dict(dt=float("nan")), r"dt must be positive and finite, got nan"),
    (dict(dt=float("inf")), r"dt must be positive and finite"),
    (dict(duration=0.0), r"duration must be positive and finite"),
    (dict(duration=float("nan")), r"duration must be positive and finite"),
    (dict(duration=0.105), r"duration = 0.105 is not a whole number of steps dt = 0.01"),
    (dict(duration=0.004), r"duration = 0.004 is shorter than one step dt = 0.01"),
    (dict(substeps=2.7), r"substeps must be an integer >= 1, got 2.7"),
    (dict(substeps=True), r"substeps must be an integer >= 1, got True"),
    (dict(substeps=0), r"substeps must be an integer >= 1, got 0"),
    (dict(nominal=np.zeros((10, 2))), r"nominal input sequence must have shape \(N, 1\).*got \(10, 2\)"),
    (dict(nominal=lambda t, x: np.zeros(2)), r"nominal\(t, x\) must return 1 input value"),
])
def test_simulate_bad_arguments(pend, kw, match):
    a = dict(duration=0.1, dt=0.01) | kw
    with pytest.raises(ValueError, match=match):
        sf.simulate(pend.system, None, np.zeros(2), a.pop("duration"), a.pop("dt"), **a)


@pytest.mark.parametrize("n,m", [(3, 1), (2, 2)])
def test_simulate_plant_of_other_dimensions(pend, n, m):
    with pytest.raises(ValueError, match=rf"plant must have the system's state and input dimensions "
                                         rf"\(n, m\) = \(2, 1\), got \(n, m\) = \({n}, {m}\)"):
        sf.simulate(pend.system, None, np.zeros(2), 0.1, 0.01, plant=_other_plant(n, m))


# A stand-in filter: simulate_batch checks its arguments before it uses filt.step.
_STEP_FILTER = types.SimpleNamespace(step=lambda x, u: (u, None))


@pytest.mark.parametrize("kw,match", [
    (dict(dt=0.0), r"dt must be positive and finite"),
    (dict(dt=float("nan")), r"dt must be positive and finite"),
    (dict(substeps=2.7), r"substeps must be an integer >= 1, got 2.7"),
    (dict(substeps=True), r"substeps must be an integer >= 1, got True"),
    (dict(plant="plant3"), r"plant must have the system's state and input dimensions"),
])
def test_simulate_batch_bad_arguments(pend, kw, match):
    a = dict(dt=0.01) | kw
    if a.get("plant") == "plant3":
        a["plant"] = _other_plant(3, 1)
    with pytest.raises(ValueError, match=match):
        sf.simulate_batch(pend.system, _STEP_FILTER, np.zeros((2, 2)), np.zeros((2, 5, 1)), a.pop("dt"), **a)


# --------------------------------------------------------------------------- run_campaign (item 7)


@pytest.mark.parametrize("kw,match", [
    (dict(dt=0.0), r"dt must be positive and finite"),
    (dict(dt=float("nan")), r"dt must be positive and finite"),
    (dict(duration=0.105), r"duration = 0.105 is not a whole number of steps dt = 0.01"),
    (dict(duration=-1.0), r"duration must be positive and finite"),
    (dict(adversaries=()), r"adversaries is empty"),
    (dict(adversaries=("max", "max")), r"adversaries lists max more than once"),
    (dict(trials=0, adversaries=("max",)), r"trials must be an integer >= 1, got 0"),
    (dict(trials=2.5, adversaries=("max",)), r"trials must be an integer >= 1, got 2.5"),
    (dict(cem_population=0), r"cem_population must be an integer >= 1, got 0"),
    (dict(cem_iterations=0), r"cem_iterations must be an integer >= 1, got 0"),
    (dict(chunk=0), r"chunk must be an integer >= 1"),
    (dict(segments=0), r"segments must be an integer >= 1"),
    (dict(substeps=2.7), r"substeps must be an integer >= 1, got 2.7"),
    (dict(mismatch=1.0), r"mismatch must be in \[0, 1\)"),
    (dict(mismatch=-0.1), r"mismatch must be >= 0"),
    (dict(noise=float("nan")), r"noise must be >= 0 and finite"),
    (dict(tol=float("nan")), r"tol must be finite"),
    (dict(seed=-1), r"seed must be an integer >= 0"),
    (dict(cem_elite=1.5), r"cem_elite must be a fraction in \(0, 1\]"),
    (dict(bangbang_hold=(1.0, 0.1)), r"bangbang_hold must be \(min, max\) with min <= max"),
])
def test_run_campaign_bad_arguments(pend, kw, match):
    # filt=None: any attempt to build the simulation would fail differently ("in-JAX QP backend"),
    # so these errors come from the argument checks, before any work.
    a = dict(trials=8, duration=0.1, dt=0.01) | kw
    with pytest.raises(ValueError, match=match):
        run_campaign((pend.system, None, np.zeros((1, 2))), progress=False, **a)


# --------------------------------------------------------------------------- command line (item 7)

CLI_CASES = [
    # verify
    (["verify", "pendulum", "--dt", "0"], r"argument --dt: must be a positive finite number, got '0'"),
    (["verify", "pendulum", "--dt", "nan"], r"argument --dt: must be a positive finite number"),
    (["verify", "pendulum", "--adversaries", ","], r"argument --adversaries: adversaries is empty"),
    (["verify", "pendulum", "--adversaries", "max,max"], r"argument --adversaries: .*max more than once"),
    (["verify", "pendulum", "--adversaries", "max,nope"], r"argument --adversaries: unknown adversary 'nope'"),
    (["verify", "pendulum", "--cem-population", "0"], r"argument --cem-population: must be a positive integer"),
    (["verify", "pendulum", "--cem-iterations", "0"], r"argument --cem-iterations: must be a positive integer"),
    (["verify", "pendulum", "--trials", "0"], r"argument --trials: must be a positive integer"),
    (["verify", "pendulum", "--trials", "3"], r"--trials 3 is fewer than the 4 adversaries"),
    (["verify", "pendulum", "--duration", "0"], r"argument --duration: must be a positive finite number"),
    (["verify", "pendulum", "--duration", "0.105"],
     r"--duration 0.105 is not a whole number of steps of the pendulum filter's dt = 0.01"),
    (["verify", "pendulum", "--dt", "0.04", "--duration", "0.1"],
     r"--duration 0.1 is not a whole number of steps of --dt = 0.04"),
    (["verify", "pendulum", "--horizon", "0"], r"argument --horizon: must be a positive finite number"),
    (["verify", "pendulum", "--horizon", "5.005"], r"--horizon 5.005 is not a whole number of steps"),
    (["verify", "segway", "--horizon", "0.001"], r"--horizon 0.001 is shorter than one step of the segway filter's dt"),
    (["verify", "pendulum", "--interpolate", "0"], r"argument --interpolate: must be a positive integer"),
    (["verify", "pendulum", "--interpolate", "7"], r"--interpolate 7 must divide the 500 filter steps"),
    (["verify", "pendulum", "--mismatch", "1"], r"argument --mismatch: must be in \[0, 1\)"),
    (["verify", "pendulum", "--mismatch", "-0.1"], r"argument --mismatch: must be in \[0, 1\)"),
    (["verify", "pendulum", "--noise", "-1"], r"argument --noise: must be a finite number >= 0"),
    (["verify", "pendulum", "--chunk", "0"], r"argument --chunk: must be a positive integer"),
    (["verify", "pendulum", "--seed", "-1"], r"argument --seed: must be an integer >= 0"),
    (["verify", "pendulum", "--tol", "inf"], r"argument --tol: must be a finite number"),
    # the pendulum figure commands
    (["sbi", "pendulum", "--dt", "0"], r"argument --dt: must be a positive finite number"),
    (["sbi", "pendulum", "--horizon", "-1"], r"argument --horizon: must be a positive finite number"),
    (["sbi", "pendulum", "--grid", "1"], r"argument --grid: must be an integer >= 2"),
    (["sbi", "pendulum", "--grid", "2.5"], r"argument --grid: expected an integer, got '2.5'"),
    (["sbi", "pendulum", "--K", "3"], r"argument --K: a pendulum gain is two finite numbers"),
    (["sbi", "pendulum", "--K", "0.5,1"], r"argument --K: gain '0.5,1' does not stabilise"),
    (["sbi", "pendulum", "--gains", "3,3;1,1"], r"argument --gains: gain '1,1' does not stabilise"),
    (["sbi", "pendulum", "--gains", ";"], r"argument --gains: gains must look like"),
    (["sbi", "pendulum", "--horizons", ","], r"argument --horizons: expected comma-separated positive horizons"),
    (["sbi", "pendulum", "--horizons", "1,-2"], r"argument --horizons: expected comma-separated positive"),
    (["sbi", "pendulum", "--vary", "gains", "--horizon", "5.003"],
     r"--horizon 5.003 is not a whole number of steps of --dt = 0.01"),
    (["sbi", "pendulum", "--vary", "horizons", "--horizons", "1,2.005"], r"--horizons entry 2.005 is not a whole"),
    (["sim", "pendulum", "--duration", "0"], r"argument --duration: must be a positive finite number"),
    (["sim", "pendulum", "--duration", "1.005"], r"--duration 1.005 is not a whole number of steps of --dt"),
    (["sim", "pendulum", "--dt", "0.02", "--horizon", "0.005"], r"--horizon 0.005 is shorter than one step of --dt"),
    (["demo", "pendulum", "--horizon", "nan"], r"argument --horizon: must be a positive finite number"),
    (["demo", "pendulum", "--horizons", "1.005"], r"--horizons entry 1.005 is not a whole number of steps"),
    (["finite-time", "pendulum", "--horizon", "inf"], r"argument --horizon: must be a positive finite number"),
    (["finite-time", "pendulum", "--grid", "0"], r"argument --grid: must be an integer >= 2"),
    (["blend", "pendulum", "--duration", "2.001"], r"--duration 2.001 is not a whole number of steps"),
    (["blend", "pendulum", "--dt", "-0.01"], r"argument --dt: must be a positive finite number"),
    (["optimal", "pendulum", "--grid", "0"], r"argument --grid: must be an integer >= 2"),
    (["optimal", "pendulum", "--workers", "0"], r"argument --workers: must be a positive integer"),
]


@pytest.mark.parametrize("argv,match", CLI_CASES, ids=[" ".join(a) for a, _ in CLI_CASES])
def test_cli_bad_arguments_exit_2(argv, match, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv + ["--out", str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and re.search(match, err), err
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_cli_defaults_pass_the_checks():
    """The cross-option checks accept every subcommand's defaults (and --vary gains ignores --horizons)."""
    from safefilter.verify.cli import check_verify_args

    ap = build_parser()
    for app in ("pendulum", "segway"):
        args = ap.parse_args(["verify", app])
        assert args.adversaries == ("max", "min", "bangbang", "cem")
        check_verify_args(args)
        args.func.check(args)
    for cmd in ("demo", "sbi", "sim", "finite-time", "blend"):
        args = ap.parse_args([cmd, "pendulum"])
        args.func.check(args)
    args = ap.parse_args(["sbi", "pendulum", "--vary", "gains", "--dt", "0.3", "--horizon", "3"])
    args.func.check(args)  # the default --horizons 1, 2, 3, 5 are not multiples of 0.3 but unused here
