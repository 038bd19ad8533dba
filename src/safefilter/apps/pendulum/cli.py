"""The pendulum's commands: safefilter demo|sbi|sim|finite-time|blend|optimal pendulum."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from ...cli_args import (checked, grid_size, out_dir, parse_floats, positive_float, positive_int, report,
                         whole_steps)


# ----------------------------------------------------------------------------- argument types


def _check_gain(K, text: str) -> tuple:
    """A pendulum backup gain [K1, K2]: u = -K x stabilises theta'' = theta + u iff K1 > 1 and K2 > 0."""
    if len(K) != 2 or not all(math.isfinite(k) for k in K):
        raise argparse.ArgumentTypeError(f"a pendulum gain is two finite numbers K1,K2, got {text!r}")
    if not (K[0] > 1 and K[1] > 0):
        raise argparse.ArgumentTypeError(
            f"gain {text!r} does not stabilise the upright pendulum (u = -K x needs K1 > 1 and K2 > 0)")
    return tuple(K)


def parse_gains(text: str) -> list[tuple]:
    """Gains separated by ';', e.g. '1.5,1;3,3'."""
    try:
        gains = [tuple(float(v) for v in g.split(",")) for g in text.split(";") if g.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"gains must look like '1.5,1;3,3', got {text!r}") from None
    if not gains:
        raise argparse.ArgumentTypeError(f"gains must look like '1.5,1;3,3', got {text!r}")
    return [_check_gain(K, ",".join(f"{k:g}" for k in K)) for K in gains]


def parse_gain(text: str) -> tuple:
    """One stabilising gain K1,K2."""
    return _check_gain(parse_floats(text), text)


def parse_horizons(text: str) -> list[float]:
    """Comma-separated positive horizons."""
    hs = parse_floats(text)
    if not hs or not all(math.isfinite(h) and h > 0 for h in hs):
        raise argparse.ArgumentTypeError(f"expected comma-separated positive horizons, e.g. '1,2,5', got {text!r}")
    return hs


def steps_check(*uses: str):
    """Cross-option check: the options among --horizon, --horizons (only with --vary horizons/both where
    the command has --vary) and --duration that the command uses are whole numbers of --dt steps."""
    def check(args) -> None:
        vary = getattr(args, "vary", "both")
        if "horizon" in uses and vary in ("gains", "both"):
            whole_steps(args.horizon, args.dt, "--horizon")
        if "horizons" in uses and vary in ("horizons", "both"):
            for T in args.horizons:
                whole_steps(T, args.dt, "--horizons entry")
        if "duration" in uses:
            whole_steps(args.duration, args.dt, "--duration")

    return check


def common_options(p: argparse.ArgumentParser, out_default: str) -> None:
    """Options shared by the figure commands."""
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    p.add_argument("--K", type=parse_gain, default=(3.0, 3.0), help="backup gain, e.g. 3,3")
    p.add_argument("--horizon", type=positive_float, default=5.0, help="backup horizon T [s] (default 5)")
    p.add_argument("--dt", type=positive_float, default=0.01, help="rollout step [s] (default 0.01)")
    p.add_argument("--grid", type=grid_size, default=200, help="SBI grid points per axis (default 200)")
    p.add_argument("--gains", type=parse_gains, default=[(1.5, 1.0), (2.0, 2.0), (3.0, 3.0), (8.0, 6.0)],
                   help="gains for Fig. 3, e.g. '1.5,1;3,3'")
    p.add_argument("--horizons", type=parse_horizons, default=[1.0, 2.0, 3.0, 5.0], help="horizons for Fig. 4")
    p.add_argument("--duration", type=positive_float, default=10.0, help="simulated time for Fig. 5 [s]")


# ----------------------------------------------------------------------------- experiments


def _sbi(args, out: Path, lines: list[str]) -> None:
    from .figures import figure_sbi, figure_sbi_gains
    from .model import make

    if args.vary in ("gains", "both"):
        own, common, levels = figure_sbi_gains(args.gains, out / "fig3_sbi_gains.png", args.horizon, args.dt,
                                               args.grid)
        lines.append(f"Fig. 3 (T = {args.horizon:g}, dt = {args.dt:g}, grid {args.grid}^2): {out / 'fig3_sbi_gains.png'}")
        lines.append("  (a) each gain with its own Lyapunov backup set (areas shrink with the gain):")
        lines += [f"    SBI area {k}: {100 * v:.2f}% of the safety box" for k, v in own.items()]
        lines.append(f"  (b) one common backup set, invariant for every gain (level {min(levels):.4g} of the first "
                     f"gain's V; verified levels {[round(v, 4) for v in levels]}):")
        lines += [f"    SBI area {k}: {100 * v:.2f}% of the safety box" for k, v in common.items()]
    if args.vary in ("horizons", "both"):
        p = make(args.K)
        cases = [(f"T={T:g}", p, T) for T in args.horizons]
        areas = figure_sbi(cases, out / "fig4_sbi_horizons.png", f"Fig. 4: SBI for several horizons, K = {list(args.K)}",
                           args.dt, args.grid)
        lines.append(f"Fig. 4 (K = {list(args.K)}, dt = {args.dt:g}, grid {args.grid}^2): {out / 'fig4_sbi_horizons.png'}")
        lines += [f"  SBI area {k}: {100 * v:.2f}% of the safety box" for k, v in areas.items()]


def _sim(args, out: Path, lines: list[str]) -> None:
    import numpy as np

    from .figures import figure_trajectories
    from .model import make

    p = make(args.K)
    runs = figure_trajectories(p, out / "fig5_trajectories.png", args.horizon, args.dt, args.duration)
    worst = min(float(np.min(np.concatenate([r.x - p.safety.lower, p.safety.upper - r.x], 1))) for r in runs)
    counts: dict[str, int] = {}
    for r in runs:
        for k, v in r.status_counts().items():
            counts[k] = counts.get(k, 0) + v
    mean_u = float(np.mean([np.mean(np.abs(r.u)) for r in runs]))
    lines.append(f"Fig. 5 (u_des = 0, T = {args.horizon:g}, K = {list(args.K)}, {len(runs)} runs of "
                 f"{args.duration:g} s): {out / 'fig5_trajectories.png'}")
    lines.append(f"  initial angles: {[round(float(r.x[0, 0]), 3) for r in runs]}")
    lines.append(f"  min distance to the safety-box boundary over all runs: {worst:.4f} (>= 0 means safe)")
    lines.append(f"  mean |u_act| = {mean_u:.3f}; filter status counts: {counts}")


def _header(lines: list[str], args) -> None:
    from .model import U_MAX, make

    p = make(args.K)
    f = p.filter(args.horizon, args.dt)
    lines.append(f"pendulum: theta'' = sin(theta) + u, |u| <= {U_MAX}; safety box |theta|, |theta_dot| <= pi")
    lines.append(f"backup: u_b = sat(-K x), K = {list(args.K)}; {p.report}")
    lines.append(str(f.margins))


def _print_lines(experiment, args) -> int:
    """Run one experiment that appends summary lines, and print them."""
    lines: list[str] = []
    experiment(args, out_dir(args.out), lines)
    print("\n".join(lines))
    return 0


# ----------------------------------------------------------------------------- commands


def cmd_demo(args) -> int:
    """Figs. 3-5 and a summary."""
    out = out_dir(args.out)
    print(f"safefilter demo pendulum -> {out}", flush=True)
    t0 = time.time()
    lines: list[str] = []
    _header(lines, args)
    args.vary = "both"
    _sbi(args, out, lines)
    _sim(args, out, lines)
    lines.append(f"total time {time.time() - t0:.1f} s")
    lines.append(f"figures and summary.txt written to {out}")
    return report(out, "\n".join(lines))


def cmd_sbi(args) -> int:
    """Fig. 3 (--vary gains) and Fig. 4 (--vary horizons)."""
    return _print_lines(_sbi, args)


def cmd_sim(args) -> int:
    """Fig. 5: closed loops under the implicit filter."""
    return _print_lines(_sim, args)


def cmd_finite_time(args) -> int:
    """Figs. 6 and 7 (Sec. IV-D): SBI vs safe backward reachable set; trajectories to both sides."""
    import numpy as np

    from .finite_time import figure6, figure7, make_finite_time

    out = out_dir(args.out)
    p = make_finite_time()
    d = figure6(p, out / "fig6_sbi_vs_sbrs.png", args.horizon, args.dt, args.grid)
    runs = figure7(p, out / "fig7_finite_time_trajectories.png", args.horizon, args.dt, args.duration)
    lines = [f"Fig. 6 (T = {args.horizon:g}, grid {d['grid']} over {d['domain']}): {out / 'fig6_sbi_vs_sbrs.png'}",
             f"  safe backward reachable set: {100 * d['sbrs_fraction']:.1f}% of the grid "
             f"({100 * d['sbrs_fraction_left_of_stop']:.2f}% of the states left of the hard stop); "
             f"SBI of Sec. III: {100 * d['sbi_fraction']:.2f}%",
             f"Fig. 7: {out / 'fig7_finite_time_trajectories.png'}"]
    for r in runs:
        hb = 0.05**2 - (r.x[:, 0] - np.pi / 2) ** 2 >= 0
        k = int(np.argmax(hb)) if hb.any() else len(hb)
        before = r.x[:k + 1]
        lines.append(f"  theta0 = {r.x[0, 0]:+.2f}: {'reached the hard stop at t = %.2f s' % r.t[k] if hb.any() else 'stayed'}"
                     f"; min theta before = {before[:, 0].min():+.4f} (limit -pi/2 = {-np.pi / 2:+.4f}), "
                     f"max |theta_dot| = {np.abs(before[:, 1]).max():.3f} (limit {np.pi / 3:.3f})")
    return report(out, "\n".join(lines))


def cmd_blend(args) -> int:
    """Figs. 9 and 10 (Sec. VI): the scalable blending filter with the ramp and damped switching."""
    from .blending import SCALE, SCALE_B_FRACTION, ZETA, figure9, figure10

    out = out_dir(args.out)
    p9, s9 = figure9(out, args.K, args.horizon, args.dt, args.duration)
    p10, s10 = figure10(out, args.K, args.horizon, args.dt, args.duration)
    text = (f"Fig. 9 (ramp (46), scale = {SCALE} rad, scale_b = {SCALE_B_FRACTION} x backup level): {p9}\n"
            f"  {s9}\nFig. 10 (ramp vs damped, zeta = {ZETA} s): {p10}\n  {s10}\n")
    return report(out, text)


def cmd_optimal(args) -> int:
    """Fig. 8 (Sec. V): the backup OCP (39) over a grid, the MLP backup law, SBIs of both."""
    from .optimal import demo, summary_text

    out = out_dir(args.out)
    s = demo(out, grid=args.grid, full=args.full, backend=args.backend, workers=args.workers)
    return report(out, summary_text(s))


# ----------------------------------------------------------------------------- registration


def _figure_command(func, out_default: str, uses: tuple, vary: bool = False, **defaults):
    """configure(parser) for a figure command with the common options."""
    def configure(p: argparse.ArgumentParser) -> None:
        common_options(p, out_default)
        if vary:
            p.add_argument("--vary", choices=["gains", "horizons", "both"], default="both")
        p.set_defaults(func=checked(func, p, steps_check(*uses)), **defaults)

    return configure


def _configure_optimal(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/optimal", help="output folder (default out/optimal; OCP cache in OUT/ocp_cache)")
    p.add_argument("--grid", type=grid_size, default=30, help="OCP grid points per axis (default 30)")
    p.add_argument("--full", action="store_true", help="the paper's 200 x 200 OCP grid (overrides --grid)")
    p.add_argument("--backend", choices=["process", "ray", "serial"], default="process",
                   help="where the OCPs run (default: a local process pool)")
    p.add_argument("--workers", type=positive_int, default=None, help="process-pool size (default: all cores)")
    p.set_defaults(func=cmd_optimal)


def add_commands(commands) -> None:
    """The pendulum's subcommands (App.add_commands)."""
    commands.add("demo", "main demo: Figs. 3-5 and a summary",
                 _figure_command(cmd_demo, "out/demo", ("horizon", "horizons", "duration")))
    commands.add("sbi", "safe backward images (Fig. 3: --vary gains, Fig. 4: --vary horizons)",
                 _figure_command(cmd_sbi, "out/sbi", ("horizon", "horizons"), vary=True))
    commands.add("sim", "closed-loop trajectories under the implicit filter (Fig. 5)",
                 _figure_command(cmd_sim, "out/sim", ("horizon", "duration")))
    commands.add("finite-time", "finite-time safety (Sec. IV-D): Figs. 6 and 7",
                 _figure_command(cmd_finite_time, "out/finite_time", ("horizon", "duration"),
                                 horizon=11.0, duration=12.0))
    commands.add("blend", "scalable blending filter (Sec. VI): Figs. 9 and 10",
                 _figure_command(cmd_blend, "out/blend", ("horizon", "duration")))
    commands.add("optimal", "optimal backup laws (Sec. V): backup OCP on a grid, MLP backup, Fig. 8",
                 _configure_optimal)
