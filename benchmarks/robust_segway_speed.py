"""Per-trial time of the Segway's 16-corner robust filter (+-10 % mismatch, issue #18): the vertex term
against the earlier E(x) e_j form, same process, back to back.

    PYTHONPATH=src taskset -c 0 nice -n 10 .venv/bin/python benchmarks/robust_segway_speed.py [--block 96 --blocks 3]

Both filters come from the same declaration (``segway.campaign.robust_parts``, +-10 % on mb, Jw, K, mu_v:
16 corners) and differ only in how a vertex field is written:

* *matrix* (the form before this benchmark, reproduced here): x' = f_cl(x) + E(x) e_j, the 16 columns of
  E(x) the differences rhs(x, u_b(x), theta_i) - f_cl(x) of all corners, so under the vmap over the vertices
  every vertex evaluates all 16 corner plants (256 plant evaluations per field evaluation);
* *term* (``robust.parameter_vertices`` now): x' = f_cl(x) + F(x, theta_j), F = rhs(x, u_b(x), theta_j) -
  f_cl(x), one corner plant per vertex (rollouts.VertexTerm).

and in how the campaign runs them: *before*, run_campaign compiled a new batched simulation for every call, i.e.
for every block of benchmarks/robust_campaigns.py (emulated here by clearing its cache before each block); *now*
the blocks reuse the first block's (verify.campaign._sim_for). For each: the construction time (BackupProblem's
checks and margins at every corner), then ``--blocks`` blocks of ``--block`` trials of the campaign of
``benchmarks/robust_campaigns.py segway --mismatch 0.1`` (2 s per trial, interpolate 10, chunks of 16,
adversaries max/min/bangbang, seeds 1, 2, ...), timed whole (sampling, compile, simulation). Also the jitted ``filt.step`` (median over ``--calls`` states of the robust SBI)
and the largest difference between the two filters' outputs on those states (the same filter, up to rounding).
"""

from __future__ import annotations

import argparse
import itertools
import time

import safefilter  # noqa: F401  (float64, XLA CPU options)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from safefilter.apps.segway import campaign as sc  # noqa: E402
from safefilter.rollouts import DisturbanceVertices  # noqa: E402
from safefilter.verify import campaign as vc  # noqa: E402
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
    ap.add_argument("--block", type=int, default=96, help="trials per block (the campaign's --block)")
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--calls", type=int, default=300)
    args = ap.parse_args()
    measure(*build_setups(args.mismatch), args)


def build_setups(m: float, have: dict | None = None) -> tuple:
    """The two Segway robust campaign setups {"matrix": ..., "term": ...} and their build times [s] (``have``:
    setups already built, reused)."""
    lo, hi = np.full(len(sc.MISMATCH), 1 - m), np.full(len(sc.MISMATCH), 1 + m)
    declared = sc.robust_parts

    def matrix_parts(seg, plant, mismatch=0.0, disturbance=0.0):  # the same bound, the earlier vertex fields
        bound, _ = declared(seg, plant, mismatch=mismatch, disturbance=disturbance)
        return bound, matrix_vertices(plant, seg.system, seg.backup, lo, hi)

    setups, build = {}, {}
    for name, parts in (("matrix", matrix_parts), ("term", declared)):
        if name in (have or {}):
            setups[name], build[name] = have[name], float("nan")
            continue
        sc.robust_parts = parts  # setup() looks it up at call time
        t0 = time.perf_counter()
        setups[name] = sc.setup(robust={"mismatch": m}, interpolate=10)
        build[name] = time.perf_counter() - t0
    sc.robust_parts = declared
    return setups, build


def measure(setups: dict, build: dict, args) -> None:
    """Time both setups back to back (jitted step, then the campaign blocks) and print the table."""
    m = args.mismatch
    new = setups["term"]
    print(f"built: {build}", flush=True)
    X = new.sample(np.random.default_rng(0), args.calls)
    U = np.random.default_rng(1).uniform(-20, 20, (args.calls, 1))
    outs, step_us, walls = {}, {}, {}
    kw = dict(duration=2.0, adversaries=("max", "min", "bangbang"), mismatch=m, chunk=16, progress=False, worst=False)
    for name, s in setups.items():  # back to back, same process
        step = jax.jit(s.filt.step)
        outs[name] = np.array([np.asarray(step(jnp.asarray(x), jnp.asarray(u))[0]) for x, u in zip(X, U)])
        step_us[name] = median_us(lambda x, u: step(jnp.asarray(x), jnp.asarray(u))[0], X, U)
        walls[name] = []
        vc._SIMS.clear()  # "now" compiles in its first block too
        for b in range(args.blocks):
            if name == "matrix":
                vc._SIMS.clear()  # the earlier run_campaign: a new compiled simulation for every call (block)
            t0 = time.perf_counter()
            res = run_campaign(s, trials=args.block, seed=1 + b, **kw)
            walls[name].append(time.perf_counter() - t0)
            print(f"{name}: block {b}: {args.block} trials in {walls[name][-1]:.1f} s, {res.violations} violations",
                  flush=True)
    print("\n| vertex fields, simulation | build [s] | jitted step [us] | first block [s] | later blocks [s] "
          "| per trial over all blocks [ms] |")
    print("|---|---|---|---|---|---|")
    label = {"matrix": "E(x) e_j, compiled per block (before)", "term": "VertexTerm, compiled once (now)"}
    per = {k: 1e3 * sum(w) / (args.block * len(w)) for k, w in walls.items()}
    for name in setups:
        w = walls[name]
        later = f"{np.median(w[1:]):.1f}" if len(w) > 1 else "-"
        print(f"| {label[name]} | {build[name]:.0f} | {step_us[name]:.0f} | {w[0]:.1f} | {later} | {per[name]:.0f} |")
    print(f"\nratio before / now: step {step_us['matrix'] / step_us['term']:.2f}, per trial {per['matrix'] / per['term']:.2f}"
          f" ({args.blocks} blocks of {args.block}); largest |u_before - u_now| on {args.calls} states: "
          f"{np.max(np.abs(outs['matrix'] - outs['term'])):.3g}")
    print(f"jax {jax.__version__}, numpy {np.__version__}")


if __name__ == "__main__":
    main()
