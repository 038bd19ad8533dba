"""The manipulator's command: safefilter manipulator [--arm irb6640|ur10] [--small] --out DIR."""

from __future__ import annotations

import argparse

import json

from ...cli_args import nonnegative_int, out_dir, positive_float, report


def cmd_manipulator(args) -> int:
    """Fig. 17 analogue with and without the filter; PNGs + summary."""
    from .figures import run_all, summary_text

    out = out_dir(args.out)
    if args.walks:
        from .figures import random_walks

        d = random_walks(out, args.arm, args.walks, args.duration, args.seed, progress=not args.quiet)
        return report(out, json.dumps(d, indent=2))
    duration = 1.0 if args.small else args.duration
    horizon, dt = (0.3, 0.02) if args.small else (args.horizon, args.dt)
    d = run_all(out, args.arm, duration, horizon, dt, progress=not args.quiet, figures=args.figures)
    return report(out, summary_text(d))


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/manipulator", help="output folder (default out/manipulator)")
    p.add_argument("--figures", default=None, help="folder for the PNGs (default: --out)")
    p.add_argument("--arm", choices=("irb6640", "ur10"), default="irb6640")
    p.add_argument("--duration", type=positive_float, default=30.0, help="simulated seconds (default 30)")
    p.add_argument("--horizon", type=positive_float, default=1.5, help="backup horizon T, s (default 1.5)")
    p.add_argument("--dt", type=positive_float, default=0.01, help="rollout step, s (default 0.01)")
    p.add_argument("--small", action="store_true", help="1 s, T = 0.3 s, dt = 0.02 (tests)")
    p.add_argument("--walks", type=nonnegative_int, default=0,
                   help="instead: this many filtered runs of --duration s with random human walks (a small check)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_manipulator)


def add_commands(commands) -> None:
    """The manipulator's subcommands (App.add_commands)."""
    commands.add_standalone("manipulator", "industrial arm next to a moving human (Sec. VII-B, Fig. 17)", _configure)
