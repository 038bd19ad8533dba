"""Point-cloud safety sets (issue #12): a 3-input point mass in a tunnel of N lidar-like points.

    taskset -c 0 .venv/bin/python benchmarks/point_cloud.py [--points 500 5000] [--calls 300]

The vehicle is a 6-state point mass p'' = u, |u_i| <= 3 m/s^2, inside a tunnel
of radius 1.5 m whose wall is N random points (seeded); safety set: every point
0.2 m away (paper eq. (65)) and |v_i| <= 3 m/s; backup law: brake, u_b = -4 v
(smoothly saturated); backup set: |v| <= 0.2 m/s; T = 1 s, dt = 0.01 (101
constraint times); class-K gain alpha = 20 (h_i has relative degree 2 in u, so at t_0 its
row does not depend on u: a small gain makes states moving towards the wall infeasible); the points are
per-call parameters (a new scan every call
costs no recompile). For each filter: the median single-call latency over random
states in the tunnel with random commands (after warm-up), the fallback and
intervention rates over the same calls (a faster configuration that falls back
more is a trade-off), the working-set size and QP rounds, the first-call compile.
Prints markdown.
"""

from __future__ import annotations

import argparse
import time

import safefilter as sf  # first: applies the XLA CPU option before JAX initialises

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

RADIUS, TUNNEL, LENGTH, U_MAX, V_MAX, ALPHA = 0.2, 1.5, 20.0, 3.0, 3.0, 20.0


def point_mass() -> sf.ControlAffine:
    """p'' = u in 3-D, |u_i| <= U_MAX; state [p, v]."""
    return sf.ControlAffine(lambda x: jnp.concatenate([x[3:], jnp.zeros(3)]),
                            lambda x: jnp.concatenate([jnp.zeros((3, 3)), jnp.eye(3)]),
                            -U_MAX * np.ones(3), U_MAX * np.ones(3), n=6)


def tunnel_points(n: int, seed: int = 0) -> np.ndarray:
    """n points on the tunnel wall (a cylinder of radius TUNNEL around the x axis), uniform."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0, 2 * np.pi, n)
    return np.c_[rng.uniform(-LENGTH / 2, LENGTH / 2, n), TUNNEL * np.cos(phi), TUNNEL * np.sin(phi)]


def sets(n_points: int):
    lo = np.r_[-LENGTH / 2 - 1, -TUNNEL - 0.5, -TUNNEL - 0.5, -V_MAX * np.ones(3)]
    hi = -lo
    cloud = sf.PointCloud(lambda p: p, RADIUS, range(3), 6, bounds=(lo, hi))
    speed = sf.Box(-V_MAX * np.ones(3), V_MAX * np.ones(3)).on(range(3, 6), 6)
    backup_set = sf.FunctionSet(lambda x: jnp.array([0.04 - jnp.sum(x[3:] ** 2)]), 6, bounds=(lo, hi))
    return cloud & speed, backup_set, tunnel_points(n_points)


def implicit(n_points: int, **kw) -> tuple[sf.ImplicitFilter, np.ndarray]:
    s = point_mass()
    safety, backup_set, pts = sets(n_points)
    # "stopped" is not inside the safety set everywhere (it ignores the points), so the construction check is
    # skipped: this measures speed; safety along the 1 s horizon is what the rows enforce
    return sf.ImplicitFilter(s, safety, sf.saturate(lambda x: -4.0 * x[3:], s), backup_set, 1.0, 0.01,
                             alpha=ALPHA, params=pts, check_backup_set=False, **kw), pts


def blending(n_points: int) -> tuple[sf.BlendingFilter, np.ndarray]:
    s = point_mass()
    safety, backup_set, pts = sets(n_points)
    return sf.BlendingFilter(s, safety, sf.saturate(lambda x: -4.0 * x[3:], s), backup_set, 1.0, 0.01,
                             params=pts, check_backup_set=False), pts


def states(count: int, seed: int = 1):
    """Random states inside the tunnel (|y|, |z| <= 0.9 m) moving at up to 2.5 m/s, random commands."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-5, 5, count), rng.uniform(-0.9, 0.9, (count, 2)), rng.uniform(-2.5, 2.5, (count, 3))]
    return X, rng.uniform(-U_MAX, U_MAX, (count, 3))


def measure(filt, pts, X, U, calls: int) -> dict:
    t0 = time.perf_counter()
    filt(X[0], U[0], params=pts)
    compile_s = time.perf_counter() - t0
    for i in range(20):
        filt(X[i], U[i], params=pts)
    ts, fell, moved, ws, rounds = (np.full(calls, np.nan) for _ in range(5))
    for i in range(calls):
        t0 = time.perf_counter()
        u, info = filt(X[i], U[i], params=pts)
        ts[i] = time.perf_counter() - t0
        fell[i] = bool(info.fell_back)
        moved[i] = np.abs(u - U[i]).sum() > 1e-9
        extra = info.extra
        ws[i] = getattr(extra, "working_set", np.nan)
        rounds[i] = getattr(extra, "rounds", np.nan)
    med = float(np.median(ts)) * 1e6
    return {"us": med, "min us": float(np.min(ts)) * 1e6, "Hz": 1e6 / med, "fallback %": 100 * fell.mean(),
            "intervened %": 100 * moved.mean(), "compile s": compile_s,
            "ws": np.nanmax(ws) if np.isfinite(ws).any() else None,
            "rounds": np.nanmean(rounds) if np.isfinite(rounds).any() else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, nargs="+", default=[500, 5000])
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--rows-per-step", type=int, nargs="+", default=[1, 2])
    a = ap.parse_args()
    X, U = states(a.calls + 20)
    out = []
    for n in a.points:
        for k in a.rows_per_step:
            t0 = time.perf_counter()
            f, pts = implicit(n, rows_per_step=k)
            build = time.perf_counter() - t0
            out.append((n, f"implicit, {k} row(s) per constraint time", build, measure(f, pts, X, U, a.calls)))
        t0 = time.perf_counter()
        f, pts = blending(n)
        out.append((n, "blending", time.perf_counter() - t0, measure(f, pts, X, U, a.calls)))
    print(f"Point-cloud filters, one core, JAX {jax.__version__}; {a.calls} calls each; command: "
          "`taskset -c 0 .venv/bin/python benchmarks/point_cloud.py`\n")
    print("| points | filter | median us | min us | Hz | fallback % | intervened % | max working set | mean QP rounds "
          "| build s | first call s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n, name, build, r in out:
        ws = "-" if r["ws"] is None else f"{r['ws']:.0f}"
        rd = "-" if r["rounds"] is None else f"{r['rounds']:.2f}"
        print(f"| {n} | {name} | {r['us']:.0f} | {r['min us']:.0f} | {r['Hz']:.0f} | {r['fallback %']:.1f} "
              f"| {r['intervened %']:.1f} | {ws} | {rd} | {build:.1f} | {r['compile s']:.1f} |")


if __name__ == "__main__":
    main()
