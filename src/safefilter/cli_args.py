"""Argument types and checks shared by the `safefilter` command, `verify` and the apps' commands.

argparse ``type=`` functions: a bad value exits with status 2 and "argument --opt: <message>".
Kept apart from cli.py so that app commands and verify can use them without importing the CLI.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Callable


def _number(text: str, kind=float):
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def _argument_type(kind, ok, requirement: str, doc: str) -> Callable[[str], float]:
    """An argparse type: parse ``text`` as ``kind`` and require ``ok(value)`` ("must be <requirement>")."""
    def parse(text: str):
        v = _number(text, kind)
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text!r}")
        return v

    parse.__doc__ = doc
    return parse


positive_float = _argument_type(float, lambda v: math.isfinite(v) and v > 0, "a positive finite number",
                                "A finite number > 0.")
nonnegative_float = _argument_type(float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0",
                                   "A finite number >= 0.")
finite_float = _argument_type(float, math.isfinite, "a finite number", "Any finite number.")
unit_fraction = _argument_type(float, lambda v: 0 <= v < 1, "in [0, 1)", "A number in [0, 1).")
positive_int = _argument_type(int, lambda v: v >= 1, "a positive integer", "An integer >= 1.")
nonnegative_int = _argument_type(int, lambda v: v >= 0, "an integer >= 0", "An integer >= 0.")
grid_size = _argument_type(int, lambda v: v >= 2, "an integer >= 2 (points per axis)",
                           "Grid points per axis: an integer >= 2.")


def parse_floats(text: str) -> list[float]:
    """Comma-separated numbers."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def whole_steps(value: float, dt: float, what: str, dt_what: str = "--dt") -> None:
    """ArgumentTypeError unless ``value`` is a whole number (>= 1) of steps ``dt``, within 1e-9 relative."""
    steps = round(value / dt)
    if steps < 1:
        raise argparse.ArgumentTypeError(f"{what} {value:g} is shorter than one step of {dt_what} = {dt:g}")
    if abs(steps * dt - value) > 1e-9 * value:
        raise argparse.ArgumentTypeError(
            f"{what} {value:g} is not a whole number of steps of {dt_what} = {dt:g} ({value / dt:.6g} steps)")


def checked(func, parser: argparse.ArgumentParser, check):
    """``func`` run after ``check(args)``; an ArgumentTypeError from the check becomes ``parser.error``
    (usage and message on stderr, exit status 2) before any work starts."""
    def run(args):
        try:
            check(args)
        except argparse.ArgumentTypeError as e:
            parser.error(str(e))
        return func(args)

    run.__name__, run.__doc__, run.__wrapped__, run.check = func.__name__, func.__doc__, func, check
    return run


def out_dir(path: str) -> Path:
    """The output folder, created."""
    p = Path(path).resolve()
    p.mkdir(parents=True, exist_ok=True)
    return p


def report(out: Path, text: str) -> int:
    """Write summary.txt next to the figures and print it; exit status 0."""
    text = text.rstrip("\n") + "\n"
    (out / "summary.txt").write_text(text)
    print(text)
    return 0
