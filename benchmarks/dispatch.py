"""Process-wide JAX settings, measured: XLA loop option x synchronous CPU dispatch.

    taskset -c 0 .venv/bin/python benchmarks/dispatch.py [--reps 5] [--calls 3000]

Each configuration runs in a fresh process (both settings are read when the
CPU backend starts), configurations alternate within every repetition, and
the table gives the median over repetitions of each process's median call
time, with ratios to the XLA-on/async row. Outputs are compared bitwise.
The host rows measure what synchronous dispatch costs a program embedding
the library: a jitted matmul dispatched before host-side work (a sleep
standing for I/O, or NumPy work), blocked on after it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# (XLA loop option, dispatch): "own" = the library default (filters on a private synchronous CPU client, the
# process left async), "async" = filters on JAX's default client, "sync" = the process switched to sync dispatch
CONFIGS = [(True, "own"), (True, "async"), (True, "sync"), (False, "own"), (False, "async")]


def _child_env(xla: bool, dispatch: str = "async") -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "SAFEFILTER_XLA_TUNING",
                                                           "SAFEFILTER_SYNC_DISPATCH")}
    if dispatch != "own":
        env["SAFEFILTER_SYNC_DISPATCH"] = "0"  # filters on JAX's default client
    if not xla:
        env["SAFEFILTER_XLA_TUNING"] = "0"
    return env


def _start(sync: bool):
    """Import safefilter with CPU dispatch as asked (before the backend starts)."""
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", not sync)
    import safefilter as sf

    return sf


def _cases():
    from safefilter.apps import pendulum, segway

    p, seg = pendulum.make(), segway.make()
    xs_p = np.array([[0.3, 0.1], [0.0, 0.0], [-0.5, 0.4], [1.2, -0.3], [2.5, 2.0]])
    xs_s = seg.x_eq + np.array([[0.1, 0.0, 0.02, 0.0], [0.0, 0.0, 0.0, 0.0], [-0.5, 0.3, -0.1, 0.2],
                                [0.8, 0.5, 0.3, 0.5]])
    return {
        "pendulum T=5 dt=0.01": (p.filter(5.0, 0.01), xs_p, np.array([1.0])),
        "pendulum T=5 interpolate=10": (p.filter(5.0, 0.01, interpolate=10), xs_p, np.array([1.0])),
        "segway T=1 dt=0.01": (seg.filter(1.0, 0.01), xs_s, np.array([5.0])),
    }


def _digest(filt, xs, u) -> str:
    h = hashlib.sha256()
    for x in xs:
        out, info = filt(x, u)
        h.update(np.asarray(out).tobytes())
        h.update(np.asarray([float(v) for v in info[:6]]).tobytes())
    return h.hexdigest()[:16]


def child_filters(sync: bool, calls: int) -> dict:
    """Median call time (us) and output digest of each case, in this process."""
    sf = _start(sync)
    res = {"xla": sf.xla_tuning_status(), "sync": sf.sync_dispatch(), "filters": sf.filter_dispatch()}
    for name, (filt, xs, u) in _cases().items():
        filt.compile()
        x = xs[0]
        for _ in range(200):
            filt(x, u)
        ts = np.empty(calls)
        for i in range(calls):
            t0 = time.perf_counter()
            filt(x, u)
            ts[i] = time.perf_counter() - t0
        res[name] = {"us": float(np.median(ts)) * 1e6, "digest": _digest(filt, xs, u)}
    return res


def child_host(sync: bool, work: str, n: int = 800, iters: int = 30) -> dict:
    """Per-iteration ms of: dispatch a matmul, do host work, block on the result (and each part alone)."""
    _start(sync)
    import jax

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n))
    mm = jax.jit(lambda a: a @ a @ a)
    mm(a).block_until_ready()
    b = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)

    def host_work():
        if work == "sleep":
            time.sleep(0.01)
        else:
            b @ b @ b

    def loop(fn) -> float:
        ts = []
        for _ in range(iters):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) * 1e3

    def both():
        y = mm(a)
        host_work()
        y.block_until_ready()

    return {"matmul_ms": loop(lambda: mm(a).block_until_ready()), "work_ms": loop(host_work),
            "both_ms": loop(both), "sync": not jax.config.values["jax_cpu_enable_async_dispatch"]}


def _run_child(args: list[str], xla: bool = True, cpus: str | None = None, dispatch: str = "async") -> dict:
    cmd = [sys.executable, "-W", "ignore", __file__, *args]
    if cpus:
        cmd = ["taskset", "-c", cpus, *cmd]
    out = subprocess.run(cmd, env=_child_env(xla, dispatch), capture_output=True, text=True, check=True,
                         cwd=Path(__file__).parent.parent)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--child", choices=["filters", "host"])
    ap.add_argument("--sync", type=int, default=0)
    ap.add_argument("--work", default="sleep")
    ap.add_argument("--host-cpus", default="0,1", help="cores for the NumPy-work host rows (overlap needs two)")
    a = ap.parse_args()
    if a.child == "filters":
        print(json.dumps(child_filters(bool(a.sync), a.calls)))
        return
    if a.child == "host":
        print(json.dumps(child_host(bool(a.sync), a.work)))
        return
    runs: dict = {c: [] for c in CONFIGS}
    for rep in range(a.reps):
        for xla, disp in CONFIGS:
            runs[(xla, disp)].append(_run_child(["--child", "filters", "--sync", str(int(disp == "sync")),
                                                 "--calls", str(a.calls)], xla, dispatch=disp))
        print(f"rep {rep + 1}/{a.reps} done", file=sys.stderr, flush=True)
    cases = [k for k in runs[CONFIGS[0]][0] if k not in ("xla", "sync", "filters")]
    digests = {c: {r[c]["digest"] for rs in runs.values() for r in rs} for c in cases}
    med = {cfg: {c: float(np.median([r[c]["us"] for r in rs])) for c in cases} for cfg, rs in runs.items()}
    print(f"Filter call, median over {a.reps} fresh processes of the per-process median of {a.calls} calls (us);"
          " ratio to XLA option on, filters on JAX's default client (async):\n")
    print("| XLA loop option | filter dispatch (as reported) | process dispatch | " + " | ".join(cases) + " |")
    print("|---|---|---|" + "---|" * len(cases))
    ref = med[(True, "async")]
    for cfg in CONFIGS:
        cells = [f"{med[cfg][c]:.1f} ({med[cfg][c] / ref[c]:.2f}x)" for c in cases]
        r0 = runs[cfg][0]
        print(f"| {'on' if cfg[0] else 'off'} | {r0['filters']} | {'sync' if r0['sync'] else 'async'} | "
              + " | ".join(cells) + " |")
    print("\nOutputs bitwise identical across all configurations: "
          + ", ".join(f"{c}: {'yes' if len(d) == 1 else 'NO'}" for c, d in digests.items()))
    hosts = (("sleep", "sleep 10 ms", "0"), ("numpy", "NumPy a @ a @ a", a.host_cpus))
    rows: dict = {(w, s): [] for w, _, _ in hosts for s in (False, True)}
    for _ in range(a.reps):
        for work, _, cpus in hosts:
            for sync in (False, True):
                rows[(work, sync)].append(_run_child(["--child", "host", "--sync", str(int(sync)), "--work", work],
                                                     cpus=cpus))
    print("\nHost program (no filter): 800x800 float32 a @ a @ a dispatched, then host work, then blocked on;"
          f" median over {a.reps} processes of the median of 30 iterations (ms):\n")
    print("| host work | cores | dispatch | matmul alone | work alone | dispatch + work + block | vs async |")
    print("|---|---|---|---|---|---|---|")
    for work, label, cpus in hosts:
        for sync in (False, True):
            m = {f: float(np.median([r[f] for r in rows[(work, sync)]])) for f in ("matmul_ms", "work_ms", "both_ms")}
            ref = float(np.median([r["both_ms"] for r in rows[(work, False)]]))
            print(f"| {label} | {cpus} | {'sync' if sync else 'async'} | {m['matmul_ms']:.2f} | {m['work_ms']:.2f} | "
                  f"{m['both_ms']:.2f} | {m['both_ms'] / ref:.2f}x |")

if __name__ == "__main__":
    main()
