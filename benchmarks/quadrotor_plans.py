"""Why the exploration planner chose what it chose: a full-cave flight with every plan logged (issue #14).

    .venv/bin/python benchmarks/quadrotor_plans.py fly --seed 1 --time 1000 --box 0 25 325 460 --out out/plans-s1
    .venv/bin/python benchmarks/quadrotor_plans.py replay out/plans-s1/plan_00871.pkl --before out/plans-s1/plan_00870.pkl

``fly``: the lidar run of ``safefilter quadrotor`` (full cave, the same configuration) for ``--time`` s of
flight, logging every plan (position, goal, last-resort or not, which search found it: window or whole
map, tier) and every give-up to ``plans.json``, and pickling the planner's state (grid, open cells,
blocks, give-ups, visits, goal after the plan) at every plan made with the vehicle inside ``--box``
(x0 x1 y0 y1, m). The flight is deterministic, so its plans are those of the run it reproduces.

``replay``: plans again from a pickled state, with the goal before that plan (from ``--before``, the
previous plan's file), and prints the frontier clusters within 15 m (size, best map clearance, open),
the choice and the rejection counts.
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path

import numpy as np
from scipy import ndimage

from safefilter.apps.quadrotor import planner as P
from safefilter.apps.quadrotor import scenario as S
from safefilter.apps.quadrotor.mapping import OCCUPIED

STATE = ("size", "grid", "open", "blocked", "given_up", "visited", "retried", "lifted", "goal")


def fly(a) -> None:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    log: list = []
    plan, give_up, window = P.Planner.plan, P.Planner.give_up, P.Planner._plan_window
    found: dict = {}

    def logged_window(self, p, sub, w0, near_ok=False, tier=0, near=-1.0):
        r = window(self, p, sub, w0, near_ok, tier, near)
        if r is not None and "by" not in found:
            found["by"] = ("window" if sub.shape != self.grid.shape else "map", tier)
        return r

    def logged_plan(self, p):
        found.clear()
        ok = plan(self, p)
        log.append(dict(p=np.round(p[:2], 2).tolist(), ok=bool(ok), by=found.get("by"),
                        goal=None if self.goal is None else np.round(self.goal, 2).tolist(),
                        last=bool(self.radius < self.cfg.reached), peek=self.peek is not None))
        x0, x1, y0, y1 = a.box
        if x0 <= p[0] <= x1 and y0 <= p[1] <= y1:
            with open(out / f"plan_{len(log):05d}.pkl", "wb") as f:
                pickle.dump({"p": np.asarray(p), **{k: getattr(self, k) for k in STATE}}, f)
        if len(log) % 50 == 0:
            (out / "plans.json").write_text(json.dumps(log))
        return ok

    def logged_give_up(self, p):
        log.append(dict(give_up=np.round(p[:2], 2).tolist(),
                        goal=None if self.goal is None else np.round(self.goal, 2).tolist()))
        return give_up(self, p)

    P.Planner.plan, P.Planner.give_up, P.Planner._plan_window = logged_plan, logged_give_up, logged_window
    cfg = S.RunConfig(small=False, seed=a.seed, max_time=a.time, filter_rate=100.0, map_every=5,
                      checkpoint=str(out / "progress.json"), coverage_every=30.0,
                      planner=P.PlannerConfig() if a.peek is None else P.PlannerConfig(peek_near=a.peek))
    r = S.run(cfg, progress=True)
    (out / "plans.json").write_text(json.dumps(log))
    print(f"{len(log)} plans and give-ups logged to {out / 'plans.json'}; explored {r.metrics['explored fraction']:.3f}")


def replay(a) -> None:
    d = pickle.load(open(a.state, "rb"))
    pl = P.Planner(None, d["size"])
    pl.grid[:] = d["grid"]
    pl.open[:] = d["open"]
    for k in ("blocked", "given_up", "visited", "retried", "lifted"):
        setattr(pl, k, list(d[k]))
    pl.goal = pickle.load(open(a.before, "rb"))["goal"] if a.before else None
    p = d["p"]
    clear = ndimage.distance_transform_edt(pl.grid != OCCUPIED) * pl.cfg.res
    lab, _ = ndimage.label(pl.frontiers(), np.ones((3, 3)))
    opened = set(np.unique(ndimage.grey_dilation(lab, size=(3, 3))[pl.open]).tolist()) - {0}
    lo, hi = np.maximum(pl.cell(p[:2] - 15.0), 0), pl.cell(p[:2] + 15.0)
    print(f"vehicle at {np.round(p[:2], 2).tolist()}, goal before the plan {pl.goal}")
    for k in np.unique(lab[lo[0]:hi[0], lo[1]:hi[1]]):
        if k:
            ij = np.argwhere(lab == k)
            xy = pl.centre(ij)
            print(f"  cluster of {len(ij)} cells, x {xy[:, 0].min():.1f}-{xy[:, 0].max():.1f} y "
                  f"{xy[:, 1].min():.1f}-{xy[:, 1].max():.1f}, best clearance {clear[ij[:, 0], ij[:, 1]].max():.2f} m, "
                  f"open {k in opened}")
    ok = pl.plan(p)
    print(f"plan: {ok}, goal {pl.goal}, last-resort {pl.radius < pl.cfg.reached}, rejected {pl._why}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fly")
    f.add_argument("--seed", type=int, default=1)
    f.add_argument("--time", type=float, default=1000.0)
    f.add_argument("--box", type=float, nargs=4, default=(0.0, 25.0, 325.0, 460.0))
    f.add_argument("--out", default="out/plans")
    f.add_argument("--peek", type=float, default=None, help="PlannerConfig.peek_near (m; default 6; 0: no peeks)")
    r = sub.add_parser("replay")
    r.add_argument("state")
    r.add_argument("--before", default=None)
    a = ap.parse_args()
    fly(a) if a.cmd == "fly" else replay(a)


if __name__ == "__main__":
    main()
