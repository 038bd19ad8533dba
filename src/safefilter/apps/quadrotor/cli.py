"""The quadrotor's command: safefilter quadrotor [--small] [--fov] --out DIR (Sec. VII-D runs + summary)."""

from __future__ import annotations

import argparse
import json

from ...cli_args import nonnegative_float, out_dir, positive_float, report


RUNS = ("lidar", "lidar_noperf", "fov")


def run_labels(args) -> set[str]:
    """Which runs to fly: ``--runs`` (comma list of RUNS) if given, else from --only-main / --only-fov / --fov."""
    if args.runs:
        keep = {s.strip() for s in args.runs.split(",") if s.strip()}
        if not keep or not keep <= set(RUNS):
            raise SystemExit(f"--runs {args.runs!r}: expected a comma list of {', '.join(RUNS)}")
        return keep
    if args.only_fov:
        return {"fov"}
    return ({"lidar"} if args.only_main else {"lidar", "lidar_noperf"}) | ({"fov"} if args.fov else set())


def cmd_quadrotor(args) -> int:
    """Cave exploration runs: with and without the performance filter (lidar), and restricted FOV."""
    from dataclasses import replace

    from .planner import PlannerConfig
    from .scenario import RunConfig, run, summary_text

    out = out_dir(args.out)
    base = RunConfig(small=args.small, seed=args.seed, max_time=args.max_time,
                     filter_rate=args.filter_rate if args.filter_rate else (300.0 if args.small else 100.0),
                     map_every=1 if args.small else 5, checkpoint=str(out / "progress.json"),
                     coverage_every=5.0 if args.small else 30.0, max_wall=args.max_wall,
                     planner=PlannerConfig() if args.peek is None else PlannerConfig(peek_near=args.peek))
    runs = [("lidar", base), ("lidar_noperf", replace(base, performance=False)), ("fov", replace(base, fov=True))]
    keep = run_labels(args)
    labels = [label for label, _ in runs if label in keep]
    configs = [cfg for label, cfg in runs if label in keep]
    fig_dir = out_dir(args.figures_dir) if args.figures_dir else out
    results = []
    for label, cfg in zip(labels, configs):
        r = run(cfg, progress=not args.quiet, snapshot_times=(4.0, 12.0, 25.0) if cfg.fov else ())
        results.append(r)
        (out / f"{label}.json").write_text(json.dumps({"coverage": r.coverage, **r.metrics}, indent=1))
        if args.figures:
            from .figures import run_figures

            run_figures(r, fig_dir, prefix=f"quadrotor_{'small_' if args.small else ''}{label}_")
    if args.figures:
        from .figures import backup_near_wall

        backup_near_wall(fig_dir / "quadrotor_backup_near_wall.png")
    return report(out, summary_text(results))


def _configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/quadrotor", help="output folder (default out/quadrotor)")
    p.add_argument("--small", action="store_true", help="the small CI cave (~1 minute of flight)")
    p.add_argument("--fov", action="store_true", help="also fly with the restricted-FOV depth camera")
    p.add_argument("--only-main", action="store_true", help="skip the run without the performance filter")
    p.add_argument("--only-fov", action="store_true", help="only the restricted-FOV run")
    p.add_argument("--runs", default=None,
                   help=f"comma list of runs to fly, of {','.join(RUNS)} (overrides --only-main/--only-fov/--fov)")
    p.add_argument("--max-time", type=positive_float, default=None, help="flight time limit, s")
    p.add_argument("--max-wall", type=positive_float, default=None,
                   help="wall-time limit per run, s: the flight ends there and reports as usual")
    p.add_argument("--filter-rate", type=positive_float, default=None,
                   help="safety-filter rate, Hz (default 300 small, 100 full)")
    p.add_argument("--figures", action="store_true", help="write PNG figures of each run")
    p.add_argument("--figures-dir", default=None, help="folder of the figures (default: --out)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--peek", type=nonnegative_float, default=None, metavar="M",
                   help="planner peeks within M m (PlannerConfig.peek_near, default 6; 0: no peeks; "
                        "docs/quadrotor.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_quadrotor)


def add_commands(commands) -> None:
    """The quadrotor's subcommands (App.add_commands)."""
    help = "quadrotor cave exploration (Sec. VII-D): lidar point-cloud safety sets, metrics + figures"
    commands.add_standalone("quadrotor", help, _configure)
