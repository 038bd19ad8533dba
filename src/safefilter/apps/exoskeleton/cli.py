"""The exoskeleton's command: safefilter exoskeleton --out DIR (figures and summary of Sec. VII-C)."""

from __future__ import annotations

import argparse

from ...cli_args import out_dir, positive_int, report


def cmd_exoskeleton(args) -> int:
    """Joint guides (58)-(62) for every user type and guide shape, the foot guide (63)-(64); PNGs + summary."""
    from .figures import run_all, summary_text

    out = out_dir(args.out)
    d = run_all(out, count=args.steps, seed=args.seed, progress=not args.quiet)
    return report(out, summary_text(d))


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/exoskeleton", help="output folder (default out/exoskeleton)")
    p.add_argument("--steps", type=positive_int, default=30, help="steps simulated per case (default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_exoskeleton)


def add_commands(commands) -> None:
    """The exoskeleton's subcommands (App.add_commands)."""
    help = "exoskeleton virtual guides (Sec. VII-C): joint and foot guides, 5 user types, figures + summary"
    commands.add_standalone("exoskeleton", help, _configure)
