"""Construction cost of the app filters, by phase (issue #11, "Construction cost").

    taskset -c 0 .venv/bin/python benchmarks/construction.py [--runs 3] [--profile CASE]

Every run is a fresh process (JAX caches compiles within one), cases
alternate, and the table gives medians over runs. "build" is make() plus the
filter constructor (margins and checks included), "compile" the first call.
Each phase is a timing wrapper around one library function (inclusive time;
"self" excludes the phases nested in it) and also counts the XLA backend
compiles and the tracing/lowering time JAX reports while it runs.
``--profile CASE`` prints the cProfile top functions of one build instead.
``--against SRC`` also runs every child with PYTHONPATH=SRC (another
checkout's src/, e.g. the commit before a change), alternating with this
one, and gives both rows: a same-period comparison on a shared machine.
The XLA compile counts (make(), constructor, first call) are noise-free.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import json
import os
import pstats
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

CASES = ("pendulum", "segway", "pendulum_blending")
# (module, attribute): the phases, wrapped where the caller looks them up
PHASES = (
    ("safefilter.apps.pendulum.model", "lyapunov_backup_set"),
    ("safefilter.apps.segway.model", "lyapunov_backup_set"),
    ("safefilter.apps.segway.model", "lqr"),
    ("safefilter.problem", "_check_backup_law"),
    ("safefilter.problem", "_slope_jump"),
    ("safefilter.problem", "_check_backup_set"),
    ("safefilter.problem", "check_backup_set_in_safety"),
    ("safefilter.problem", "check_backup_set_invariance"),
    ("safefilter.problem", "theorem1_margins"),
    ("safefilter.problem", "integration_error"),
    ("safefilter.filters.base.CompiledFilter", "_compile"),
)
OTHER = "rest of the build (outside the phases)"
COMPILE_EVENTS = {"/jax/core/compile/backend_compile_duration": "xla",
                  "/jax/core/compile/jaxpr_trace_duration": "trace",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower"}


class Phases:
    """Inclusive/self seconds, calls and JAX compile work per wrapped function (nesting tracked)."""

    def __init__(self) -> None:
        self.stack: list[str] = [OTHER]
        self.stats: dict[str, dict[str, float]] = {}
        self.compiled: dict[str, dict[str, tuple[int, float]]] = {}  # phase -> jitted function -> (compiles, s)
        self.compiles = 0  # every XLA backend compile so far

    def _row(self, name: str) -> dict[str, float]:
        return self.stats.setdefault(name, {"calls": 0, "incl": 0.0, "self": 0.0, "xla": 0.0, "xla_n": 0,
                                            "trace": 0.0, "lower": 0.0})

    def wrap(self, name: str, fn: Callable) -> Callable:
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            self.stack.append(name)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self.stack.pop()
                row = self._row(name)
                row["calls"] += 1
                if name not in self.stack:  # recursion / re-entry counted once
                    row["incl"] += dt
                row["self"] += dt
                if self.stack[-1] != OTHER:
                    self._row(self.stack[-1])["self"] -= dt
        return timed

    def on_event(self, event: str, duration: float, fun_name: str = "?", **_) -> None:
        kind = COMPILE_EVENTS.get(event)
        if kind:
            row = self._row(self.stack[-1])
            row[kind] += duration
            if kind == "xla":
                self.compiles += 1
                row["xla_n"] += 1
                n, t = self.compiled.setdefault(self.stack[-1], {}).get(fun_name, (0, 0.0))
                self.compiled[self.stack[-1]][fun_name] = (n + 1, t + duration)

    def install(self) -> None:
        import importlib

        import jax

        jax.monitoring.register_event_duration_secs_listener(self.on_event)
        for mod, attr in PHASES:
            path = mod.split(".")
            try:
                owner = importlib.import_module(mod)
            except ModuleNotFoundError:  # a class inside a module
                owner = getattr(importlib.import_module(".".join(path[:-1])), path[-1])
            if hasattr(owner, attr):  # a phase another version of the code lacks is not timed
                setattr(owner, attr, self.wrap(attr, getattr(owner, attr)))


def build(case: str, after_make: Callable[[], None] = lambda: None):
    """(the filter of one case built from scratch, seconds of that in make(): the backup set and model)."""
    from safefilter.apps import pendulum, segway

    t0 = time.perf_counter()
    app = segway.make() if case == "segway" else pendulum.make()
    t_make = time.perf_counter() - t0
    after_make()
    if case == "pendulum":
        return app.filter(5.0, 0.01), t_make
    if case == "segway":
        return app.filter(), t_make
    from safefilter.apps.pendulum import blending as pendulum_blending

    return pendulum_blending.blending_filter(app), t_make


def child(case: str, cache: str | None = None) -> dict:
    t0 = time.perf_counter()
    import safefilter  # noqa: F401

    if cache:
        safefilter.enable_compilation_cache(cache)
    t_import = time.perf_counter() - t0
    ph = Phases()
    ph.install()
    t1, c1 = time.perf_counter(), time.process_time()
    made = []
    filt, t_make = build(case, lambda: made.append((ph.compiles, time.process_time())))
    t_build, c_build = time.perf_counter() - t1, time.process_time()
    n_build = ph.compiles
    accounted = sum(r["self"] for r in ph.stats.values())
    rest = ph._row(OTHER)
    rest["incl"] = rest["self"] = t_build - accounted
    ph.stack = ["first call"]
    t2, c2 = time.perf_counter(), time.process_time()
    filt.compile()
    t_first, c_first = time.perf_counter() - t2, time.process_time() - c2
    ph._row("first call")["incl"] = ph._row("first call")["self"] = t_first
    return {"import": t_import, "build": t_build, "make": t_make, "filter": t_build - t_make, "first_call": t_first,
            "make_compiles": made[0][0], "filter_compiles": n_build - made[0][0],
            "first_call_compiles": ph.compiles - n_build,
            "make_cpu": made[0][1] - c1, "filter_cpu": c_build - made[0][1], "first_call_cpu": c_first,
            "phases": ph.stats, "compiled": ph.compiled}


def profile(case: str, top: int = 30) -> None:
    """cProfile of one build, then each phase's XLA compiles by jitted function (compiles, seconds)."""
    import safefilter  # noqa: F401

    ph = Phases()
    ph.install()
    pr = cProfile.Profile()
    pr.enable()
    build(case)[0]
    pr.disable()
    pstats.Stats(pr).sort_stats("cumulative").print_stats(top)
    for phase, funs in ph.compiled.items():
        print(f"{phase}: " + ", ".join(f"{f} x{n} ({t:.2f} s)" for f, (n, t) in
                                       sorted(funs.items(), key=lambda kv: -kv[1][1])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--child", choices=CASES)
    ap.add_argument("--profile", choices=CASES)
    ap.add_argument("--against", default=None, help="also run every child with PYTHONPATH=AGAINST, alternating")
    ap.add_argument("--cache", default=None, help="persistent compilation cache folder (sf.enable_compilation_cache)"
                    "; the first run of each case fills it, the table gives the later (warm) runs")
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.cache)))
        return
    if a.profile:
        profile(a.profile)
        return
    versions = ([("against", {**os.environ, "PYTHONPATH": a.against})] if a.against else []) + [("this", None)]
    runs: dict[tuple[str, str], list[dict]] = {(c, v): [] for c in a.cases for v, _ in versions}
    for r in range(a.runs + (1 if a.cache else 0)):
        for case in a.cases:
            for version, env in versions:
                cmd = [sys.executable, "-W", "ignore", __file__, "--child", case] + (
                    ["--cache", a.cache] if a.cache else [])
                out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=Path(__file__).parent.parent,
                                     env=env)
                if a.cache and r == 0:
                    continue  # the cold run that fills the cache
                runs[case, version].append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"run {r + 1}/{a.runs} done", file=sys.stderr, flush=True)
    med = lambda xs: float(np.median(xs))  # noqa: E731
    warm = f" --cache {a.cache}" if a.cache else ""
    against = f" --against {a.against}" if a.against else ""
    print(f"Construction, median of {a.runs} fresh processes (s){', compilation cache warm' if warm else ''}; "
          f"command: `taskset -c 0 .venv/bin/python benchmarks/construction.py --runs {a.runs}{warm}{against}`\n")
    print("Wall seconds; in brackets the process's CPU seconds (all threads, pinned to one core: what a core of "
          "its own would take, less sensitive to other processes on it)\n")
    print("| case | code | import safefilter | make() (model, backup set) | XLA compiles | filter constructor | "
          "XLA compiles | first call (compile) | XLA compiles |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (case, version), rs in runs.items():
        g = lambda f: med([r.get(f, np.nan) for r in rs])  # noqa: E731
        code = a.against if version == "against" else "this"
        print(f"| {case} | {code} | {g('import'):.2f} | {g('make'):.2f} ({g('make_cpu'):.2f}) | "
              f"{g('make_compiles'):.0f} | {g('filter'):.2f} ({g('filter_cpu'):.2f}) | {g('filter_compiles'):.0f} | "
              f"{g('first_call'):.2f} ({g('first_call_cpu'):.2f}) | {g('first_call_compiles'):.0f} |")
    for (case, version), rs in runs.items():
        if version != "this":
            continue
        names = sorted({k for r in rs for k in r["phases"]}, key=lambda k: -med([r["phases"].get(k, {}).get(
            "self", 0.0) for r in rs]))
        print(f"\n{case}: phases (median s; self = without the nested phases; XLA = backend compiles inside,"
              " trace/lower = JAX tracing and lowering inside)\n")
        print("| phase | calls | inclusive | self | XLA compiles | XLA compile s | trace s | lower s |")
        print("|---|---|---|---|---|---|---|---|")
        for k in names:
            g = lambda f: med([r["phases"].get(k, {}).get(f, 0.0) for r in rs])  # noqa: E731
            print(f"| {k} | {g('calls'):.0f} | {g('incl'):.2f} | {g('self'):.2f} | {g('xla_n'):.0f} | "
                  f"{g('xla'):.2f} | {g('trace'):.2f} | {g('lower'):.2f} |")


if __name__ == "__main__":
    main()
