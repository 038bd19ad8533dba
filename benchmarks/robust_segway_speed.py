"""Per-trial time of the Segway's 16-corner robust filter (+-10 % mismatch, issue #18): the vertex term
against the earlier E(x) e_j form, same process, back to back.

    PYTHONPATH=src taskset -c 0 nice -n 10 .venv/bin/python benchmarks/robust_segway_speed.py [--trials 48]

Both filters come from the same declaration (``segway.campaign.robust_parts``, +-10 % on mb, Jw, K, mu_v:
16 corners) and differ only in how a vertex field is written:

* *matrix* (the form before this benchmark, reproduced here): x' = f_cl(x) + E(x) e_j, the 16 columns of
  E(x) the differences rhs(x, u_b(x), theta_i) - f_cl(x) of all corners, so under the vmap over the vertices
  every vertex evaluates all 16 corner plants (256 plant evaluations per field evaluation);
* *term* (``robust.parameter_vertices`` now): x' = f_cl(x) + F(x, theta_j), F = rhs(x, u_b(x), theta_j) -
  f_cl(x), one corner plant per vertex (rollouts.VertexTerm).

For each: the construction time (BackupProblem's checks and margins at every corner), then the campaign of
``safefilter verify segway --robust --mismatch 0.1`` (2 s per trial, interpolate 10, chunks of 16, adversaries
max/min/bangbang) on the same initial states: one block of 16 trials to compile, then ``--trials`` trials timed
(``--repeats`` times, median). Also the jitted ``filt.step`` (median over ``--calls`` states of the robust SBI)
and the largest difference between the two filters' outputs on those states (the same filter, up to rounding).
"""

from __future__ import annotations

import argparse
import itertools
import time
from dataclasses import replace

import safefilter  # noqa: F401  (float64, XLA CPU options)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from safefilter.apps.segway import campaign as sc  # noqa: E402
from safefilter.rollouts import DisturbanceVertices  # noqa: E402
from safefilter.verify.campaign import run_campaign  # noqa: E402


def matrix_vertices(rhs, system, backup, lower, upper) -> DisturbanceVertices:
    """The earlier robust.parameter_vertices: vertex j = f_cl + E(x) e_j, E(x) all corners' differences."""
    thetas = jnp.asarray(np.array(list(itertools.product(*zip(lower, upper)))))
    f_cl = system.closed_loop(backup)

    def E(x):
        u = backup(x)
        return jax.vmap(lambda th: rhs(x, u, th) - f_cl(x))(thetas).T  # (n, V)

    return DisturbanceVertices(np.eye(thetas.shape[0]), matrix=E)


def median_us(fn, X, U) -> float:
    for i in range(20):
        jax.block_until_ready(fn(X[i % len(X)], U[i % len(U)]))
    ts = []
    for x, u in zip(X, U):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x, u))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e6)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mismatch", type=float, default=0.1)
    ap.add_argument("--trials", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--calls", type=int, default=300)
    args = ap.parse_args()
    m = args.mismatch
    lo, hi = np.full(len(sc.MISMATCH), 1 - m), np.full(len(sc.MISMATCH), 1 + m)
    declared = sc.robust_parts

    def matrix_parts(seg, plant, mismatch=0.0, disturbance=0.0):  # the same bound, the earlier vertex fields
        bound, _ = declared(seg, plant, mismatch=mismatch, disturbance=disturbance)
        return bound, matrix_vertices(plant, seg.system, seg.backup, lo, hi)

    setups, build = {}, {}
    for name, parts in (("matrix", matrix_parts), ("term", declared)):
        sc.robust_parts = parts  # setup() looks it up at call time
        t0 = time.perf_counter()
        setups[name] = sc.setup(robust={"mismatch": m}, interpolate=10)
        build[name] = time.perf_counter() - t0
    sc.robust_parts = declared
    new = setups["term"]
    print(f"built: {build}", flush=True)
    X = new.sample(np.random.default_rng(0), args.calls)
    U = np.random.default_rng(1).uniform(-20, 20, (args.calls, 1))
    outs, step_us, trial_ms = {}, {}, {}
    for name, s in setups.items():  # back to back, same process
        step = jax.jit(s.filt.step)
        outs[name] = np.array([np.asarray(step(jnp.asarray(x), jnp.asarray(u))[0]) for x, u in zip(X, U)])
        step_us[name] = median_us(lambda x, u: step(jnp.asarray(x), jnp.asarray(u))[0], X, U)
        kw = dict(duration=2.0, adversaries=("max", "min", "bangbang"), mismatch=m, chunk=16, progress=False,
                  worst=False)
        run_campaign(s, trials=16, seed=0, **kw)  # compile
        walls = []
        for r in range(args.repeats):
            res = run_campaign(s, trials=args.trials, seed=1 + r, **kw)
            walls.append(res.wall_s)
            print(f"{name}: {args.trials} trials in {res.wall_s:.1f} s, {res.violations} violations", flush=True)
        trial_ms[name] = 1e3 * float(np.median(walls)) / args.trials
    print("\n| vertex fields | build [s] | jitted step [us] | per trial [ms] |")
    print("|---|---|---|---|")
    for name in setups:
        print(f"| {name} | {build[name]:.0f} | {step_us[name]:.0f} | {trial_ms[name]:.0f} |")
    print(f"\nratio matrix / term: step {step_us['matrix'] / step_us['term']:.2f}, "
          f"trial {trial_ms['matrix'] / trial_ms['term']:.2f}; largest |u_matrix - u_term| on {args.calls} states: "
          f"{np.max(np.abs(outs['matrix'] - outs['term'])):.3g}")
    print(f"jax {jax.__version__}, numpy {np.__version__}")


if __name__ == "__main__":
    main()
