"""Per-call latency of the scalable (blending) filter vs the implicit QP filter.

    taskset -c 0 .venv/bin/python benchmarks/blending.py [--calls 3000] [--ns 2,4,8,16]

1. Pendulum (paper Sec. III-C, K = [3, 3]), dt = 0.01, T = 1 and T = 5:
   ImplicitFilter vs BlendingFilter ("ramp6", and "damped" which adds one jvp).
2. Cost against the state dimension: a chain of n integrators x' = A x + B u
   (x_i' = x_{i+1}, x_n' = u, |u| <= 1), backup u_b = sat(-K x) with K the LQR
   gain (Q = I, R = 1), safety set the box |x_i| <= 2, backup set from
   safefilter.lyapunov_backup_set with V the LQR cost-to-go; T = 1, dt = 0.01.

Medians over ``--calls`` calls after warm-up, each call on a different random
state, all filters timed in the same process. Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import time

import safefilter as sf  # first: applies the XLA CPU option before JAX initialises

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

from safefilter.apps import pendulum  # noqa: E402
from safefilter.filters.blending import BlendingFilter  # noqa: E402


def median_us(filt, X, U, warmup: int = 200) -> float:
    """Median wall time of filt(x, u_des) in microseconds, cycling through the states X."""
    for i in range(warmup):
        filt(X[i % len(X)], U[i % len(U)])
    ts = np.empty(len(X))
    for i in range(len(X)):
        t0 = time.perf_counter()
        filt(X[i], U[i])
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6)


def chain(n: int, u_max: float = 1.0, box: float = 2.0):
    """(system, safety, backup, backup_set) of the n-integrator chain."""
    A = np.eye(n, k=1)
    B = np.zeros((n, 1))
    B[-1, 0] = 1.0
    P = scipy.linalg.solve_continuous_are(A, B, np.eye(n), np.eye(1))
    K = B.T @ P  # LQR gain, R = 1
    Aj, Bj = jnp.asarray(A), jnp.asarray(B)
    system = sf.ControlAffine(f=lambda x: jnp.sum(Aj * x, axis=1), g=lambda x: Bj,
                              u_min=[-u_max], u_max=[u_max], n=n, name=f"chain{n}")
    safety = sf.Box(-box * np.ones(n), box * np.ones(n))
    backup = sf.LinearBackup(K).saturated(system)
    # V = the LQR cost-to-go (Q + K^T R K): with Q = I alone the verified level shrinks to 4e-4 (n = 8), 6e-8 (n = 16)
    backup_set, _ = sf.lyapunov_backup_set(system, backup, safety, np.zeros(n), Q=np.eye(n) + K.T @ K)
    return system, safety, backup, backup_set


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=3000, help="timed calls per filter (default 3000)")
    ap.add_argument("--ns", default="2,4,8,16", help="chain state dimensions (default 2,4,8,16)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    N = args.calls
    print(f"safefilter {sf.__version__}, XLA loop tuning {sf.xla_tuning_status()}, {N} calls per filter\n")

    p = pendulum.make((3.0, 3.0))
    X = rng.uniform(-3.0, 3.0, (N, 2))
    U = rng.uniform(-1.5, 1.5, (N, 1))
    scale_b = 0.5 * p.backup_set.level
    print("### Pendulum, dt = 0.01 (median us per call)\n")
    print("| T | implicit (QP) | blending ramp6 | blending damped | implicit / ramp6 | implicit / damped |")
    print("|---|---|---|---|---|---|")
    for T in (1.0, 5.0):
        imp = median_us(p.filter(T, 0.01), X, U)
        ramp = median_us(BlendingFilter(p.system, p.safety, p.backup, p.backup_set, T, 0.01,
                                        switching="ramp6", scale_b=scale_b), X, U)
        damp = median_us(BlendingFilter(p.system, p.safety, p.backup, p.backup_set, T, 0.01,
                                        switching="damped", scale_b=scale_b), X, U)
        print(f"| {T:g} | {imp:.1f} | {ramp:.1f} | {damp:.1f} | {imp / ramp:.2f} | {imp / damp:.2f} |")

    print("\n### Chain of n integrators, T = 1, dt = 0.01 (median us per call)\n")
    print("| n | implicit us | blending us | ratio (implicit / blending) | blending damped us |")
    print("|---|---|---|---|---|")
    for n in (int(v) for v in args.ns.split(",")):
        system, safety, backup, bset = chain(n)
        Xn = rng.uniform(-1.0, 1.0, (N, n))
        Un = rng.uniform(-1.0, 1.0, (N, 1))
        imp = median_us(sf.ImplicitFilter(system, safety, backup, bset, 1.0, 0.01), Xn, Un)
        kw = dict(scale=1.0, scale_b=0.5 * bset.level)
        ramp = median_us(BlendingFilter(system, safety, backup, bset, 1.0, 0.01, switching="ramp6", **kw), Xn, Un)
        damp = median_us(BlendingFilter(system, safety, backup, bset, 1.0, 0.01, switching="damped", **kw), Xn, Un)
        print(f"| {n} | {imp:.1f} | {ramp:.1f} | {imp / ramp:.2f} | {damp:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
