"""Campaign helper for docs/robust.md (not a timing benchmark): the smallest uniform hand margin eps on the nominal
pendulum (or, ``--app segway``, Segway) filter that gives 0 violations under +-10 % mismatch, by bisection on small
campaigns.

    PYTHONPATH=src nice -n 10 .venv/bin/python benchmarks/robust_hand_margin.py --lo 0.125 --hi 0.5 --steps 4 \\
        --trials 1024 --log out/robust/hand.jsonl

eps replaces the Theorem 1 eps of (21b) (ImplicitFilter(epsilon=eps)); the initial states are drawn in that
filter's own tightened SBI: h_S_T > eps + 1e-3 (17) and h_b(phi_T) > 1e-3 (14) (the margin does not tighten
(21a)). Every campaign is the one of benchmarks/robust_campaigns.py (2 s, chunk 16, interpolate 10,
max/min/bangbang, seed 1); each prints and appends one JSON line (violations, min h, mean |u - u_des|, the
tightened SBI area on the 81 x 81 grid of docs/robust.md; the Segway's 4-D SBI has no grid area:
``--app segway --areas EPS...`` prints sampled volume fractions of its campaign box instead, segway_fractions).

    PYTHONPATH=src nice -n 10 .venv/bin/python benchmarks/robust_hand_margin.py --app segway 0 --trials 1536 \
        --log out/robust/seg_hand.jsonl
    PYTHONPATH=src nice -n 10 .venv/bin/python benchmarks/robust_hand_margin.py --app segway --areas 0.01 0.05
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import safefilter  # noqa: F401  (float64, XLA CPU options)

from safefilter.verify.campaign import run_campaign  # noqa: E402

from robust_campaigns import build  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


def sbi_area(eps: float, num: int = 81) -> float:
    """Area [rad^2/s] of {h_S_T >= eps, h_b(phi_T) >= 0} (the nominal SBI tightened by eps) on the num x num
    grid of apps.pendulum.robust.areas (T = 5 s, dt = 0.01, cells counted the same way: eps = 0 is its
    nominal area)."""
    from safefilter.analysis import SafeBackwardImage, grid_2d
    from safefilter.apps import pendulum
    from safefilter.apps.pendulum.campaign import DT, HORIZON

    p = pendulum.make()
    X, Y, G = grid_2d(p.safety.lower, p.safety.upper, num)
    cell = (X[0, 1] - X[0, 0]) * (Y[1, 0] - Y[0, 0])
    v = SafeBackwardImage(p.system, p.safety, p.backup, p.backup_set, HORIZON, DT)(G)
    inside = (np.asarray(v.h_trajectory) >= eps) & (np.asarray(v.h_backup_end) >= 0)
    return float(inside.sum() * cell)


def robust_area(mismatch: float = 0.1, num: int = 81) -> dict:
    """Robust SBI area on the same grid, without and with the robust filter's largest Theorem 1 eps (the set its
    campaign draws from)."""
    from safefilter.analysis import grid_2d
    from safefilter.apps.pendulum.campaign import setup
    from safefilter.robust import RobustSBI

    f = setup(interpolate=10, robust={"mismatch": mismatch}).filt
    X, Y, G = grid_2d(f.safety.lower, f.safety.upper, num)
    cell = (X[0, 1] - X[0, 0]) * (Y[1, 0] - Y[0, 0])
    eps = float(np.max(f.epsilon))
    out = {"mismatch": mismatch, "eps": eps}
    for name, e in (("area", 0.0), ("area_with_eps", eps)):
        v = RobustSBI(f.system, f.safety, f.backup, f.backup_set, f.problem.rollout, f.horizon, f.dt, eps=e)(G)
        out[name] = float((v >= 0).sum() * cell)
    return out


def segway_box(v_max: float = 1.0, w_max: float = 1.0) -> tuple:
    """The Segway campaign's sampling box: |p| <= 1, |psi| <= pi/6 (the safety box), |v| <= 1, |psi_dot| <= 1."""
    from safefilter.apps.segway.model import safety_set, sampling_domain

    return sampling_domain(safety_set(), v_max, w_max)


