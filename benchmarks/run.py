"""Benchmark suite: single-state filter latency vs a NumPy/SciPy baseline, QP
backends, XLA tuning on/off, and the batched SBI. Writes BENCHMARKS.md.

    taskset -c 0 .venv/bin/python benchmarks/run.py --out BENCHMARKS.md    (= make bench)

Speed is reported as medians and p99 over many calls after warm-up, and as
ratios against baselines measured in the same run (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import safefilter as sf  # first: applies the XLA CPU option before JAX initialises

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from baseline_numpy import BaselineImplicitFilter  # noqa: E402

from safefilter.apps import pendulum  # noqa: E402


def timeit(fn, n: int, warmup: int = 50):
    for _ in range(warmup):
        fn()
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts)), float(np.percentile(ts, 99))


def states(n, seed=0):
    """Random states in the safety box and commands (each call gets a different one)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-3.0, 3.0, (n, 2)), rng.uniform(-1.5, 1.5, (n, 1))


def bench_filter(filt, n):
    X, U = states(n)
    it = iter(range(10**9))

    def call():
        i = next(it) % n
        u, _ = filt(X[i], U[i])
        return u

    t0 = time.perf_counter()
    filt(X[0], U[0])
    first = time.perf_counter() - t0  # includes compilation (fresh filter)
    med, p99 = timeit(call, n)
    return {"median_us": med * 1e6, "p99_us": p99 * 1e6, "kHz": 1e-3 / med, "first_call_s": first}


def bench_baseline(p, T, dt, eps, n):
    b = BaselineImplicitFilter(p.backup_set.P, p.backup_set.level, T, dt, eps=eps, K=p.K)
    X, U = states(n)
    it = iter(range(10**9))

    def call():
        i = next(it) % n
        return b(X[i], U[i][0])

    med, p99 = timeit(call, n, warmup=3)
    return {"median_us": med * 1e6, "p99_us": p99 * 1e6, "kHz": 1e-3 / med}, b


def agreement(filt, base, n=200):
    """Max |u_jax - u_baseline| over random states where both report OK."""
    X, U = states(n, seed=5)
    diffs, both = [], 0
    for x, ud in zip(X, U):
        u1, info = filt(x, ud)
        u2, st = base(x, ud[0])
        if info.status == 0 and st == "ok":
            both += 1
            diffs.append(abs(u1[0] - float(np.ravel(u2)[0])))
    return (max(diffs) if diffs else float("nan")), both


def bench_sbi(p, T, dt, num=200, reps=5):
    _, _, G = sf.grid_2d(p.safety.lower, p.safety.upper, num)
    G = jnp.asarray(G.reshape(-1, 2))
    t0 = time.perf_counter()
    sbi = sf.SafeBackwardImage(p.system, p.safety, p.backup, p.backup_set, T, dt)
    value = np.asarray(sbi(G).value)
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        sbi(G).value.block_until_ready()
        ts.append(time.perf_counter() - t0)
    med = float(np.median(ts))
    # baseline: a Python loop over states with the same compiled single-state function (1000 states)
    f_cl = p.system.closed_loop(p.backup)
    steps = int(round(T / dt))
    one = jax.jit(lambda x: jnp.min(jax.vmap(p.safety.h)(sf.flow.integrate(f_cl, x, dt, steps))))
    one(G[0]).block_until_ready()
    k = 1000
    t0 = time.perf_counter()
    for i in range(k):
        one(G[i]).block_until_ready()
    loop_per_state = (time.perf_counter() - t0) / k
    return {"grid": f"{num}x{num}", "T": T, "dt": dt, "median_s": med, "states_per_s": G.shape[0] / med,
            "first_call_s": first, "python_loop_states_per_s": 1.0 / loop_per_state,
            "batch_over_loop": (G.shape[0] / med) * loop_per_state, "value": value}


