"""Campaign helper for docs/robust.md (not a timing benchmark): the nominal pendulum filter with a uniform
hand margin eps under +-10 % mismatch, initial states in its own tightened SBI (both SBI values > eps + 1e-3).

    PYTHONPATH=src taskset -c 1 .venv/bin/python benchmarks/robust_hand_margin.py --bisect      # 3 steps, 1024 trials
    PYTHONPATH=src taskset -c 1 .venv/bin/python benchmarks/robust_hand_margin.py 0.125 --trials 3072

Prints one JSON line per campaign (violations, min h, mean |u - u_des|, statuses).
"""
import argparse
import json

import jax

from safefilter.verify import run_campaign

jax.config.update("jax_enable_x64", True)


def run(eps: float, trials: int):
    r = run_campaign("pendulum", trials=trials, duration=2.0, adversaries=("max", "min", "bangbang"), mismatch=0.1,
                     chunk=16, setup_kw={"epsilon": eps, "interpolate": 10, "margin": eps + 1e-3}, progress=False)
    print(json.dumps({"eps": eps, "trials": trials, "violations": r.violations, "min_h": r.min_h,
                      "mean_abs_du": r.mean_abs_du, "intervention": r.intervention_fraction,
                      "status": r.status_counts}), flush=True)
    return r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("eps", nargs="?", type=float, default=0.125)
    ap.add_argument("--trials", type=int, default=3072)
    ap.add_argument("--bisect", action="store_true", help="bisection in [0, 0.25], 3 steps of 1024 trials")
    args = ap.parse_args()
    if not args.bisect:
        run(args.eps, args.trials)
        return
    lo, hi = 0.0, 0.25
    for _ in range(3):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if run(mid, 1024).violations == 0 else (mid, hi)


if __name__ == "__main__":
    main()
