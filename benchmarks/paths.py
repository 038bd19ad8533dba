"""Single-call latency of every filter path (fold, interpolated, host QP, in-JAX QP, relaxed) and the
pendulum filter's build time, as one line of JSON.

Run it on two checkouts in alternation to see what a change costs, e.g. the
answer checks of issue #10 against the commit before them:

    git worktree add /tmp/before 7f1e07c
    for i in 1 2 3; do
      PYTHONPATH=/tmp/before/src taskset -c 0 .venv/bin/python benchmarks/paths.py --label before
      taskset -c 0 .venv/bin/python benchmarks/paths.py --label after
    done

Medians over --calls calls at random states of the safety box (after a
warm-up), with the fallback rate and mean intervention |u - u_des| of the same
calls beside them (a faster path that falls back more is a trade-off); the
machine is shared, so compare only lines of the same run.
"""

from __future__ import annotations

import argparse
import json
import time

import safefilter as sf  # first: applies the XLA CPU option before JAX initialises

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from safefilter.apps import pendulum  # noqa: E402


def _zero(x):
    return jnp.zeros(2)


def _eye(x):
    return jnp.eye(2)


def measure(filt, X, U, calls: int) -> dict:
    """Median us per call, and over the same calls the fallback fraction and mean |u - u_des| (intervention)."""
    for i in range(100):
        filt(X[i % len(X)], U[i % len(U)])
    ts, fell, dev = np.empty(calls), np.empty(calls), np.empty(calls)
    for i in range(calls):
        x, ud = X[i % len(X)], U[i % len(U)]
        t0 = time.perf_counter()
        u, info = filt(x, ud)
        ts[i] = time.perf_counter() - t0
        fell[i] = int(info.status) >= 2  # FALLBACK_* (the same codes before and after #10)
        dev[i] = np.abs(u - ud).sum()
    return {"median us": round(float(np.median(ts)) * 1e6, 1), "fallback %": round(100 * fell.mean(), 2),
            "mean |u - u_des|": round(float(dev.mean()), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--label", default="this checkout")
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    p = pendulum.make((3.0, 3.0))
    X1, U1 = rng.uniform(-3, 3, (2000, 2)), rng.uniform(-1.5, 1.5, (2000, 1))
    sys2 = sf.ControlAffine(_zero, _eye, [-1.0, -1.0], [1.0, 1.0], n=2)
    backup2 = sf.LinearBackup(np.eye(2)).saturated(sys2)
    X2, U2 = rng.uniform(-0.95, 0.95, (2000, 2)), rng.uniform(-1.0, 1.0, (2000, 2))
    pend = {"fold": {}, "interpolate=10": {"interpolate": 10}, "daqp (host)": {"qp": "daqp"},
            "relaxed (in JAX)": {"relax": 100.0}}
    row = {"label": args.label}
    t0 = time.perf_counter()
    p.filter(horizon=1.0, dt=0.01)  # Theorem 1 margins and every construction check, no compile
    row["pendulum build s (margins + checks)"] = round(time.perf_counter() - t0, 2)
    for name, kw in pend.items():
        row[f"pendulum {name}"] = measure(p.filter(horizon=1.0, dt=0.01, epsilon=0.02, **kw), X1, U1, args.calls)
    for name, kw in {"daqp (host)": {"qp": "daqp"}, "qpax (in JAX)": {"qp": "qpax"},
                     "qpax relaxed (in JAX)": {"qp": "qpax", "relax": 100.0}}.items():
        filt = sf.ImplicitFilter(sys2, sf.Box([-1.0, -1.0], [1.0, 1.0]), backup2, sf.Ellipsoid(np.eye(2), 0.25),
                                 1.0, 0.05, epsilon=0.02, **kw)
        row[f"2-input integrator {name}"] = measure(filt, X2, U2, args.calls)
    from safefilter.apps import segway

    seg = segway.make()
    lo, hi = seg.domain if seg.domain is not None else seg.safety.bounds()
    X4 = lo + (hi - lo) * rng.random((2000, lo.shape[0]))
    U4 = rng.uniform(seg.system.u_min, seg.system.u_max, (2000, seg.system.m))
    row["segway T = 1 s"] = measure(seg.filter(), X4, U4, args.calls)
    print(json.dumps(row))


if __name__ == "__main__":
    main()
