"""Quadrotor (issue #14): the performance filter's effect on matched segments, not on two different runs.

    taskset -c 0 .venv/bin/python benchmarks/quadrotor_matched.py [--time 240] [--out out/matched]

Both flights follow the same fixed path: the full cave's main route, its
centreline from the entrance, with the real lidar, OctoMap, planner look-ahead
(``Planner.velocity``) and filters; only the planner's choice of path is
replaced (no frontier goals, no give-ups). One flight with the performance
filter (Fig. 30), one without. Prints the run metrics side by side as markdown
and writes them as JSON. Each flight is ~1-2 wall s per simulated s.
"""

from __future__ import annotations

import argparse
import json
import os

import safefilter as sf  # noqa: F401  (applies the XLA CPU option before JAX initialises)

import numpy as np  # noqa: E402

from safefilter.apps.quadrotor import planner as P  # noqa: E402
from safefilter.apps.quadrotor import scenario as S  # noqa: E402
from safefilter.apps.quadrotor.cave import generate  # noqa: E402

ROWS = ["mean commanded speed m/s", "mean actual speed m/s", "min distance to cave surface m", "min true clearance m",
        "min distance to points m", "intervention rate", "mean backup weight", "command variation m/s^2",
        "weight variation 1/s", "infeasible calls", "fallbacks", "route m flown", "sim/wall"]


def main_route(cave) -> np.ndarray:
    """The main route's polyline from the entrance (its capsules come first, end to end; pockets after)."""
    k = next((i for i in range(len(cave.a) - 1) if np.linalg.norm(cave.a[i + 1] - cave.b[i]) > 1e-9), len(cave.a) - 1)
    route = np.vstack([cave.a[:k + 1], cave.b[k]])
    return route[int(np.argmin(np.linalg.norm(route - cave.start[:2], axis=1))):]


class FixedPath(P.Planner):
    """The planner with its path fixed to ``way`` (map, clearance grid and look-ahead as usual)."""

    way: np.ndarray = np.zeros((0, 2))

    def plan(self, p):
        if self.path is None:
            w = self.way
            seg = [np.linspace(w[i], w[i + 1], int(np.linalg.norm(w[i + 1] - w[i]) / 0.25) + 2) for i in range(len(w) - 1)]
            self.path, self.goal = np.vstack(seg), w[-1]
        self.refresh(p)
        from scipy import ndimage

        c, g = self.cfg, self.grid
        w0 = np.maximum(self.cell(p[:2] - c.window), 0)
        w1 = np.minimum(self.cell(p[:2] + c.window) + 1, g.shape)
        self.clear = (ndimage.distance_transform_edt(g[w0[0]:w1[0], w0[1]:w1[1]] != P.OCCUPIED) * c.res, w0)
        return True

    def give_up(self, p):
        return None

    def reached(self, p):
        return False


def fly(T: float, performance: bool, route: np.ndarray) -> dict:
    FixedPath.way = route
    planner, S.Planner = S.Planner, FixedPath
    try:
        r = S.run(S.RunConfig(small=False, max_time=T, performance=performance, coverage_every=60.0), progress=True)
    finally:
        S.Planner = planner
    m = dict(r.metrics)
    far = int(np.argmin(np.linalg.norm(route - r.p[-1, :2], axis=1)))
    m["route m flown"] = float(np.sum(np.linalg.norm(np.diff(route[:far + 1], axis=0), axis=1)))
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--time", type=float, default=240.0, help="simulated seconds per flight")
    ap.add_argument("--out", default="out/matched")
    a = ap.parse_args()
    route = main_route(generate(0, small=False))
    res = {name: fly(a.time, perf, route) for name, perf in (("with", True), ("without", False))}
    os.makedirs(a.out, exist_ok=True)
    json.dump(res, open(os.path.join(a.out, "matched.json"), "w"), indent=1, default=str)
    print(f"Fixed path (the full cave's main route), {a.time:.0f} s each; with / without the performance filter\n")
    print("| | with | without |\n|---|---|---|")
    for k in ROWS:
        print(f"| {k} | {res['with'][k]:.3g} | {res['without'][k]:.3g} |")


if __name__ == "__main__":
    main()