def segway_fractions(eps_list, mismatch: float = 0.1, samples: int = 8000, seed: int = 0, filt=None) -> dict:
    """Sampled volume fractions of the Segway's 4-D campaign box (segway_box) inside: the nominal SBI
    {h_S_T >= 0, h_b(phi_T) >= 0}, the nominal SBI tightened by each hand margin eps (h_S_T >= eps), and the
    robust SBI of the +-``mismatch`` filter (least over its 16 corner fields, its robust backup set; without and
    with its largest Theorem 1 eps). The same ``samples`` uniform states for every set (binomial standard error
    <= 0.5 / sqrt(samples)). ``filt``: the robust filter if already built (segway.campaign.setup(robust=...))."""
    from safefilter.analysis import SafeBackwardImage
    from safefilter.apps.segway import campaign as sc
    from safefilter.robust import RobustSBI

    lo, hi = segway_box()
    X = lo + (hi - lo) * np.random.default_rng(seed).random((samples, lo.size))
    seg = sc.make()
    v = SafeBackwardImage(seg.system, seg.safety, seg.backup, seg.backup_set, sc.HORIZON, sc.DT, chunk=256)(X)
    hs, hb = np.asarray(v.h_trajectory), np.asarray(v.h_backup_end)
    out = {"samples": samples, "box": [lo.tolist(), hi.tolist()], "nominal": float(np.mean((hs >= 0) & (hb >= 0)))}
    for e in eps_list:
        out[f"eps {e:g}"] = float(np.mean((hs >= e) & (hb >= 0)))
    f = sc.setup(robust={"mismatch": mismatch}, interpolate=10).filt if filt is None else filt
    eps = float(np.max(f.epsilon))
    for name, e in (("robust", 0.0), ("robust_with_eps", eps)):
        r = RobustSBI(f.system, f.safety, f.backup, f.backup_set, f.problem.rollout, f.horizon, f.dt, eps=e)(X)
        out[name] = float(np.mean(r >= 0))
    out["robust_eps"] = eps
    return out


def run(eps: float, trials: int, log: Path | None, app: str = "pendulum") -> dict:
    args = argparse.Namespace(app=app, mismatch=0.1, disturbance=0.0, nominal=True, epsilon=eps,
                              blending=False, interpolate=10, alpha=None, alpha_b=None)
    r = run_campaign(build(args), trials=trials, duration=2.0, adversaries=("max", "min", "bangbang"),
                     mismatch=0.1, chunk=16, seed=1, progress=False)
    row = {"app": app, "eps": eps, "trials": trials, "violations": r.violations, "min_h": r.min_h,
           "mean_abs_du": r.mean_abs_du, "intervention": r.intervention_fraction, "status": r.status_counts,
           "bad_outputs": r.bad_outputs, "wall_s": r.wall_s}
    if app == "pendulum":
        row["sbi_area"] = sbi_area(eps)
    print(json.dumps(row), flush=True)
    if log is not None:
        with log.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("eps", nargs="*", type=float, help="margins to run (no bisection)")
    ap.add_argument("--app", choices=("pendulum", "segway"), default="pendulum")
    ap.add_argument("--trials", type=int, default=1024)
    ap.add_argument("--lo", type=float, default=0.125, help="bisection: a margin known to fail")
    ap.add_argument("--hi", type=float, default=0.5, help="bisection: upper end (tried first)")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--log", default=None)
    ap.add_argument("--areas", action="store_true", help="only the tightened SBI area of each given eps")
    args = ap.parse_args()
    log = None if args.log is None else Path(args.log)
    if args.areas and args.app == "segway":
        print(json.dumps(segway_fractions(args.eps)), flush=True)
        return
    if args.areas:
        for e in args.eps:
            print(json.dumps({"eps": e, "sbi_area": sbi_area(e)}), flush=True)
        print(json.dumps({"robust": robust_area()}), flush=True)
        return
    if args.eps:
        for e in args.eps:
            run(e, args.trials, log, args.app)
        return
    lo, hi = args.lo, args.hi
    if run(hi, args.trials, log, args.app)["violations"]:
        print(f"upper end {hi} fails too: no bisection", flush=True)
        return
    for _ in range(args.steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if run(mid, args.trials, log, args.app)["violations"] == 0 else (mid, hi)
    print(json.dumps({"smallest_margin_with_0_violations": hi, "largest_failing": lo, "trials": args.trials}),
          flush=True)


if __name__ == "__main__":
    main()
