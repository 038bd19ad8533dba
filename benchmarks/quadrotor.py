"""Quadrotor cave exploration (issue #14): filter-call latency over a real lidar scan, and the parts of a step.

    taskset -c 0 .venv/bin/python benchmarks/quadrotor.py [--calls 300] [--sim 10]

The blending filter (66)-(67) over the point-cloud set (65) on the velocity
model, T = 1 s, dt = 0.01 (101 constraint times), with the cloud of one
360-degree scan (5762 points) in the small cave, and, as the baseline in the
same run, the same filter over a 500-point subsample of that scan. Each call
is timed from NumPy in to NumPy out (``filt(x, u, params=...)``) at states
along the corridor with random commands; the points and the 64 nearest
points change every call (per-call parameters, no recompile). Also timed: the
performance filter (Fig. 30), one lidar scan (sphere tracing), the k-d tree
build, one OctoMap insertion, the read-back of the planner's window (90 m x 90 m
x 1 m) from a map of 60 scans, against the former per-leaf loop as the baseline
in the same run (``grid_per_leaf``), the restricted-FOV envelope from a +-6 m
map box against the former +-10 m box (``envelope_rows``), one cascade +
rigid-body step; and the
simulated-to-wall-clock ratio of ``--sim`` seconds of the small scenario.
Prints markdown.
"""

from __future__ import annotations

import argparse
import time

import safefilter as sf  # noqa: F401  (applies the XLA CPU option before JAX initialises)

import numpy as np  # noqa: E402

from safefilter.apps.quadrotor import safety as S  # noqa: E402
from safefilter.apps.quadrotor.cave import generate  # noqa: E402
from safefilter.apps.quadrotor.lidar import Scanner, lidar  # noqa: E402
from safefilter.apps.quadrotor.mapping import OctoMapper  # noqa: E402
from safefilter.apps.quadrotor.scenario import RunConfig, run  # noqa: E402
from safefilter.apps.quadrotor.vehicle import QuadParams, controller, hover, plant_step  # noqa: E402


