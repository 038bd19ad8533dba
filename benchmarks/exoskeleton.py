"""Per-call latency of the exoskeleton virtual-guide filters (paper Sec. VII-C, issue #15; target >= 5 kHz).

    taskset -c 1 .venv/bin/python benchmarks/exoskeleton.py [--calls 2000]

* one joint guide (58)-(62): BlendingFilter, damped (62), power 3, two rollouts (60) at the human torque's
  extremes over the rest of the step (T = 0.66 s, dt = 0.02: 33 RK4 steps each), plus the rate's jvp;
* both joint guides (hip and knee: two such calls);
* both in one jitted call of the filters' pure ``step`` functions (returns u only, JAX's default device);
* the foot guide (63)-(64): the 2-link leg, four rollouts (corners of the torque box), both torques at once.

Each filter is called on ``--calls`` different states along the nominal gait with random tracking errors
(after 200 warm-up calls); medians in microseconds, the NumPy call contract ``u, info = filt(x, u_des)``.
Run pinned to one core (taskset); the numbers depend on the machine's load.
"""

from __future__ import annotations

import argparse
import platform
import time

import safefilter as sf  # noqa: F401  first: applies the XLA CPU option before JAX initialises

import numpy as np  # noqa: E402

from safefilter.apps import exoskeleton as exo  # noqa: E402


def median_us(call, X, warmup: int = 200) -> float:
    for i in range(warmup):
        call(X[i % len(X)])
    ts = np.empty(len(X))
    for i in range(len(X)):
        t0 = time.perf_counter()
        call(X[i])
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    hip, knee = exo.make_joint_guides("constant")
    fg = exo.FootGuide()
    n = args.calls
    t = rng.uniform(0.0, hip.t_end, n)
    Zh = np.stack([np.asarray(hip.q_des(t)) + rng.uniform(-0.5, 0.5, n) * hip.params.width,
                   np.asarray(hip.qd_des(t)) + rng.uniform(-0.5, 0.5, n), t], 1)
    Zk = np.stack([np.asarray(knee.q_des(t)) + rng.uniform(-0.5, 0.5, n) * knee.params.width,
                   np.asarray(knee.qd_des(t)) + rng.uniform(-0.5, 0.5, n), t], 1)
    Zf = np.concatenate([np.asarray(fg.gait.joints(t)) + rng.uniform(-0.05, 0.05, (n, 2)),
                         np.asarray(fg.gait.joints(t, 1)) + rng.uniform(-0.5, 0.5, (n, 2)), t[:, None]], 1)
    u0, u2 = np.zeros(1), np.zeros(2)
    f_h, f_k, f_f = hip.filter, knee.filter, fg.filter
    import jax
    import jax.numpy as jnp

    both = jax.jit(lambda zh, zk: jnp.concatenate([f_h.step(zh, jnp.zeros(1))[0], f_k.step(zk, jnp.zeros(1))[0]]))
    def rates(f, Z, u):
        """Fallback % and mean |u - u_des| over the same states (a faster filter must not intervene more)."""
        res = [f(z, u) for z in Z]
        fell = np.mean([int(info.status) != 0 for _, info in res]) * 100
        return f"{fell:.1f}", f"{np.mean([np.abs(v - u).sum() for v, _ in res]):.2f}"

    rows = [
        ("joint guide, hip (2 rollouts of 33 steps + jvp)", median_us(lambda z: f_h(z, u0), Zh), *rates(f_h, Zh, u0)),
        ("joint guides, hip + knee (2 calls)", median_us(lambda i: (f_h(Zh[i], u0), f_k(Zk[i], u0)), np.arange(n)),
         *rates(f_k, Zk, u0)),
        ("joint guides, hip + knee in one jitted call of the pure steps (u only)",
         median_us(lambda i: np.asarray(both(Zh[i], Zk[i])), np.arange(n)), "-", "-"),
        ("foot guide, 2-link leg (4 rollouts of 33 steps + jvp)", median_us(lambda z: f_f(z, u2), Zf),
         *rates(f_f, Zf, u2)),
    ]
    print(f"Exoskeleton guide filters, median of {n} calls on one core ({platform.processor() or platform.machine()},"
          " shared machine)\n")
    print("| filter | median us | rate kHz | fallback % | mean abs(u - u_des) N m (knee for the 2-call row) |")
    print("|---|---:|---:|---:|---:|")
    for name, us, fell, dev in rows:
        print(f"| {name} | {us:.0f} | {1e3 / us:.1f} | {fell} | {dev} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
