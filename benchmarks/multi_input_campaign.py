"""Verification campaigns for multi-input implicit filters (issue #12): 2 and 3 inputs, adversarial commands.

    taskset -c 1 .venv/bin/python benchmarks/multi_input_campaign.py [--trials 10000] [--duration 2]

Systems: 2-D and 3-D double integrators (2 and 3 inputs, |u_i| <= 1) in a box
with the round obstacles of benchmarks/multi_input.py (three discs) or two
spheres, T = 1 s, dt = 0.01; backup law: saturated PD to rest at the origin;
backup set: its Lyapunov ellipsoid, verified at construction (inside the safety
set, invariant). Initial states are drawn inside the SBI; commands are max, min
and bang-bang of every input (``run_campaign``; the batch is trials-last, see
sim.batch_mode); a violation is h < -1e-6 anywhere on the closed loop. (A first
run with the benchmark's "slow speeds anywhere" rest set, which is not inside
the safety set near the obstacles, had 86 violations in 10200 trials, min h
-0.034: the unchecked backup set let the braking rollout end next to an
obstacle. Hence a verified backup set here.) Prints each campaign's summary.
"""

from __future__ import annotations

import argparse
import time

import safefilter  # noqa: F401  (first: applies the XLA CPU option before JAX initialises)

from safefilter.verify.campaign import run_campaign, sbi_sampler  # noqa: E402

from safefilter.verify.examples import OBSTACLES, SPHERES, point_mass  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10000)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--systems", nargs="+", default=["2-input", "3-input"])
    a = ap.parse_args()
    print(f"{len(OBSTACLES)} obstacles (2-input), {len(SPHERES)} spheres (3-input)")
    for name in a.systems:
        k, centres = (2, OBSTACLES) if name == "2-input" else (3, SPHERES)
        system, filt, (safety, backup, bset, lo, hi) = point_mass(k, centres)
        sampler = sbi_sampler(system, safety, backup, bset, 1.0, 0.01, lo, hi)
        t0 = time.perf_counter()
        res = run_campaign((system, filt, sampler), trials=a.trials, duration=a.duration, dt=0.01,
                           adversaries=("max", "min", "bangbang"))
        print(f"\n## {name}: {a.trials} trials x {a.duration} s, {time.perf_counter() - t0:.0f} s\n")
        print(res.summary())


if __name__ == "__main__":
    main()
