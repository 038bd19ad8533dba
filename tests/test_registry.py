"""Apps behind a registry (issue #11): discovery, CLI choices, campaign setups, one model per app."""

import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import safefilter.apps
from safefilter.apps import pendulum, registry, segway
from safefilter.cli import build_parser
from safefilter.verify import as_setup
from safefilter.verify.cli import _setup_default


def _subcommands(parser, *path):
    """Names a (sub)parser offers after ``path`` (the choices of its subparsers action)."""
    for name in path:
        parser = next(a for a in parser._actions if a.choices and name in a.choices).choices[name]
    return set(next(a for a in parser._actions if isinstance(a.choices, dict)).choices)


def _verify_choices():
    verify = next(a for a in build_parser()._actions if a.choices and "verify" in a.choices).choices["verify"]
    return next(a for a in verify._actions if a.dest == "app").choices


def test_built_in_apps_are_discovered():
    assert {"pendulum", "segway"} <= set(registry.names(with_setup=True))
    assert registry.get("pendulum").defaults == {"horizon": 5.0, "dt": 0.01}
    assert _setup_default("segway", "horizon") == 1.0
    assert registry.for_bundle(pendulum.make()).name == "pendulum"
    with pytest.raises(ValueError, match="unknown app 'nope'; choose from"):
        registry.get("nope")
    from safefilter.verify import pendulum_setup  # the old name, now resolved through the registry

    assert pendulum_setup is registry.get("pendulum").setup


def test_cli_choices_come_from_the_registry():
    ap = build_parser()
    assert _subcommands(ap, "demo") == {"pendulum", "segway"}
    assert _subcommands(ap, "blend") == {"pendulum"}
    assert set(_verify_choices()) >= {"pendulum", "segway"}


@pytest.fixture
def toy_app():
    """An app registered programmatically (no library file edited)."""
    calls = []

    def configure(p):
        p.add_argument("--size", type=int, default=3)
        p.set_defaults(func=lambda args: calls.append(args.size) or 0)

    app = registry.register(registry.App(
        "toy", "a toy app", lambda commands: commands.add("demo", "toy demo", configure),
        lambda **kw: ("toy setup", kw), {"horizon": 2.0, "dt": 0.5}))
    yield app, calls
    registry.unregister("toy")


def test_a_registered_app_gets_commands_verify_and_setups(toy_app, capsys):
    from safefilter.cli import main

    _, calls = toy_app
    assert main(["demo", "toy", "--size", "7"]) == 0 and calls == [7]
    assert "toy" in _verify_choices()
    assert as_setup("toy", horizon=4.0) == ("toy setup", {"horizon": 4.0})
    assert _setup_default("toy", "dt") == 0.5
    with pytest.raises(SystemExit):
        main(["verify", "--help"])
    assert "toy" in capsys.readouterr().out


def test_an_app_package_dropped_into_apps_is_discovered(tmp_path):
    """A new folder apps/<name>/ that registers itself is all it takes (pkgutil discovery)."""
    pkg = tmp_path / "dropin"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(textwrap.dedent('''
        from safefilter.apps.registry import App, register

        def _configure(p):
            p.set_defaults(func=lambda args: 0)

        register(App("dropin", "dropped-in app", lambda c: c.add("sim", "drop-in sim", _configure),
                     lambda **kw: "dropin setup", {"horizon": 1.0, "dt": 0.1}))
    '''))
    safefilter.apps.__path__.append(str(tmp_path))
    try:
        assert "dropin" in registry.names(with_setup=True)
        assert "dropin" in _subcommands(build_parser(), "sim")
        assert "dropin" in _verify_choices()
    finally:
        safefilter.apps.__path__.remove(str(tmp_path))
        registry.unregister("dropin")
        sys.modules.pop("safefilter.apps.dropin", None)


# ----------------------------------------------------------------------------- one model per app


def test_pendulum_jax_system_mismatch_plant_and_casadi_model_are_one_formula():
    import casadi as ca

    from safefilter.optimal.ocp import model_spec

    n, m, f_ca = model_spec("pendulum")
    assert (n, m, f_ca) == (2, 1, pendulum.casadi_rhs)
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    F = ca.Function("f", [xs, us], [f_ca(ca, xs, us)])
    sys_ = pendulum.system()
    rng = np.random.default_rng(0)
    for x, u in zip(rng.uniform(-3, 3, (20, 2)), rng.uniform(-1.5, 1.5, (20, 1))):
        want = np.array([x[1], np.sin(x[0]) + u[0]])
        np.testing.assert_allclose(np.asarray(sys_.dynamics(jnp.asarray(x), jnp.asarray(u))), want, atol=1e-14)
        np.testing.assert_allclose(np.asarray(F(x, u)).ravel(), want, atol=1e-14)
        np.testing.assert_allclose(np.asarray(pendulum.plant(x, u, np.ones(2))), want, atol=1e-14)
        np.testing.assert_allclose(np.asarray(pendulum.plant(x, u, np.array([0.9, 1.2]))),
                                   [x[1], 0.9 * np.sin(x[0]) + 1.2 * u[0]], atol=1e-14)


def test_segway_mismatch_plant_is_the_model():
    from safefilter.apps.segway import campaign

    s = campaign.setup()
    x = jnp.asarray(segway.equilibrium()) + jnp.array([0.1, -0.2, 0.05, 0.3])
    u = jnp.array([2.0])
    np.testing.assert_allclose(s.plant(x, u, jnp.ones(4)), s.system.dynamics(x, u), rtol=1e-13)
    heavy = segway.rhs(x, u, segway.params(mb=1.1 * segway.Params().mb))
    np.testing.assert_allclose(s.plant(x, u, jnp.array([1.1, 1.0, 1.0, 1.0])), heavy, rtol=1e-13)
    assert np.all(np.isfinite(np.asarray(jax.jacfwd(lambda z: s.plant(z, u, jnp.ones(4)))(x))))


def test_sbi_sampler_builds_its_evaluator_once(monkeypatch):
    import safefilter.analysis as analysis
    from safefilter.verify.campaign import sbi_sampler

    built = []

    class Counting(analysis.SafeBackwardImage):
        def __init__(self, *a, **kw):
            built.append(1)
            super().__init__(*a, **kw)

    monkeypatch.setattr(analysis, "SafeBackwardImage", Counting)
    p = pendulum.make()
    sample = sbi_sampler(p.system, p.safety, p.backup, p.backup_set, 1.0, 0.01, p.safety.lower, p.safety.upper,
                         chunk=64)
    rng = np.random.default_rng(0)
    X = np.concatenate([sample(rng, 5), sample(rng, 5)])
    assert built == [1] and X.shape == (10, 2)
