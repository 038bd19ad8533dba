"""`safefilter` command line: demos and the paper's figures, written to a folder.

Commands come from the app registry (safefilter.apps.registry): ``safefilter <command> <app>``
for every command an app declares, ``safefilter verify <app>`` for every app with a campaign
setup. This module names no app.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from typing import Callable

from .cli_args import (checked, finite_float, grid_size, nonnegative_float, nonnegative_int,  # noqa: F401
                       positive_float, positive_int, unit_fraction, whole_steps)


@dataclass
class _Command:
    """One ``safefilter <command> <app>`` subcommand, collected from the apps before parsers are built."""

    helps: dict[str, str] = field(default_factory=dict)  # app -> help
    configure: dict[str, Callable] = field(default_factory=dict)  # app -> configure(parser)


class _Collector:
    """The registry.Commands an app's ``add_commands`` writes into (for one app)."""

    def __init__(self, app: str, commands: dict[str, _Command], standalone: dict[str, tuple]):
        self.app, self._commands, self._standalone = app, commands, standalone

    def add(self, command: str, help: str, configure: Callable) -> None:
        c = self._commands.setdefault(command, _Command())
        c.helps[self.app], c.configure[self.app] = help, configure

    def add_standalone(self, command: str, help: str, configure: Callable) -> None:
        if command in self._standalone:
            raise ValueError(f"command {command!r} is added by apps {self._standalone[command][0]!r} and {self.app!r}")
        self._standalone[command] = (self.app, help, configure)


def _app_commands() -> tuple[dict[str, _Command], dict[str, tuple]]:
    """Every app's commands, gathered through the registry."""
    from .apps import registry

    commands: dict[str, _Command] = {}
    standalone: dict[str, tuple] = {}
    for name, app in registry.apps().items():
        if app.add_commands is not None:
            app.add_commands(_Collector(name, commands, standalone))
    return commands, standalone


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="safefilter", description="Backup-set safety filters: demos and figures.")
    sub = ap.add_subparsers(dest="command", required=True)
    commands, standalone = _app_commands()
    for cmd, c in commands.items():
        help = "; ".join(f"{app}: {h}" for app, h in c.helps.items())
        p = sub.add_parser(cmd, help=help, description=help)
        apps = p.add_subparsers(dest="app", metavar="app", required=True,
                                help=f"application: {', '.join(c.helps)}")
        for app, configure in c.configure.items():
            configure(apps.add_parser(app, help=c.helps[app], description=c.helps[app]))
    for cmd, (app, help, configure) in standalone.items():
        if cmd in commands:
            raise ValueError(f"app {app!r} adds the command {cmd!r}, which other apps use with an app argument")
        configure(sub.add_parser(cmd, help=help, description=help))
    from .verify.cli import add_parser as add_verify_parser

    add_verify_parser(sub)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from ._config import enable_compilation_cache

    enable_compilation_cache()  # later runs load the filters' compiled checks and calls from disk
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
