"""The `safefilter verify APP` subcommand (wired into safefilter.cli by add_parser)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> argparse.ArgumentParser:
    """Add `verify` to an argparse subparsers object."""
    p = sub.add_parser("verify", help="verification campaign: adversarial closed loops inside the SBI")
    p.add_argument("app", choices=["pendulum", "segway"], help="application")
    p.add_argument("--trials", type=int, default=1024, help="trials, split over the adversaries (default 1024)")
    p.add_argument("--duration", type=float, default=3.0, help="simulated time per trial [s] (default 3)")
    p.add_argument("--dt", type=float, default=None, help="control period [s] (default: the filter's step)")
    p.add_argument("--horizon", type=float, default=None, help="backup horizon T (default: the app's)")
    p.add_argument("--interpolate", type=int, default=1,
                   help="filter RK steps of this many control periods, Hermite-interpolated between (default 1)")
    p.add_argument("--adversaries", default="max,min,bangbang,cem", help="comma list of max,min,bangbang,cem")
    p.add_argument("--mismatch", type=float, default=0.0, help="plant parameters scaled by 1 +/- this")
    p.add_argument("--noise", type=float, default=0.0, help="measurement-noise std (state units)")
    p.add_argument("--delay", action="store_true", help="one-step actuation delay")
    p.add_argument("--chunk", type=int, default=256, help="simulations per compiled batch (default 256)")
    p.add_argument("--cem-population", type=int, default=16)
    p.add_argument("--cem-iterations", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tol", type=float, default=1e-6, help="violation tolerance on min h (default 1e-6)")
    p.add_argument("--out", default="out/verify", help="output folder (default out/verify)")
    p.set_defaults(func=cmd_verify)
    return p


def cmd_verify(args) -> int:
    """Exit 1 on a violation beyond --tol in the nominal setting (or any non-finite / out-of-U output)."""
    from .campaign import run_campaign

    out = Path(args.out).resolve()
    setup_kw = {} if args.horizon is None else {"horizon": args.horizon}
    if args.interpolate != 1:
        setup_kw["interpolate"] = args.interpolate
    res = run_campaign(args.app, trials=args.trials, duration=args.duration, dt=args.dt,
                       adversaries=tuple(a.strip() for a in args.adversaries.split(",") if a.strip()),
                       mismatch=args.mismatch, noise=args.noise, delay=args.delay, chunk=args.chunk,
                       seed=args.seed, tol=args.tol, cem_population=args.cem_population,
                       cem_iterations=args.cem_iterations, out=out, setup_kw=setup_kw)
    text = res.summary()
    (out / f"summary_{args.app}.txt").write_text(text + "\n")
    print(text)
    return 1 if res.failed else 0
