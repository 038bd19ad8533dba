"""The app registry: which worked applications exist, their CLI commands and campaign setups.

Discovery: every subpackage of ``safefilter.apps`` (found with ``pkgutil`` on the
package's ``__path__``) is imported the first time the registry is asked, and
registers its :class:`App` on import with :func:`register`. Adding an app is
adding a folder ``apps/<name>/`` whose ``__init__.py`` calls ``register``: no
library file changes. Apps defined elsewhere call :func:`register` themselves.

The library (cli, verify) reaches apps only through this module, which imports
app packages lazily (importlib), never by a static import.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol


class Commands(Protocol):
    """What an app's ``add_commands`` gets from the CLI (safefilter.cli)."""

    def add(self, command: str, help: str, configure: Callable) -> None:
        """Offer ``safefilter <command> <app>``; ``configure(parser)`` adds its options and ``func``."""

    def add_standalone(self, command: str, help: str, configure: Callable) -> None:
        """Offer ``safefilter <command>`` (no app argument), e.g. a shortcut kept for compatibility."""


@dataclass(frozen=True)
class App:
    """One application.

    ``add_commands(commands)``: declares its CLI subcommands (see Commands).
    ``setup(**kw) -> CampaignSetup``: the verification-campaign factory; ``defaults``
    holds its defaults the CLI checks options against (``horizon``, ``dt``).
    ``bundle_types``: the app's bundle classes (e.g. what ``make()`` returns), so
    that ``as_setup(bundle)`` finds the app.
    """

    name: str
    description: str
    add_commands: Callable[[Commands], None] | None = None
    setup: Callable[..., Any] | None = None
    defaults: Mapping[str, float] = field(default_factory=dict)
    bundle_types: tuple = ()
    verify: Callable[[Any], int] | None = None


_APPS: dict[str, App] = {}


def register(app: App) -> App:
    """Add (or replace) ``app`` under its name; returns it."""
    if not app.name or not app.name.replace("-", "_").isidentifier():
        raise ValueError(f"an app name must be a word (letters, digits, _ or -), got {app.name!r}")
    _APPS[app.name] = app
    return app


def unregister(name: str) -> None:
    """Remove an app (tests, plug-ins that unload)."""
    _APPS.pop(name, None)


def discover() -> None:
    """Import every subpackage of ``safefilter.apps`` (each registers itself on import)."""
    package = importlib.import_module(__package__)
    for info in pkgutil.iter_modules(package.__path__):
        if info.ispkg:
            importlib.import_module(f"{__package__}.{info.name}")


def apps() -> dict[str, App]:
    """All registered apps by name, sorted, after discovery."""
    discover()
    return dict(sorted(_APPS.items()))


def names(*, with_setup: bool = False, with_verify: bool = False) -> list[str]:
    """Names of the apps (``with_setup``: only those with a campaign setup; ``with_verify``: with a campaign
    setup or their own ``verify``)."""
    return [n for n, a in apps().items()
            if (a.setup is not None or not with_setup) and (a.setup is not None or a.verify is not None or not with_verify)]


def get(name: str) -> App:
    """The app called ``name``; ValueError listing the known ones otherwise."""
    found = apps()
    if name not in found:
        raise ValueError(f"unknown app {name!r}; choose from {', '.join(map(repr, found)) or 'none'}")
    return found[name]


def for_bundle(obj) -> App | None:
    """The app whose bundle class ``obj`` is an instance of, or None."""
    return next((a for a in apps().values() if a.bundle_types and isinstance(obj, a.bundle_types)), None)
