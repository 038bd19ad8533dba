"""The `safefilter verify APP` subcommand (wired into safefilter.cli by add_parser)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..apps import registry
from ..cli_args import (checked, finite_float, nonnegative_float, nonnegative_int, positive_float, positive_int,
                        unit_fraction, whole_steps)
from .campaign import check_adversaries


def adversary_list(text: str) -> tuple:
    """A comma list of distinct adversaries from max,min,bangbang,cem (at least one)."""
    try:
        return check_adversaries(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


class _DefaultAdversaries(tuple):
    """The --adversaries default (all four): an app's own default (``defaults['adversaries']``) replaces it."""


def add_parser(sub) -> argparse.ArgumentParser:
    """Add `verify` to an argparse subparsers object."""
    p = sub.add_parser("verify", help="verification campaign: adversarial closed loops inside the SBI")
    apps = registry.names(with_verify=True)
    p.add_argument("app", choices=apps, help=f"application (with a campaign setup): {', '.join(apps)}")
    p.add_argument("--trials", type=positive_int, default=1024,
                   help="trials, split over the adversaries (default 1024)")
    p.add_argument("--duration", type=positive_float, default=3.0, help="simulated time per trial [s] (default 3)")
    p.add_argument("--dt", type=positive_float, default=None,
                   help="control period [s] (default: the app's control_dt, else the filter's step)")
    p.add_argument("--horizon", type=positive_float, default=None, help="backup horizon T (default: the app's)")
    p.add_argument("--interpolate", type=positive_int, default=1,
                   help="filter RK steps of this many control periods, Hermite-interpolated between (default 1)")
    p.add_argument("--adversaries", type=adversary_list,
                   default=_DefaultAdversaries(("max", "min", "bangbang", "cem")),
                   help="comma list of max,min,bangbang,cem (and nominal: the app's own controller, where it has one); "
                        "default: the app's, else max,min,bangbang,cem")
    p.add_argument("--mismatch", type=unit_fraction, default=0.0,
                   help="plant parameters scaled by 1 +/- this, in [0, 1)")
    p.add_argument("--disturbance", type=nonnegative_float, default=0.0,
                   help="constant additive disturbance per trial, +/- this on the app's disturbance channels")
    p.add_argument("--robust", action="store_true",
                   help="the robust filter built from the declared bound (--mismatch or --disturbance; "
                        "safefilter.robust), initial states in its robust SBI")
    p.add_argument("--noise", type=nonnegative_float, default=0.0, help="measurement-noise std (state units)")
    p.add_argument("--delay", action="store_true", help="one-step actuation delay")
    p.add_argument("--chunk", type=positive_int, default=256, help="simulations per compiled batch (default 256)")
    p.add_argument("--cem-population", type=positive_int, default=16)
    p.add_argument("--cem-iterations", type=positive_int, default=3)
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--tol", type=finite_float, default=1e-6, help="violation tolerance on min h (default 1e-6)")
    p.add_argument("--out", default="out/verify", help="output folder (default out/verify)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="where the chunks run: this process, or Ray workers (default local)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="Ray actors, one CPU each (default: one per CPU of the cluster)")
    p.add_argument("--ray-address", default=None,
                   help="a running Ray cluster, e.g. auto or ray://head:10001 (default: $RAY_ADDRESS, else a local Ray)")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="store finished chunks in DIR; a rerun with the same arguments loads them and runs the rest")
    p.set_defaults(func=checked(cmd_verify, p, check_verify_args))
    return p


def _setup_default(app: str, name: str) -> float:
    """The app's campaign default ``name`` (horizon, filter step dt), from its registry record."""
    return float(registry.get(app).defaults[name])


def _app_default(app: str, name: str, fallback):
    """The app's campaign default ``name`` (``control_dt``, ``adversaries``) or ``fallback``."""
    return registry.get(app).defaults.get(name, fallback)


def _adversaries(args) -> tuple:
    a = args.adversaries
    if isinstance(a, _DefaultAdversaries):
        a = _app_default(args.app, "adversaries", a)
    return adversary_list(a) if isinstance(a, str) else tuple(a)


def _control_dt(args) -> float | None:
    """--dt, else the app's ``control_dt``, else None (the campaign then uses the filter's step)."""
    if args.dt is not None:
        return args.dt
    dt = _app_default(args.app, "control_dt", None)
    return None if dt is None else float(dt)


def check_verify_args(args) -> None:
    """Cross-option checks before the campaign builds anything: --horizon a whole number of filter steps,
    --interpolate dividing them, --duration a whole number of control periods (--dt)."""
    filter_dt = _setup_default(args.app, "dt")
    horizon = _setup_default(args.app, "horizon") if args.horizon is None else args.horizon
    what = "--horizon" if args.horizon is not None else f"the {args.app} horizon"
    whole_steps(horizon, filter_dt, what, f"the {args.app} filter's dt")
    steps = round(horizon / filter_dt)
    if steps % args.interpolate:
        raise argparse.ArgumentTypeError(
            f"--interpolate {args.interpolate} must divide the {steps} filter steps of the horizon {horizon:g}")
    dt = filter_dt if _control_dt(args) is None else _control_dt(args)
    dt_what = ("--dt" if args.dt is not None else f"the {args.app} filter's dt" if _control_dt(args) is None
               else f"the {args.app} control period")
    whole_steps(args.duration, dt, "--duration", dt_what)
    if args.robust and not (args.mismatch > 0 or args.disturbance > 0):
        raise argparse.ArgumentTypeError("--robust needs a declared bound: --mismatch > 0 or --disturbance > 0")
    n_adv = len(_adversaries(args))
    if args.trials < n_adv:
        raise argparse.ArgumentTypeError(f"--trials {args.trials} is fewer than the {n_adv} adversaries "
                                         "(at least one trial per adversary)")


def cmd_verify(args) -> int:
    """Exit 1 on a violation beyond --tol in the nominal setting (or any non-finite / out-of-U output)."""
    from .campaign import run_campaign

    own = registry.get(args.app).verify
    if own is not None:  # the app's own campaign (App.verify)
        return own(args)
    out = Path(args.out).resolve()
    setup_kw = {} if args.horizon is None else {"horizon": args.horizon}
    if args.interpolate != 1:
        setup_kw["interpolate"] = args.interpolate
    if args.robust:
        setup_kw["robust"] = {"mismatch": args.mismatch, "disturbance": args.disturbance}
    adversaries = _adversaries(args)
    res = run_campaign(args.app, trials=args.trials, duration=args.duration, dt=_control_dt(args),
                       adversaries=adversaries,
                       mismatch=args.mismatch, noise=args.noise, delay=args.delay, chunk=args.chunk,
                       seed=args.seed, tol=args.tol, cem_population=args.cem_population,
                       cem_iterations=args.cem_iterations, out=out, setup_kw=setup_kw, backend=args.backend,
                       workers=args.workers, ray_address=args.ray_address, resume=args.resume,
                       disturbance=args.disturbance)
    text = res.summary()
    (out / f"summary_{args.app}.txt").write_text(text + "\n")
    print(text)
    return 1 if res.failed else 0
