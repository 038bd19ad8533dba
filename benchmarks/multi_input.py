"""Multi-input implicit filters (issue #12): host DAQP on all rows vs the in-JAX QPs.

    taskset -c 0 .venv/bin/python benchmarks/multi_input.py [--calls 1000] [--qp daqp active_set enumerate]
        [--systems di pm3 chain] [--batch-trials 256] [--interpolate 1 10]

Systems (T, dt as issue #12 states them):

* pendulum, m = 1 (the one-input fold), T = 1 s, dt = 0.01: the baseline of the same run;
* 2-input double integrator (4 states), a box and three round obstacles, T = 1 s, dt = 0.01;
* 3-input double integrator (6 states), a box and two spheres, T = 1 s, dt = 0.01;
* 13-state, 6-input chain of double integrators with time as a state, box on q and q_dot,
  T = 1.5 s, dt = 0.01 (the manipulator's shape without its dynamics; no enumeration for 6 inputs).

For each: the median single-call latency at random states (after warm-up), the
fallback rate and mean intervention |u - u_des| over the same calls (a faster
path that falls back more is a trade-off), the first-call compile time, the
working-set size and QP rounds; for the 2- and 3-input systems also closed-loop
steps per second of ``simulate_batch`` (--batch-trials trials x 50 steps, mapped or
vmapped as sim.batch_mode says). Prints markdown.
"""

from __future__ import annotations

import argparse
import platform
import time

import safefilter as sf  # first: applies the XLA CPU option before JAX initialises

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from safefilter.apps import pendulum  # noqa: E402
from safefilter.verify.examples import OBSTACLES, SPHERES, double_integrator  # noqa: E402,F401


def di_filter(qp: str, **kw) -> sf.ImplicitFilter:
    s = double_integrator(2)
    lo, hi = np.array([-2.0, -2.0, -1.0, -1.0]), np.array([2.0, 2.0, 1.0, 1.0])

    def h(x):
        obs = [jnp.sum((x[:2] - jnp.array(c)) ** 2) - 0.09 for c in OBSTACLES]
        return jnp.concatenate([x - lo, hi - x, jnp.stack(obs)])

    backup = sf.saturate(lambda x: -3.0 * x[2:], s)
    bset = sf.FunctionSet(lambda x: jnp.array([0.02 - x[2] ** 2 - x[3] ** 2]), 4, bounds=(lo, hi))
    # the rest set meets the obstacles, so it is not a subset of the safety set: the check is skipped (speed only)
    return sf.ImplicitFilter(s, sf.FunctionSet(h, 4, bounds=(lo, hi)), backup, bset, 1.0, 0.01, qp=qp,
                             check_backup_set=False, **kw)


def pm3_filter(qp: str, **kw) -> sf.ImplicitFilter:
    """3-input double integrator (6 states) in the box |p_i| <= 1.5, |v_i| <= 1 with two spheres (r = 0.3)."""
    s = double_integrator(3)
    lo, hi = np.r_[-1.5 * np.ones(3), -np.ones(3)], np.r_[1.5 * np.ones(3), np.ones(3)]

    def h(x):
        obs = [jnp.sum((x[:3] - jnp.array(c)) ** 2) - 0.09 for c in SPHERES]
        return jnp.concatenate([x - lo, hi - x, jnp.stack(obs)])

    backup = sf.saturate(lambda x: -3.0 * x[3:], s)
    bset = sf.FunctionSet(lambda x: jnp.array([0.02 - jnp.sum(x[3:] ** 2)]), 6, bounds=(lo, hi))
    return sf.ImplicitFilter(s, sf.FunctionSet(h, 6, bounds=(lo, hi)), backup, bset, 1.0, 0.01, qp=qp,
                             check_backup_set=False, **kw)


def chain_filter(qp: str, **kw) -> sf.ImplicitFilter:
    k = 6
    s = double_integrator(k, with_time=True)
    box = sf.Box(-np.ones(2 * k), np.ones(2 * k)).on(range(2 * k), 2 * k + 1)
    backup = sf.saturate(lambda x: -3.0 * x[k:2 * k], s)
    bset = sf.Ellipsoid(np.diag(np.r_[np.full(k, 1e-3), np.ones(k)]), 0.01).on(range(2 * k), 2 * k + 1)
    dom = (np.r_[-np.ones(2 * k), 0.0], np.r_[np.ones(2 * k), 10.0])
    return sf.ImplicitFilter(s, box, backup, bset, 1.5, 0.01, qp=qp, domain=dom, check_backup_set=False, **kw)


def measure(filt, X, U, calls: int) -> dict:
    t0 = time.perf_counter()
    filt(X[0], U[0])
    compile_s = time.perf_counter() - t0
    for i in range(50):
        filt(X[i % len(X)], U[i % len(U)])
    ts, fell, dev, ws, rounds = (np.empty(calls) for _ in range(5))
    for i in range(calls):
        x, ud = X[i % len(X)], U[i % len(U)]
        t0 = time.perf_counter()
        u, info = filt(x, ud)
        ts[i] = time.perf_counter() - t0
        fell[i] = bool(info.fell_back)
        dev[i] = np.abs(u - ud).sum()
        extra = info.extra
        ws[i] = getattr(extra, "working_set", np.nan)
        rounds[i] = getattr(extra, "rounds", np.nan)
    med = float(np.median(ts)) * 1e6
    return {"us": med, "kHz": 1e3 / med, "fallback %": 100 * fell.mean(), "|u - u_des|": dev.mean(),
            "compile s": compile_s, "ws": np.nanmax(ws) if np.isfinite(ws).any() else None,
            "rounds": np.nanmean(rounds) if np.isfinite(rounds).any() else None}