def profile(filt, x, ud, n=3000):
    """Where a call's time goes: the rollout with sensitivities alone, the whole compiled step, Python."""
    from safefilter.flow import rollout

    s = filt.system
    xj = jnp.asarray(x)
    D = s.g(xj)  # the filter propagates the m directions Q g(x0)
    c = filt.interpolate
    roll = jax.jit(lambda x0: rollout(filt.problem.bind().f_cl, x0, D, c * filt.dt, filt.steps // c, filt.integrator).Vs[-1])
    xu = np.concatenate([x, ud])

    def loop(fn):
        fn()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t0) / n * 1e6

    r = loop(lambda: np.asarray(roll(xj)))
    c = loop(lambda: np.asarray(filt._compiled(xu)))
    f = loop(lambda: filt(x, ud))
    return {"rollout_with_sensitivity_us": r, "compiled_step_us": c, "full_call_us": f}


def bench_segway(calls, interpolate=1):
    from safefilter.apps import segway

    seg = segway.make()
    filt = seg.filter(1.0, 0.01, interpolate=interpolate)
    rng = np.random.default_rng(0)
    X = np.asarray(seg.x_eq) + rng.uniform([-0.8, -0.5, -0.3, -0.5], [0.8, 0.5, 0.3, 0.5], (calls, 4))
    U = rng.uniform(-20, 20, (calls, 1))
    it = iter(range(10**9))

    def call():
        i = next(it) % calls
        return filt(X[i], U[i])

    t0 = time.perf_counter()
    filt(X[0], U[0])
    first = time.perf_counter() - t0
    med, p99 = timeit(call, calls)
    out = {"median_us": med * 1e6, "p99_us": p99 * 1e6, "kHz": 1e-3 / med, "first_call_s": first,
           "rows": filt.num_constraint_rows, "profile": profile(filt, X[0], U[0])}
    if interpolate > 1:
        return out
    daqp = seg.filter(1.0, 0.01, qp="daqp")
    it2 = iter(range(10**9))
    med2, p992 = timeit(lambda: daqp(X[next(it2) % calls], U[0]), max(500, calls // 5))
    out["qp_daqp"] = {"median_us": med2 * 1e6, "p99_us": p992 * 1e6}
    return out


def accuracy(app, horizon=1.0, dt=0.01, samples=200):
    """Max over sampled states and constraint times of |x - x_ref| (x_ref: RK4 at dt / 20)."""
    from safefilter.analysis import sample_set
    from safefilter.flow import integrate, rollout_observe

    f = app.system.closed_loop(app.backup)
    X = jnp.asarray(sample_set(app.safety, samples, domain=getattr(app, "domain", None), seed=1))
    N = int(round(horizon / dt))
    ref = jax.vmap(lambda x: integrate(f, x, dt / 20, 20 * N, "rk4"))(X)[:, ::20]
    D = jnp.zeros((app.system.n, 1))
    out = {"euler_0.01": float(jnp.max(jnp.abs(jax.vmap(lambda x: integrate(f, x, dt, N, "euler"))(X) - ref)))}
    for c in (1, 5, 10):
        xs = jax.vmap(lambda x: rollout_observe(f, x, D, dt, N, lambda x, V, dx: x, interpolate=c)[0])(X)
        out[f"rk4_{c * dt:g}"] = float(jnp.max(jnp.abs(xs - ref)))
    return out


def margin_additions(app, horizon=1.0, dt=0.01):
    """eps of the Theorem 1 margins and what integration_margin adds to it, per configuration."""
    base = app.filter(horizon, dt).epsilon
    out = {"eps (Theorem 1)": base}
    for name, kw in (("euler 0.01", {"integrator": "euler"}), ("rk4 0.05", {"interpolate": 5}),
                     ("rk4 0.1", {"interpolate": 10})):
        out[name] = app.filter(horizon, dt, **kw).margins.integration
    return {k: float(np.max(v)) for k, v in out.items()}


def untuned_subprocess(T, dt, n, opt_out="SAFEFILTER_XLA_TUNING", interpolate=1):
    """The same filter in a process with one of the start-up settings off (XLA loop option, sync dispatch)."""
    code = (
        "import sys, json; sys.path.insert(0, 'benchmarks'); import run; "
        f"from safefilter.apps import pendulum; p = pendulum.make(); "
        f"print(json.dumps(run.bench_filter(p.filter({T}, {dt}, interpolate={interpolate}), {n})))"
    )
    env = dict(os.environ, **{opt_out: "0"})
    if opt_out == "SAFEFILTER_XLA_TUNING":
        env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], env=env, capture_output=True, text=True,
                         cwd=Path(__file__).parent.parent, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def versions():
    import scipy
    import daqp  # noqa: F401
    from importlib.metadata import version

    v = {"python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__,
         "scipy": scipy.__version__, "daqp": version("daqp"), "quadprog": version("quadprog")}
    try:
        v["qpax"] = version("qpax")
    except Exception:
        pass
    return v


def machine():
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    aff = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return f"{cpu}, {os.cpu_count()} cores, process pinned to cores {aff}, {platform.system()} {platform.machine()}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write a Markdown report here (e.g. BENCHMARKS.md)")
    ap.add_argument("--calls", type=int, default=5000, help="timed calls per filter configuration")
    ap.add_argument("--baseline-calls", type=int, default=200)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    res = {"machine": machine(), "versions": versions(), "xla_tuning": sf.xla_tuning_status(),
           "filter_dispatch": sf.filter_dispatch(), "cases": {},
           "cases_interp": {}}
    p = pendulum.make((3.0, 3.0))
    dt = 0.01
    for T in (1.0, 5.0):
        print(f"pendulum T = {T}: filter ...", flush=True)
        filt = p.filter(T, dt)
        r = bench_filter(filt, args.calls)
        print(f"  {r['median_us']:.1f} us median", flush=True)
        print("  NumPy/SciPy baseline ...", flush=True)
        # the library's Box rows are [theta+pi, theta_dot+pi, pi-theta, pi-theta_dot]; the baseline's
        # are [theta+pi, pi-theta, theta_dot+pi, pi-theta_dot]: same tightening per row
        b, base = bench_baseline(p, T, dt, filt.epsilon[[0, 2, 1, 3]], args.baseline_calls)
        diff, both = agreement(filt, base)
        r |= {"baseline": b, "speedup_vs_baseline": b["median_us"] / r["median_us"],
              "max_abs_diff_vs_baseline": diff, "agreement_states": both, "rows": filt.num_constraint_rows}
        for qp in ("daqp", "qpax"):
            print(f"  backend {qp} ...", flush=True)
            r[f"qp_{qp}"] = bench_filter(p.filter(T, dt, qp=qp), max(500, args.calls // 5))
        print("  without the XLA loop option (subprocess) ...", flush=True)
        r["untuned"] = untuned_subprocess(T, dt, max(500, args.calls // 5))
        r["profile"] = profile(filt, np.array([0.5, 0.2]), np.array([1.0]))
        res["cases"][f"pendulum_T{T:g}"] = r
        print("  RK4 steps of 0.1 s, Hermite-interpolated at every 0.01 s (interpolate=10) ...", flush=True)
        fast = p.filter(T, dt, interpolate=10)
        rf = bench_filter(fast, args.calls)
        diff, both = agreement(fast, base)
        rf |= {"speedup_vs_baseline": b["median_us"] / rf["median_us"], "max_abs_diff_vs_baseline": diff,
               "agreement_states": both, "profile": profile(fast, np.array([0.5, 0.2]), np.array([1.0])),
               "async": untuned_subprocess(T, dt, max(500, args.calls // 5), "SAFEFILTER_SYNC_DISPATCH", 10)}
        res["cases_interp"][f"pendulum_T{T:g}"] = rf
    print("Segway T = 1 ...", flush=True)
    res["segway"] = bench_segway(args.calls)
    res["segway_interp"] = {c: bench_segway(args.calls, c) for c in (5, 10)}
    from safefilter.apps import segway
    res["accuracy"] = {"pendulum": accuracy(p), "segway": accuracy(segway.make())}
    res["margins"] = {"pendulum": margin_additions(p), "segway": margin_additions(segway.make())}
    print("SBI 200x200, T = 5 ...", flush=True)
    res["sbi"] = bench_sbi(p, 5.0, dt)
    res["sbi_coarse"] = bench_sbi(p, 5.0, 0.02)
    v1, v2 = res["sbi"].pop("value"), res["sbi_coarse"].pop("value")
    res["sbi_coarse"]["disagree"] = float(np.mean((v1 >= 0) != (v2 >= 0)))
    res["sbi_coarse"]["max_value_diff"] = float(np.max(np.abs(v1 - v2)))
    res["peak_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    md = report(res)
    print(md)
    if args.out:
        Path(args.out).write_text(md)


def _latency(r) -> str:
    return f"{r['median_us']:.1f} | {r['p99_us']:.1f} | {r['kHz']:.1f}"


def _agreement(r) -> str:
    return f"{r['speedup_vs_baseline']:.0f}x | {r['max_abs_diff_vs_baseline']:.1e} ({r['agreement_states']} states)"


def _app_table(by_app, label) -> list[str]:
    """Markdown rows of {app: {column: value}} with values in scientific notation."""
    cols = next(iter(by_app.values()))
    out = ["| app | " + " | ".join(label(k) for k in cols) + " |", "|---|" + "---|" * len(cols)]
    return out + [f"| {app} | " + " | ".join(f"{v:.1e}" for v in r.values()) + " |" for app, r in by_app.items()]


def report(res) -> str:
    L = ["# Benchmarks", "",
         "Command: `make bench` = `taskset -c 0 .venv/bin/python benchmarks/run.py --out BENCHMARKS.md`",
         "(one core of the machine; each filter call gets a different random state in the safety box",
         "and a random command; medians and p99 over the timed calls after 50 warm-up calls).", "",
         "Absolute times on this shared machine move by up to ~30 % between processes and over minutes",
         "(the same pendulum T = 1 call measured 40-43 us in some processes and 50-55 us in others, same",
         "code, same hour); ratios against baselines measured in the same run are the stable figures.", "",
         f"Machine: {res['machine']}  ", f"Versions: {res['versions']}  ",
         f"XLA CPU loop option: {res['xla_tuning']}  ", f"Filter call dispatch: {res['filter_dispatch']}  ", f"Peak RSS of the run: {res['peak_rss_MiB']:.0f} MiB", "",
         "## Pendulum implicit filter, single state (RK4, dt = 0.01, all rollout points kept)", "",
         "| case | rows | median us | p99 us | kHz | first call (compile) s | NumPy/SciPy baseline median us | speed-up | max abs diff vs baseline |",
         "|---|---|---|---|---|---|---|---|---|"]
    for name, r in res["cases"].items():
        L.append(f"| {name} | {r['rows']} | {_latency(r)} | {r['first_call_s']:.2f} | "
                 f"{r['baseline']['median_us']:.0f} | {_agreement(r)} |")
    L += ["", "Same filter with RK4 steps of 0.1 s and the constraint times in between (every 0.01 s, the same",
          "rows; eps plus the sampled integration error) from the steps' cubic Hermite interpolants (`interpolate=10`);",
          "last column: the same with the filter on JAX's default, asynchronous, CPU client",
          "(`SAFEFILTER_SYNC_DISPATCH=0`):", "",
          "| case | median us | p99 us | kHz | first call s | speed-up vs baseline | max abs diff vs baseline | async dispatch median us |",
          "|---|---|---|---|---|---|---|---|"]
    for name, r in res["cases_interp"].items():
        L.append(f"| {name} | {_latency(r)} | {r['first_call_s']:.2f} | {_agreement(r)} | "
                 f"{r['async']['median_us']:.1f} |")
    L += ["", "Baseline: `benchmarks/baseline_numpy.py`, solve_ivp (RK45, rtol 1e-8) for rollout + full sensitivity,",
          "quadprog for the QP, same constraints (21a)/(21b) and the same epsilon. The diff column compares the",
          "two filters' outputs on 200 random states where both report success (RK4 vs RK45 rollouts).", "",
          "## QP backends and XLA option (same filter, same run)", "",
          "| case | interval (default, in-jit) median us | daqp (host) median us | qpax (in-JAX IPM) median us | no XLA loop option median us | XLA option speed-up |",
          "|---|---|---|---|---|---|"]
    for name, r in res["cases"].items():
        L.append(f"| {name} | {r['median_us']:.1f} | {r['qp_daqp']['median_us']:.1f} | {r['qp_qpax']['median_us']:.1f} | "
                 f"{r['untuned']['median_us']:.1f} | {r['untuned']['median_us'] / r['median_us']:.1f}x |")
    g = res["segway"]
    L += ["", "## Segway implicit filter, single state (T = 1 s, RK4, dt = 0.01, all points kept)", "",
          "| rows | median us | p99 us | kHz | first call s | daqp backend median us |", "|---|---|---|---|---|---|",
          f"| {g['rows']} | {_latency(g)} | {g['first_call_s']:.2f} | {g['qp_daqp']['median_us']:.1f} |", "",
          "With RK4 steps of c x 0.01 s, Hermite-interpolated at every 0.01 s (same rows):", "",
          "| interpolate c | RK4 step s | median us | p99 us | kHz | first call s |", "|---|---|---|---|---|---|"]
    for c, r in res["segway_interp"].items():
        L.append(f"| {c} | {0.01 * c:g} | {_latency(r)} | {r['first_call_s']:.2f} |")
    a = res["accuracy"]
    L += ["", "## Rollout accuracy (T = 1 s, constraint times every 0.01 s)", "",
          "Max over 200 sampled initial states of the safety set and over the constraint times of |x - x_ref|",
          "(x_ref: RK4 at 0.0005 s), for the authors' integrator (Euler, 0.01 s) and the library's RK4 with",
          "dense output:", "",
          *_app_table(a, lambda k: k.replace("_", " ") + " s")]
    mg = res["margins"]
    L += ["", "What the filter adds to the Theorem 1 margin eps for these rollouts (max over rows of",
          "`filt.margins.integration`, the sampled integration error of h_i, see docs/theory.md):", "",
          *_app_table(mg, str)]
    L += ["", "## Where the time goes (median us per call, same run)", "",
          "| case | rollout + sensitivities alone (jit) | whole compiled step | full call incl. Python checks |",
          "|---|---|---|---|"]
    rows = (list(res["cases"].items()) + [("segway_T1", g)]
            + [(f"{k} interpolate=10", r) for k, r in res["cases_interp"].items()]
            + [(f"segway_T1 interpolate={c}", r) for c, r in res["segway_interp"].items()])
    for name, r in rows:
        pr = r["profile"]
        L.append(f"| {name} | {pr['rollout_with_sensitivity_us']:.1f} | {pr['compiled_step_us']:.1f} | "
                 f"{pr['full_call_us']:.1f} |")
    s = res["sbi"]
    L += ["", "## Batched safe backward image", "",
          f"`SafeBackwardImage` (compiled once) on a {s['grid']} pendulum grid, T = {s['T']:g}, RK4 step {s['dt']:g} "
          f"({int(round(s['T'] / s['dt']))} steps): median {s['median_s']:.3f} s = {s['states_per_s']:.3g} states/s "
          f"(first call incl. compile {s['first_call_s']:.2f} s). A Python loop over states calling the same compiled "
          f"single-state rollout: {s['python_loop_states_per_s']:.3g} states/s, so the batch path is "
          f"{s['batch_over_loop']:.0f}x faster."]
    c = res["sbi_coarse"]
    L += ["", f"With RK4 step {c['dt']:g} ({int(round(c['T'] / c['dt']))} steps): median {c['median_s']:.3f} s = "
          f"{c['states_per_s']:.3g} states/s; it classifies {100 * (1 - c['disagree']):.2f}% of the grid points as the "
          f"0.01 step does (max |value difference| {c['max_value_diff']:.1e}).", ""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