def grid_per_leaf(mapper: OctoMapper, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The baseline: OctoMapper.grid as first written (NumPy work per leaf)."""
    from safefilter.apps.quadrotor.mapping import FREE, OCCUPIED

    res = mapper.res
    k0, k1 = np.floor(lo / res).astype(int), np.ceil(hi / res).astype(int)
    shape = tuple(k1 - k0)
    out, origin = np.zeros(shape, np.int8), k0 * res
    for it in mapper.tree.begin_leafs_bbx(origin + 1e-6, k1 * res - 1e-6):
        c, s = it.getCoordinate(), it.getSize()
        a = np.maximum(np.floor((c - 0.5 * s - origin) / res + 1e-6).astype(int), 0)
        b = np.minimum(np.floor((c - 0.5 * s - origin) / res + 1e-6).astype(int) + max(int(round(s / res)), 1), shape)
        if np.all(b > a):
            out[a[0]:b[0], a[1]:b[1], a[2]:b[2]] = OCCUPIED if mapper.tree.isNodeOccupied(it) else FREE
    return out


def median_us(fn, calls: int) -> float:
    ts = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn(i)
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts)) * 1e6


def envelope_rows(scans: int = 40) -> list:
    """The restricted-FOV envelope (Figs. 33-35) after ``scans`` depth-camera scans along the full cave's first
    corridor: read from the former +-10 m map box (the camera's range, baseline) and from the +-6 m box of
    ``RunConfig.envelope_reach``, the 4000 points nearest the vehicle each; the radius they reach."""
    from safefilter.apps.quadrotor.lidar import depth_camera
    from safefilter.apps.quadrotor.mapping import envelope_points

    full = generate(0, small=False)
    cam = depth_camera()
    sc = Scanner(full, cam)
    m = OctoMapper(0.25, keep_points=True)
    m.free_bubble(full.start, 1.2)
    p = full.start.copy()
    for k in range(scans):
        pts, hit = sc(p, 0.3 * np.sin(k / 3))
        m.insert(pts[hit | (np.linalg.norm(pts - p, axis=1) >= cam.max_range - 1e-6)], p, cam.max_range)
        p = p + np.r_[0.15, 0.0, 0.0]
    rows = []
    for reach, label in ((cam.max_range, "former +-10 m box (baseline)"), (RunConfig().envelope_reach, "+-6 m box")):
        half = np.array([reach, reach, 3.0])
        env = []

        def call(i):
            env.append(envelope_points(m, p.copy(), half, 4000, z_range=(-0.5, full.height + 0.5)))

        us = median_us(call, 21)
        radius = float(np.max(np.linalg.norm(env[-1] - p, axis=1)))
        rows.append((f"FOV envelope, {label}", us, f"{scans} scans mapped; 4000 points reach {radius:.2f} m"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--sim", type=float, default=10.0)
    ap.add_argument("--full", action="store_true",
                    help="fly the --sim seconds in the full cave with the CLI's full-cave rates (filter 100 Hz, "
                         "OctoMap every 5th scan)")
    a = ap.parse_args()
    cave = generate(0, small=True)
    scanner = Scanner(cave, lidar())
    cfg = S.FilterConfig()
    rng = np.random.default_rng(0)
    p0 = cave.start + np.array([3.0, 0.0, 0.0])
    pts, hit = scanner(p0)
    X = np.c_[p0 + rng.uniform(-0.5, 0.5, (a.calls + 20, 3)), rng.uniform(-3, 3, (a.calls + 20, 3))]
    U = rng.uniform(-4, 4, (a.calls + 20, 3))
    rows = []
    for n in (500, len(pts)):
        cloud = pts[rng.choice(len(pts), n, replace=False)] if n < len(pts) else pts
        t0 = time.perf_counter()
        filt = S.make_filter(cfg, n)
        build = time.perf_counter() - t0
        nn = S.NearestPoints(cloud, cfg.near)
        near = [nn(x[:3]) for x in X]
        shift = [cloud + 0.01 * rng.normal(size=cloud.shape) for _ in range(8)]  # new clouds: no recompile
        t0 = time.perf_counter()
        filt(X[0], U[0], params={"points": cloud, "near": near[0]})
        first = time.perf_counter() - t0
        for i in range(20):
            filt(X[i], U[i], params={"points": shift[i % 8], "near": near[i]})
        w = []

        def call(i):
            u, info = filt(X[i + 20], U[i + 20], params={"points": shift[i % 8], "near": near[i + 20]})
            w.append(float(info.extra.weight))

        us = median_us(call, a.calls)
        rows.append((f"blending filter, {n} points", us, f"build {build:.1f} s, first call {first:.1f} s, "
                     f"mean backup weight {np.mean(w):.3f}"))
    near0 = S.NearestPoints(pts, cfg.near)(p0)
    S.performance_filter(X[0], U[0], near0, cfg)
    rows.append(("performance filter (Fig. 30)", median_us(
        lambda i: np.asarray(S.performance_filter(X[i], U[i], near0, cfg)[0]), a.calls), "64 nearest points"))
    scanner(p0 + 0.1)
    rows.append(("lidar scan (5762 rays)", median_us(lambda i: scanner(p0 + 0.01 * (i % 10)), 50), "10 Hz"))
    rows.append(("k-d tree of a scan", median_us(lambda i: S.NearestPoints(pts, cfg.near), 50), "10 Hz"))
    mapper = OctoMapper(0.25)
    rows.append(("OctoMap insertion of a scan", median_us(lambda i: mapper.insert(pts, p0, 15.0), 30), ""))
    big = OctoMapper(0.25)
    P = np.c_[rng.uniform(0, cave.size[0], 3000), rng.uniform(0, cave.size[1], 3000), np.full(3000, 1.5)]
    for p in P[cave.sdf(P) > 0.4][:60]:
        sp, sh = scanner(p)
        big.insert(sp[sh | (np.linalg.norm(sp - p, axis=1) >= 15.0 - 1e-6)], p, 15.0)
    lo, hi = np.r_[p0[:2] - 45.0, 1.0], np.r_[p0[:2] + 45.0, 2.0]
    if not np.array_equal(big.grid(lo, hi)[0], grid_per_leaf(big, lo, hi)):
        raise AssertionError("OctoMapper.grid differs from the per-leaf baseline")
    for name, fn in (("OctoMap read-back, planner window, per-leaf loop (baseline)", grid_per_leaf),
                     ("OctoMap read-back, planner window, gathered leaves", lambda m, a, b: m.grid(a, b))):
        rows.append((name, median_us(lambda i: fn(big, lo, hi), 5), f"{big.tree.getNumLeafNodes()} leaves in the map"))
    rows += envelope_rows()
    q, s = QuadParams(), hover(p0)

    def ctrl(i):
        nonlocal s
        f, tau = controller(s, np.array([1.0, 0.0, 0.0]), 0.0, 1 / 300, q)
        s = plant_step(s, f, tau, 1 / 300, q)

    rows.append(("cascade PID + rigid body step", median_us(ctrl, a.calls), "300 Hz"))
    fly = RunConfig(small=True, max_time=a.sim) if not a.full else \
        RunConfig(small=False, max_time=a.sim, filter_rate=100.0, map_every=5, coverage_every=30.0)
    r = run(fly, progress=False)
    fast = OctoMapper.grid
    OctoMapper.grid = lambda self, lo, hi: (grid_per_leaf(self, np.asarray(lo), np.asarray(hi)),
                                            np.floor(np.asarray(lo) / self.res).astype(int) * self.res)
    try:  # the same flight with the baseline read-back, in the same run
        r0 = run(fly, progress=False)
    finally:
        OctoMapper.grid = fast
    if r0.metrics["explored fraction"] != r.metrics["explored fraction"]:
        raise AssertionError("the flights with the two read-backs differ")
    import jax

    print(f"Quadrotor (issue #14), one core, JAX {jax.__version__}; {a.calls} calls each; command: "
          "`taskset -c 0 .venv/bin/python benchmarks/quadrotor.py`\n")
    print("| what | median us | rate Hz | note |\n|---|---|---|---|")
    for name, us, note in rows:
        print(f"| {name} | {us:.0f} | {1e6 / us:.0f} | {note} |")
    m = r.metrics
    print(f"\n{'Full cave' if a.full else 'Small cave'}, {a.sim:g} s of flight (filter at "
          f"{fly.filter_rate:g} Hz, lidar 10 Hz, OctoMap every {fly.map_every} scan(s)): wall "
          f"{m['wall s']:.1f} s, simulated/wall {m['sim/wall']:.2f}; with the per-leaf read-back (baseline, same "
          f"flight): wall {r0.metrics['wall s']:.1f} s, simulated/wall {r0.metrics['sim/wall']:.2f}")


if __name__ == "__main__":
    main()
