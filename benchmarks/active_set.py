"""Latency and batched throughput of the in-JAX active-set QP against qpax (in JAX) and DAQP (host).

    taskset -c 0 .venv/bin/python benchmarks/active_set.py > active_set.md

Problems: the filter QP class (H diagonal, spread 1..100; box; random rows
feasible at a known interior point; the target far outside, so the
box-clipped start violates rows and several constraints end up active). Each
solver gets the same 16 problems per shape, cycled. Single: median over
--calls calls of a jitted ``backend.solve`` (u, status, iterations returned
and waited for) after a warm-up; DAQP through its backend (host arrays in,
as the filters call it). Batched: ``jax.vmap`` over 1024 problems, median of
--batches runs, per problem. Every answer is checked against DAQP first.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import safefilter  # noqa: F401  (first: applies the XLA CPU option before JAX initialises)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from safefilter.qp import QPStatus, get_backend  # noqa: E402

jax.config.update("jax_enable_x64", True)
SHAPES = [(2, 20), (2, 60), (6, 20), (6, 60), (13, 20), (13, 60)]


def problems(rng, d: int, p: int, n: int):
    """n feasible filter-like QPs (H, c, A, l, lb, ub) as stacked float64 arrays."""
    h = 10.0 ** rng.uniform(0.0, 2.0, (n, d))
    lb, ub = -1.0 - rng.random((n, d)), 1.0 + rng.random((n, d))
    u0 = lb + (ub - lb) * (0.2 + 0.6 * rng.random((n, d)))
    A = rng.normal(size=(n, p, d))
    l = np.einsum("npd,nd->np", A, u0) - rng.exponential(0.3, (n, p))
    c = -h * (u0 + 5.0 * rng.normal(size=(n, d)))
    H = np.einsum("nd,de->nde", h, np.eye(d))
    return H, c, A, l, lb, ub


def median_us(fn, calls: int) -> float:
    ts = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn(i)
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts)) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--batches", type=int, default=10)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    daqp = get_backend("daqp", 2)
    jaxed = {name: get_backend(name, 2) for name in ("active_set", "qpax")}
    rows = []
    for d, p in SHAPES:
        host = problems(rng, d, p, 16)
        dev = [tuple(jnp.asarray(x[i]) for x in host) for i in range(16)]
        ref = [daqp.solve(*(x[i] for x in host)) for i in range(16)]
        row = {"d": d, "p": p}
        for name, be in jaxed.items():
            f = jax.jit(be.solve)
            sols = [f(*a) for a in dev]
            ok = sum(int(s.status) == QPStatus.SOLVED and np.max(np.abs(np.asarray(s.u) - r.u)) <= 1e-6
                     for s, r in zip(sols, ref))
            row[f"{name} ok"] = f"{ok}/16"
            row[f"{name} iters"] = np.mean([int(s.iterations) for s in sols])
            for i in range(100):
                jax.block_until_ready(f(*dev[i % 16]))
            row[f"{name} us"] = median_us(lambda i: jax.block_until_ready(f(*dev[i % 16])), args.calls)
        row["daqp us"] = median_us(lambda i: daqp.solve(*(x[i % 16] for x in host)), args.calls)
        big = tuple(jnp.asarray(x) for x in problems(rng, d, p, args.batch))
        for name, be in jaxed.items():
            g = jax.jit(jax.vmap(be.solve))
            jax.block_until_ready(g(*big))
            row[f"{name} batch us/problem"] = median_us(lambda i: jax.block_until_ready(g(*big)),
                                                        args.batches) / args.batch
        rows.append(row)
        print(row, file=sys.stderr)
    print("## In-JAX active-set QP vs qpax and DAQP\n")
    print(f"`{' '.join(['taskset -c 0' if len(os.sched_getaffinity(0)) == 1 else '', 'python'] + sys.argv).strip()}`"
          f" | JAX {jax.__version__} | {os.cpu_count()} CPUs (nproc), affinity {len(os.sched_getaffinity(0))}"
          f" | {platform.machine()} | median over {args.calls} single calls; batch {args.batch}, "
          f"median of {args.batches}\n")
    print("| d | rows | active_set us | qpax us | DAQP us (host) | active_set iters | active_set batch us/problem "
          "| qpax batch us/problem | answers within 1e-6 of DAQP (active_set, qpax) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['d']} | {r['p']} | {r['active_set us']:.1f} | {r['qpax us']:.1f} | {r['daqp us']:.1f} "
              f"| {r['active_set iters']:.1f} | {r['active_set batch us/problem']:.2f} "
              f"| {r['qpax batch us/problem']:.2f} | {r['active_set ok']}, {r['qpax ok']} |")


if __name__ == "__main__":
    main()
