"""Long robust campaigns for docs/robust.md (issue #18), run in blocks so that an interrupted run still counts.

    PYTHONPATH=src nice -n 10 .venv/bin/python benchmarks/robust_campaigns.py pendulum --mismatch 0.1 \\
        --target 100000 --block 3072 --log out/robust/pend_mis.jsonl
    .venv/bin/python benchmarks/robust_campaigns.py --total out/robust/pend_mis.jsonl     # the sum so far
    .venv/bin/python benchmarks/robust_campaigns.py --total benchmarks/results/seg_mis3*.jsonl  # two processes

The same campaign as ``safefilter verify APP --robust --mismatch M --duration 2 --chunk 16 --interpolate 10
--adversaries max,min,bangbang`` (``--nominal``: without ``--robust``; ``--epsilon``: a uniform hand margin on the
nominal filter, initial states in its tightened SBI), as consecutive blocks of ``--block`` trials with seeds
``--seed0``, ``--seed0 + 1``, ...: the filter and its sampler are built once, every block appends one JSON line
(violations, min h, interventions, sum |u - u_des|, statuses, wall) to ``--log`` as soon as it is finished, and
``--total`` adds the finished blocks up (an unfinished block is not counted).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import safefilter  # noqa: F401  (float64, XLA CPU options)

from safefilter.verify.campaign import as_setup, run_campaign  # noqa: E402


def total(*logs: str | Path) -> dict:
    """The finished blocks of ``logs`` added up: trials, violations, min h, mean |u - u_des|, statuses, wall.
    Logs of one campaign run in parallel (disjoint seeds) add up to one campaign; a seed twice is an error."""
    rows = [json.loads(s) for log in logs for s in Path(log).read_text().splitlines() if s.strip()]
    if not rows:
        raise ValueError(f"{', '.join(map(str, logs))}: no finished block")
    seeds = [r["seed"] for r in rows]
    if len(set(seeds)) < len(seeds):
        raise ValueError(f"{', '.join(map(str, logs))}: a seed appears twice (the same trials counted twice)")
    trials = sum(r["trials"] for r in rows)
    steps = sum(r["trials"] * r["steps"] for r in rows)
    status: dict = {}
    for r in rows:
        for k, v in r["status"].items():
            status[k] = status.get(k, 0) + v
    wall = sum(r["wall_s"] for r in rows)
    return {"blocks": len(rows), "seeds": [r["seed"] for r in rows], "trials": trials,
            "violations": sum(r["violations"] for r in rows), "min_h": min(r["min_h"] for r in rows),
            "bad_outputs": sum(r["bad_outputs"] for r in rows),
            "intervention": sum(r["intervention"] * r["trials"] * r["steps"] for r in rows) / steps,
            "mean_abs_du": sum(r["mean_abs_du"] * r["trials"] * r["steps"] for r in rows) / steps,
            "status": status, "wall_s": wall, "per_trial_ms": 1e3 * wall / trials, "settings": rows[0]["settings"]}


def build(args):
    """The campaign setup: the app's robust (or nominal, or hand-margin) implicit filter, or a pendulum
    BlendingFilter (robust.robust_blending_filter) with ``--blending``."""
    from dataclasses import replace

    kw: dict = {"interpolate": args.interpolate}
    kw.update({k: v for k, v in (("alpha", args.alpha), ("alpha_b", args.alpha_b)) if v is not None})
    decl = {"mismatch": args.mismatch, "disturbance": args.disturbance}
    if args.blending:
        return blending_setup(args.app, None if args.nominal else decl, kw)
    if args.nominal or args.epsilon is not None:
        setup = as_setup(args.app, **kw, **({} if args.epsilon is None else {"epsilon": args.epsilon}))
        if args.epsilon is None:
            return setup
        # hand margin: the initial states in the filter's own tightened SBI, h_S_T > eps + 1e-3 (17) and
        # h_b(phi_T) > 1e-3 (14) (the margin tightens (21b) only)
        from safefilter.verify.campaign import sbi_sampler

        f, m = setup.filt, setup.meta
        lo, hi = hand_margin_box(args.app, f)
        return replace(setup, sample=sbi_sampler(f.system, f.safety, f.backup, f.backup_set, m["horizon"], m["dt"],
                                                 lo, hi, margin=args.epsilon + 1e-3, backup_margin=1e-3))
    return as_setup(args.app, **kw, robust=decl)


def hand_margin_box(app: str, filt) -> tuple:
    """The box the hand-margin campaign draws its initial states from: the app campaign's own box (pendulum: the
    safety box; Segway: the safety box with |v|, |psi_dot| <= 1, segway.campaign.setup's defaults)."""
    if app == "segway":
        from safefilter.apps.segway.model import sampling_domain

        return sampling_domain(filt.safety, 1.0, 1.0)
    return filt.safety.lower, filt.safety.upper


