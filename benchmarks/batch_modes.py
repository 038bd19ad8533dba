"""Batched closed loops by batch mode (issue #12): trials last, mapped, vmapped, in one run.

    taskset -c 1 .venv/bin/python benchmarks/batch_modes.py [--trials 256] [--steps 50] [--rounds 5]
        [--systems pendulum di di-active di-relaxed pm3 pm3-active chain]

``simulate_batch`` of each filter (the same closed loops in every mode: u_des uniform in U, initial
states inside the SBI) with ``mode='last'`` (sim.trials_last), ``'map'`` and ``'vmap'``, rounds
interleaved; medians of closed-loop steps/s, the first call's seconds (compile included), and the
closed loops' intervention and fallback rates (one program traced per mode from the same single-trial
step: the modes give the same statuses, checked). Prints markdown; ``*`` marks what sim.batch_mode picks.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import safefilter as sf  # first: applies the XLA CPU option before JAX initialises

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from multi_input import chain_filter, di_filter, pm3_filter  # noqa: E402
from safefilter.apps import pendulum, segway  # noqa: E402

SYSTEMS = {  # name: (label, maker, modes)
    "pendulum": ("pendulum m = 1, interval fold", lambda: pendulum.make().filter(1.0, 0.01), ("vmap", "last")),
    "segway": ("Segway m = 1, interval fold", lambda: segway.make().filter(), ("vmap", "last")),
    "di": ("2-input integrator, enumerate", lambda: di_filter("enumerate"), ("last", "map", "vmap")),
    "di-active": ("2-input integrator, active_set", lambda: di_filter("active_set"), ("last", "map")),
    "di-relaxed": ("2-input integrator, enumerate, relax=1e4", lambda: di_filter("enumerate", relax=1e4),
                   ("last", "map")),
    "pm3": ("3-input integrator, enumerate", lambda: pm3_filter("enumerate"), ("last", "map")),
    "pm3-active": ("3-input integrator, active_set", lambda: pm3_filter("active_set"), ("last", "map")),
    "chain": ("13-state 6-input chain, active_set", lambda: chain_filter("active_set"), ("last", "map")),
}


def states(key: str, f, trials: int, rng) -> np.ndarray:
    """Initial states inside the filter's SBI: candidates (inside the box, slower than the limits; the
    chain at time 0) whose first filter call is OK."""
    n, k = f.system.n, 4 * trials
    if key == "pendulum":
        cand = rng.uniform(-0.3, 0.3, (k, 2))
    elif key == "segway":
        cand = segway.make().x_eq + rng.uniform(-1, 1, (k, 4)) * np.array([0.5, 0.3, 0.05, 0.1])
    elif key == "chain":
        cand = np.c_[rng.uniform(-0.5, 0.5, (k, 12)), np.zeros(k)]
    else:
        cand = np.c_[rng.uniform(-1.2, 1.2, (k, n // 2)), rng.uniform(-0.5, 0.5, (k, n // 2))]
    first = sf.simulate_batch(f.system, f, cand, np.zeros((k, 1, f.system.m)), 0.01)
    inside = cand[np.asarray(first.info.status)[:, 0] == 0]
    if len(inside) < trials:
        raise RuntimeError(f"{key}: only {len(inside)} of {k} candidate states are inside the SBI")
    return inside[:trials]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=256)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS))
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"Batched closed loops, {a.trials} trials x {a.steps} steps, dt = 0.01; {platform.machine()}, "
          f"JAX {jax.__version__}; medians of {a.rounds} interleaved rounds; command: `taskset -c 1 "
          f".venv/bin/python benchmarks/batch_modes.py --trials {a.trials}`\n")
    print("| system | mode | steps/s | ratio to map (or vmap) | first call s | intervention % | fallback % |")
    print("|---|---|---|---|---|---|---|")
    for key in a.systems:
        label, make, modes = SYSTEMS[key]
        f = make()
        x0 = states(key, f, a.trials, rng)
        lo, hi = f.system.u_min, f.system.u_max
        u_des = rng.uniform(lo, hi, (a.trials, a.steps, f.system.m))
        first, rates, stats = {}, {m: [] for m in modes}, {}
        for mode in modes:
            t0 = time.perf_counter()
            res = sf.simulate_batch(f.system, f, x0, u_des, 0.01, mode=mode)
            first[mode] = time.perf_counter() - t0
            st = np.asarray(res.info.status)
            stats[mode] = (np.mean(np.max(np.abs(res.u - u_des), axis=-1) > 1e-6), np.mean(st != 0), st)
        ref = stats[modes[0]][2]
        for mode in modes[1:]:
            same = np.mean(stats[mode][2] == ref)
            assert same > 0.999, f"{key}: modes {modes[0]} and {mode} agree on only {same:.4f} of the statuses"
        for _ in range(a.rounds):
            for mode in modes:
                t0 = time.perf_counter()
                sf.simulate_batch(f.system, f, x0, u_des, 0.01, mode=mode)
                rates[mode].append(a.trials * a.steps / (time.perf_counter() - t0))
        picked = sf.sim.batch_mode(f)
        base = np.median(rates["map" if "map" in modes else "vmap"])
        for mode in modes:
            r = np.median(rates[mode])
            print(f"| {label} | {mode}{' *' if mode == picked else ''} | {r:,.0f} | {r / base:.2f} | "
                  f"{first[mode]:.1f} | {100 * stats[mode][0]:.1f} | {100 * stats[mode][1]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