def batch_rate(filt, X, steps: int = 50, trials: int = 1024) -> float:
    """Closed-loop steps per second of simulate_batch (vmap over trials, scan over steps), after a warm-up."""
    rng = np.random.default_rng(1)
    x0 = X[:trials]
    u_des = rng.uniform(-1, 1, (trials, steps, filt.system.m))
    sf.simulate_batch(filt.system, filt, x0, u_des, 0.01)
    t0 = time.perf_counter()
    sf.simulate_batch(filt.system, filt, x0, u_des, 0.01)
    return trials * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--qp", nargs="+", default=["daqp", "qpax", "active_set"])
    ap.add_argument("--no-batch", action="store_true")
    ap.add_argument("--batch-trials", type=int, default=256)
    ap.add_argument("--systems", nargs="+", default=["di", "pm3", "chain"], help="di, pm3, chain")
    ap.add_argument("--interpolate", nargs="+", type=int, default=[1],
                    help="dense-output factors c of the multi-input filters (one row each; 1: plain RK4 steps)")
    a = ap.parse_args()
    qps = [q for q in a.qp if q in sf.qp.BACKENDS]
    rng = np.random.default_rng(0)
    rows = []
    p = pendulum.make()
    X1, U1 = rng.uniform(-3, 3, (2000, 2)), rng.uniform(-1.5, 1.5, (2000, 1))
    rows.append(("pendulum m = 1", "interval (fold)", measure(p.filter(1.0, 0.01), X1, U1, a.calls)))
    X2 = np.c_[rng.uniform(-1.8, 1.8, (2000, 2)), rng.uniform(-0.8, 0.8, (2000, 2))]
    U2 = rng.uniform(-1, 1, (2000, 2))
    X6 = np.c_[rng.uniform(-0.8, 0.8, (2000, 12)), rng.uniform(0, 5, 2000)]
    U6 = rng.uniform(-1, 1, (2000, 6))
    batch = {}
    X3 = np.c_[rng.uniform(-1.3, 1.3, (2000, 3)), rng.uniform(-0.8, 0.8, (2000, 3))]
    U3 = rng.uniform(-1, 1, (2000, 3))
    systems = {"di": ("2-input integrator", di_filter, X2, U2), "pm3": ("3-input integrator", pm3_filter, X3, U3),
               "chain": ("13-state chain", chain_filter, X6, U6)}
    for key in a.systems:
        name, make, X, U = systems[key]
        for qp in qps:
            if key == "chain" and qp == "enumerate":
                continue  # 6 inputs: enumeration would be the active-set solve
            for c in a.interpolate:
                f = make(qp, interpolate=c)
                label = name + (f" ({f.num_constraint_rows} rows)" if key == "chain" else "") + (
                    f", interpolate {c}" if c > 1 else "")
                rows.append((label, qp + ("" if f.working_set is None else f" (working set {f.working_set})"),
                             measure(f, X, U, a.calls)))
                if key in ("di", "pm3") and f.step is not None and not a.no_batch and c == a.interpolate[0]:
                    batch[(name, qp)] = (batch_rate(f, X, trials=a.batch_trials), sf.sim.batch_mode(f))
    print(f"Multi-input implicit filters, one core; {platform.machine()}, JAX {jax.__version__}; median of "
          f"{a.calls} calls; command: `taskset -c 0 .venv/bin/python benchmarks/multi_input.py`\n")
    print("| system | QP | median us | kHz | fallback % | mean abs(u - u_des) | max working set | mean QP rounds "
          "| first call s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for system, qp, r in rows:
        ws = "-" if r["ws"] is None else f"{r['ws']:.0f}"
        rd = "-" if r["rounds"] is None else f"{r['rounds']:.2f}"
        print(f"| {system} | {qp} | {r['us']:.1f} | {r['kHz']:.2f} | {r['fallback %']:.1f} | {r['|u - u_des|']:.3f} "
              f"| {ws} | {rd} | {r['compile s']:.1f} |")
    again = measure(p.filter(1.0, 0.01), X1, U1, a.calls)["us"]  # the baseline again, at the end of the run
    first = rows[0][2]["us"]
    base = 0.5 * (first + again)
    print(f"\nRatio to the pendulum call of this run ({base:.1f} us: the mean of {first:.1f} us first and "
          f"{again:.1f} us last): "
          + "; ".join(f"{s} {q}: {r['us'] / base:.1f}x" for s, q, r in rows[1:]))
    if batch:
        print(f"\nBatched (simulate_batch over {a.batch_trials} closed loops x 50 steps; sim.batch_mode): "
              + "; ".join(f"{n} {q} ({mode}): {v:,.0f} steps/s" for (n, q), (v, mode) in batch.items()))


if __name__ == "__main__":
    main()
