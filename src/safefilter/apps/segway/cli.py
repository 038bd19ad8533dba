"""The Segway's commands: safefilter demo segway (Fig. 13), and its shortcut safefilter segway."""

from __future__ import annotations

import argparse

from ...cli_args import out_dir, report


def cmd_fig13(args) -> int:
    """Fig. 13 (Sec. VII-A): Segway tracking commanded positions, with and without the filter."""
    from .scenario import compare_formulations, comparison_text, figure13, summary_text

    out = out_dir(args.out)
    text = summary_text(figure13(out))
    if args.compare:  # every formulation of scenario.FORMULATIONS on the same commands (docs/segway.md)
        text += "\nFig. 13 run, filter formulations compared:\n" + comparison_text(compare_formulations(progress=True))
    return report(out, text)


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/segway", help="output folder (default out/segway)")
    p.add_argument("--compare", action="store_true",
                   help="also run Fig. 13 with each formulation of scenario.FORMULATIONS (fallbacks, total variation)")
    p.set_defaults(func=cmd_fig13)


def add_commands(commands) -> None:
    """The Segway's subcommands (App.add_commands)."""
    help = "Segway (Sec. VII-A): Fig. 13 with and without the filter"
    commands.add("demo", help, _configure)
    commands.add_standalone("segway", help, _configure)
