"""Why batches of multi-input filters do not speed up on XLA CPU (issue #12's batched target), measured.

    taskset -c 1 .venv/bin/python benchmarks/batch_layout.py [--trials 256] [--rounds 5] [--profile]

Two measurements, all in one process, rounds interleaved, medians in us per state:

1. The 2-input integrator's filter step (benchmarks/multi_input.py, enumeration QP),
   ``lax.map`` over the states (what ``sim.batch_mode`` picks on the CPU) against
   ``vmap``, compiled with XLA's defaults and with its YNNPACK fusions off
   (``xla_cpu_experimental_ynn_fusion_type=""`` as a per-compilation option): the
   vmapped small matrix products of the batched step go to YNNPACK.
2. The same system's rollout alone (RK4 of x and its two input directions, 100
   steps, the three obstacle rows at each step stored): mapped, vmapped (the batch
   axis leading, as vmap puts it) and written with the batch axis *last* (every op
   elementwise over contiguous trials): the layout a batched filter core would need.

``--input-layout`` adds the vmapped step and rollout compiled with their inputs laid out trials-minor
(``jax.experimental.layout``: does XLA then carry that layout inside? No, measured).
``--profile`` also traces three calls of the vmapped step (XLA defaults, ``jax.profiler``) and prints
where their time goes, per op (the ``ynn_fusion*`` entries are YNNPACK library calls).
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import platform
import tempfile
import time
from collections import defaultdict

import safefilter  # noqa: F401  (first: applies the XLA CPU option before JAX initialises)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from multi_input import di_filter  # noqa: E402
from safefilter.verify.examples import OBSTACLES  # noqa: E402

YNN_OFF = {"xla_cpu_experimental_ynn_fusion_type": ""}


def closed_loop(x):
    """The benchmark system's closed loop (double integrator, u = tanh(-3 v)), elementwise in trailing axes."""
    return jnp.stack([x[2], x[3], jnp.tanh(-3.0 * x[2]), jnp.tanh(-3.0 * x[3])])


def rollout_rows(x0, steps: int = 100, dt: float = 0.01):
    """RK4 of (x, V = Q g) and the obstacle rows (h, grad h V) at each step; x0 (4, ...) with any trailing axes."""
    tail = x0.shape[1:]
    g = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]).reshape((4, 2) + (1,) * len(tail))
    c = jnp.asarray(OBSTACLES).reshape((len(OBSTACLES), 2) + (1,) * len(tail))

    def field(z):
        x, V = z
        fx, jvp = jax.linearize(closed_loop, x)
        return fx, jnp.stack([jvp(V[:, 0]), jvp(V[:, 1])], 1)

    def body(z, _):
        k1 = field(z)
        k2 = field(jax.tree.map(lambda a, k: a + 0.5 * dt * k, z, k1))
        k3 = field(jax.tree.map(lambda a, k: a + 0.5 * dt * k, z, k2))
        k4 = field(jax.tree.map(lambda a, k: a + dt * k, z, k3))
        z = jax.tree.map(lambda a, p, q, r, s: a + dt / 6 * (p + 2 * q + 2 * r + s), z, k1, k2, k3, k4)
        x, V = z
        d = x[None, :2] - c
        h = jnp.sum(d ** 2, 1) - 0.09
        return z, (h, 2 * jnp.sum(d * V[None, :2, 0], 1), 2 * jnp.sum(d * V[None, :2, 1], 1))

    z0 = (x0, jnp.broadcast_to(g, (4, 2) + tail))
    return jax.lax.scan(body, z0, None, length=steps)


def times_us(fn, args, per: int, calls: int) -> list[float]:
    """Wall time of each of ``calls`` calls of fn(*args) after a warm-up, in us per ``per`` states."""
    jax.block_until_ready(fn(*args))
    out = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(1e6 * (time.perf_counter() - t0) / per)
    return out


def profile(fn, args, calls: int = 3, top: int = 12) -> None:
    """Trace ``calls`` calls of fn and print the ops that took the most time (us per call, times per call)."""
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(calls):
                jax.block_until_ready(fn(*args))
        events = json.load(gzip.open(glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)[0]))["traceEvents"]
    total, count = defaultdict(float), defaultdict(int)
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "Thunk", "Pjit", "Common")):
            total[e["name"]] += e.get("dur", 0)
            count[e["name"]] += 1
    print(f"\nProfile of the vmapped step (XLA defaults), per call:\n\n| op | us | times |\n|---|---|---|")
    for name, t in sorted(total.items(), key=lambda kv: -kv[1])[:top]:
        print(f"| {name} | {t / calls:.0f} | {count[name] // calls} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--input-layout", action="store_true", help="also vmap with trials-minor input layouts")
    a = ap.parse_args()
    B = a.trials
    step = di_filter("enumerate").step  # (turns float64 on)
    rng = np.random.default_rng(0)
    X = jnp.asarray(rng.uniform([-1.5, -1.5, -0.5, -0.5], [1.5, 1.5, 0.5, 0.5], (B, 4)))
    U = jnp.asarray(rng.uniform(-1, 1, (B, 2)))
    one = lambda x, u: step(x, u)[0]  # noqa: E731
    vm = jax.jit(jax.vmap(one)).lower(X, U)
    variants = {
        "filter step, mapped": (jax.jit(lambda X, U: jax.lax.map(lambda a: one(*a), (X, U))), (X, U)),
        "filter step, vmapped (XLA defaults)": (vm.compile(), (X, U)),
        "filter step, vmapped, YNNPACK fusions off": (vm.compile(YNN_OFF), (X, U)),
        "rollout + rows, mapped": (jax.jit(lambda X: jax.lax.map(lambda x: rollout_rows(x)[1], X)), (X,)),
        "rollout + rows, vmapped (trials leading)": (jax.jit(jax.vmap(lambda x: rollout_rows(x)[1])), (X,)),
        "rollout + rows, trials last (elementwise)": (jax.jit(lambda X: rollout_rows(X.T)[1]), (X,)),
    }
    if a.input_layout:
        from jax.experimental.layout import Format, Layout

        minor = Format(Layout((1, 0)), jax.sharding.SingleDeviceSharding(jax.devices()[0]))  # trials minor
        Xm, Um = jax.device_put(X, minor), jax.device_put(U, minor)
        variants["filter step, vmapped, YNNPACK off, inputs trials-minor"] = (
            jax.jit(jax.vmap(one), in_shardings=(minor, minor)).lower(Xm, Um).compile(YNN_OFF), (Xm, Um))
        variants["rollout + rows, vmapped, input trials-minor"] = (
            jax.jit(jax.vmap(lambda x: rollout_rows(x)[1]), in_shardings=minor), (Xm,))
    ref = np.asarray(variants["rollout + rows, vmapped (trials leading)"][0](X)[0])
    lane = np.asarray(variants["rollout + rows, trials last (elementwise)"][0](X)[0])
    assert np.allclose(np.moveaxis(lane, -1, 0), ref, atol=1e-12), "the two layouts disagree"
    times = {k: [] for k in variants}
    for _ in range(a.rounds):
        for k, (fn, args) in variants.items():
            times[k] += times_us(fn, args, B, 1)
    print(f"{B} states, {a.rounds} interleaved rounds; {platform.processor() or platform.machine()}, "
          f"jax {jax.__version__}\n")
    print("| variant | us per state (median) | min |\n|---|---|---|")
    for k, v in times.items():
        print(f"| {k} | {np.median(v):.1f} | {np.min(v):.1f} |")
    if a.profile:
        profile(*variants["filter step, vmapped (XLA defaults)"])


if __name__ == "__main__":
    main()
