"""Verification campaigns for multi-input implicit filters (issue #12): 2 and 3 inputs, adversarial commands.

    taskset -c 1 .venv/bin/python benchmarks/multi_input_campaign.py [--trials 10000] [--duration 2]

Systems: the 2-input double integrator of benchmarks/multi_input.py (a box and
three round obstacles, T = 1 s, dt = 0.01), and a 3-input one (3-D double
integrator, |u_i| <= 1, a box and two spherical obstacles, T = 1 s, dt = 0.01).
Initial states are drawn inside the SBI; commands are max, min and bang-bang of
every input (``run_campaign``; the batch is mapped, see sim.batch_mode); a
violation is h < -1e-6 anywhere on the closed loop. The backup set (slow speeds)
is not inside the safety set near the obstacles, so its construction check is
skipped: the campaign is the evidence. Prints each campaign's summary.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import safefilter as sf  # first: applies the XLA CPU option before JAX initialises

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from safefilter.verify.campaign import run_campaign, sbi_sampler  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from multi_input import OBSTACLES, di_filter, double_integrator  # noqa: E402

SPHERES = ((0.6, 0.3, 0.0), (-0.5, -0.6, 0.4))


def three_input():
    s = double_integrator(3)
    lo, hi = np.r_[-1.5 * np.ones(3), -np.ones(3)], np.r_[1.5 * np.ones(3), np.ones(3)]

    def h(x):
        obs = [jnp.sum((x[:3] - jnp.array(c)) ** 2) - 0.09 for c in SPHERES]
        return jnp.concatenate([x - lo, hi - x, jnp.stack(obs)])

    backup = sf.saturate(lambda x: -3.0 * x[3:], s)
    bset = sf.FunctionSet(lambda x: jnp.array([0.02 - jnp.sum(x[3:] ** 2)]), 6, bounds=(lo, hi))
    safety = sf.FunctionSet(h, 6, bounds=(lo, hi))
    return s, sf.ImplicitFilter(s, safety, backup, bset, 1.0, 0.01, check_backup_set=False), (safety, backup, bset, lo, hi)


def two_input():
    f = di_filter("active_set")
    lo, hi = np.array([-2.0, -2.0, -1.0, -1.0]), np.array([2.0, 2.0, 1.0, 1.0])
    return f.system, f, (f.problem.safety, f.problem.backup, f.problem.backup_set, lo, hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=10000)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--systems", nargs="+", default=["2-input", "3-input"])
    a = ap.parse_args()
    print(f"{len(OBSTACLES)} obstacles (2-input), {len(SPHERES)} spheres (3-input)")
    for name in a.systems:
        system, filt, (safety, backup, bset, lo, hi) = two_input() if name == "2-input" else three_input()
        sampler = sbi_sampler(system, safety, backup, bset, 1.0, 0.01, lo, hi)
        t0 = time.perf_counter()
        res = run_campaign((system, filt, sampler), trials=a.trials, duration=a.duration, dt=0.01,
                           adversaries=("max", "min", "bangbang"))
        print(f"\n## {name}: {a.trials} trials x {a.duration} s, {time.perf_counter() - t0:.0f} s\n")
        print(res.summary())


if __name__ == "__main__":
    main()