def blending_setup(app: str, decl: dict | None, kw: dict):
    """Pendulum BlendingFilter ('ramp6', the app's normalisation): robust from ``decl`` (initial states in its
    robust SBI), or nominal (decl None, initial states in its SBI)."""
    from safefilter import robust
    from safefilter.apps.pendulum import campaign as pc
    from safefilter.apps.pendulum.blending import SCALE, SCALE_B_FRACTION, blending_filter
    from safefilter.verify.campaign import CampaignSetup, robust_sampler, sbi_sampler

    if app != "pendulum":
        raise SystemExit("--blending: pendulum only (the app with a blending normalisation)")
    p = pc.make()
    meta = {"horizon": pc.HORIZON, "dt": pc.DT, "safety": p.safety, "disturbance_channels": pc.DISTURBANCE_CHANNELS}
    if decl is None:
        filt = blending_filter(p, pc.HORIZON, pc.DT, **kw)
        sample = sbi_sampler(p.system, p.safety, p.backup, p.backup_set, pc.HORIZON, pc.DT, p.safety.lower,
                             p.safety.upper)
    else:
        bound, ro = pc.robust_parts(p, **decl)
        filt = robust.robust_blending_filter(p.system, p.safety, p.backup, p.backup_set, bound, pc.HORIZON, pc.DT,
                                             rollout=ro, scale=SCALE, scale_b=SCALE_B_FRACTION * p.backup_set.level,
                                             **kw)
        sample = robust_sampler(filt, p.safety.lower, p.safety.upper)
        meta["robust"] = str(filt.robust)
    return CampaignSetup("pendulum", p.system, filt, pc.plant, len(pc.PARAM_NAMES), sample, pc.PARAM_NAMES, meta)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("app", nargs="?", choices=("pendulum", "segway"))
    ap.add_argument("--mismatch", type=float, default=0.0)
    ap.add_argument("--disturbance", type=float, default=0.0)
    ap.add_argument("--nominal", action="store_true", help="the nominal filter (no --robust)")
    ap.add_argument("--epsilon", type=float, default=None, help="hand margin on the nominal filter")
    ap.add_argument("--blending", action="store_true", help="pendulum BlendingFilter (ramp6) instead of the QP filter")
    ap.add_argument("--alpha", type=float, default=None, help="class-K gain of (21b) (default: the app's)")
    ap.add_argument("--alpha-b", type=float, default=None, help="class-K gain of (21a) (default: the app's)")
    ap.add_argument("--target", type=int, default=100000, help="trials in all (default 100000)")
    ap.add_argument("--block", type=int, default=3072, help="trials per block (default 3072)")
    ap.add_argument("--seed0", type=int, default=1)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--interpolate", type=int, default=10)
    ap.add_argument("--log", default=None, help="JSON-lines file, one line per finished block")
    ap.add_argument("--total", nargs="+", default=None, metavar="LOG",
                    help="print the sum of the logs' finished blocks (disjoint seeds)")
    args = ap.parse_args(argv)
    if args.total:
        print(json.dumps(total(*args.total), indent=1))
        return 0
    if args.app is None or args.log is None:
        ap.error("give APP and --log (or --total LOG)")
    safefilter.enable_compilation_cache()  # as the CLI
    t0 = time.perf_counter()
    setup = build(args)
    print(f"setup built in {time.perf_counter() - t0:.1f} s ({setup.meta.get('robust', 'nominal')})", flush=True)
    run_blocks(setup, args)
    return 0


def run_blocks(setup, args, until: float | None = None) -> None:
    """Blocks of ``args.block`` trials of ``setup`` (seeds continuing ``args.log``) until ``args.target`` trials
    are logged (or the Unix time ``until`` has passed after a block). The blocks share one compiled simulation
    (run_campaign reuses it for the same setup object): only the first block compiles."""
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    done = sum(json.loads(s)["trials"] for s in log.read_text().splitlines() if s.strip()) if log.exists() else 0
    seed = args.seed0 + (len(log.read_text().splitlines()) if log.exists() else 0)
    while done < args.target and (until is None or time.time() < until):
        n = min(args.block, args.target - done)
        r = run_campaign(setup, trials=n, duration=args.duration, adversaries=("max", "min", "bangbang"),
                         mismatch=args.mismatch, disturbance=args.disturbance, chunk=args.chunk, seed=seed,
                         progress=False, worst=False)
        row = {"seed": seed, "trials": r.trials, "steps": r.settings["steps"], "violations": r.violations,
               "min_h": r.min_h, "bad_outputs": r.bad_outputs, "intervention": r.intervention_fraction,
               "mean_abs_du": r.mean_abs_du, "status": r.status_counts, "wall_s": r.wall_s,
               "violations_by_adversary": r.violations_by_adversary,
               "settings": {"app": args.app, "mismatch": args.mismatch, "disturbance": args.disturbance,
                            "robust": setup.meta.get("robust"), "epsilon": args.epsilon,
                            "alpha": args.alpha, "alpha_b": args.alpha_b,
                            "filter": type(setup.filt).__name__, **r.settings}}
        with log.open("a") as fh:
            fh.write(json.dumps(row, default=float) + "\n")
        done += n
        seed += 1
        print(f"block seed {row['seed']}: {n} trials, {r.violations} violations, min h {r.min_h:.4g}, "
              f"{r.wall_s:.0f} s; {done}/{args.target}", flush=True)

if __name__ == "__main__":
    sys.exit(main())
