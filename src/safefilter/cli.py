"""`safefilter` command line: demos and the paper's figures, written to a folder."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path


# ----------------------------------------------------------------------------- argument types
# argparse `type=` functions: a bad value exits with status 2 and "argument --opt: <message>".


def _number(text: str, kind=float):
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def _argument_type(kind, ok, requirement: str, doc: str):
    """An argparse type: parse ``text`` as ``kind`` and require ``ok(value)`` ("must be <requirement>")."""
    def parse(text: str):
        v = _number(text, kind)
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text!r}")
        return v

    parse.__doc__ = doc
    return parse


positive_float = _argument_type(float, lambda v: math.isfinite(v) and v > 0, "a positive finite number",
                                "A finite number > 0.")
nonnegative_float = _argument_type(float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0",
                                   "A finite number >= 0.")
finite_float = _argument_type(float, math.isfinite, "a finite number", "Any finite number.")
unit_fraction = _argument_type(float, lambda v: 0 <= v < 1, "in [0, 1)", "A number in [0, 1).")
positive_int = _argument_type(int, lambda v: v >= 1, "a positive integer", "An integer >= 1.")
nonnegative_int = _argument_type(int, lambda v: v >= 0, "an integer >= 0", "An integer >= 0.")
grid_size = _argument_type(int, lambda v: v >= 2, "an integer >= 2 (points per axis)",
                           "Grid points per axis: an integer >= 2.")


def _check_pendulum_gain(K, text: str) -> tuple:
    """A pendulum backup gain [K1, K2]: u = -K x stabilises theta'' = theta + u iff K1 > 1 and K2 > 0."""
    if len(K) != 2 or not all(math.isfinite(k) for k in K):
        raise argparse.ArgumentTypeError(f"a pendulum gain is two finite numbers K1,K2, got {text!r}")
    if not (K[0] > 1 and K[1] > 0):
        raise argparse.ArgumentTypeError(
            f"gain {text!r} does not stabilise the upright pendulum (u = -K x needs K1 > 1 and K2 > 0)")
    return tuple(K)


def _parse_gains(text: str):
    try:
        gains = [tuple(float(v) for v in g.split(",")) for g in text.split(";") if g.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"gains must look like '1.5,1;3,3', got {text!r}") from None
    if not gains:
        raise argparse.ArgumentTypeError(f"gains must look like '1.5,1;3,3', got {text!r}")
    return [_check_pendulum_gain(K, ",".join(f"{k:g}" for k in K)) for K in gains]


def _parse_floats(text: str):
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _parse_gain(text: str) -> tuple:
    return _check_pendulum_gain(_parse_floats(text), text)


def _parse_horizons(text: str):
    hs = _parse_floats(text)
    if not hs or not all(math.isfinite(h) and h > 0 for h in hs):
        raise argparse.ArgumentTypeError(f"expected comma-separated positive horizons, e.g. '1,2,5', got {text!r}")
    return hs


def whole_steps(value: float, dt: float, what: str, dt_what: str = "--dt") -> None:
    """ArgumentTypeError unless ``value`` is a whole number (>= 1) of steps ``dt``, within 1e-9 relative."""
    steps = round(value / dt)
    if steps < 1:
        raise argparse.ArgumentTypeError(f"{what} {value:g} is shorter than one step of {dt_what} = {dt:g}")
    if abs(steps * dt - value) > 1e-9 * value:
        raise argparse.ArgumentTypeError(
            f"{what} {value:g} is not a whole number of steps of {dt_what} = {dt:g} ({value / dt:.6g} steps)")


def checked(func, parser: argparse.ArgumentParser, check):
    """``func`` run after ``check(args)``; an ArgumentTypeError from the check becomes ``parser.error``
    (usage and message on stderr, exit status 2) before any work starts."""
    def run(args):
        try:
            check(args)
        except argparse.ArgumentTypeError as e:
            parser.error(str(e))
        return func(args)

    run.__name__, run.__doc__, run.__wrapped__, run.check = func.__name__, func.__doc__, func, check
    return run


def _pendulum_check(*uses: str):
    """Cross-option check of a pendulum command: the options it uses among --horizon, --horizons
    (only with --vary horizons/both where it has --vary) and --duration are whole numbers of --dt steps."""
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


def _out(path: str) -> Path:
    p = Path(path).resolve()
    p.mkdir(parents=True, exist_ok=True)
    return p


def _report(out: Path, text: str) -> int:
    """Write summary.txt next to the figures and print it."""
    text = text.rstrip("\n") + "\n"
    (out / "summary.txt").write_text(text)
    print(text)
    return 0


def _pendulum_sbi(args, out: Path, lines: list[str]):
    from .apps import pendulum as pd

    if args.vary in ("gains", "both"):
        cases = [(f"K={list(K)}", pd.make(K), args.horizon) for K in args.gains]
        areas = pd.figure_sbi(cases, out / "fig3_sbi_gains.png", f"SBI for several gains, T = {args.horizon:g}",
                              args.dt, args.grid)
        lines.append(f"Fig. 3 (T = {args.horizon:g}, dt = {args.dt:g}, grid {args.grid}^2): {out / 'fig3_sbi_gains.png'}")
        lines += [f"  SBI area {k}: {100 * v:.2f}% of the safety box" for k, v in areas.items()]
    if args.vary in ("horizons", "both"):
        p = pd.make(args.K)
        cases = [(f"T={T:g}", p, T) for T in args.horizons]
        areas = pd.figure_sbi(cases, out / "fig4_sbi_horizons.png", f"SBI for several horizons, K = {list(args.K)}",
                              args.dt, args.grid)
        lines.append(f"Fig. 4 (K = {list(args.K)}, dt = {args.dt:g}, grid {args.grid}^2): {out / 'fig4_sbi_horizons.png'}")
        lines += [f"  SBI area {k}: {100 * v:.2f}% of the safety box" for k, v in areas.items()]


def _pendulum_sim(args, out: Path, lines: list[str]):
    import numpy as np

    from .apps import pendulum as pd

    p = pd.make(args.K)
    runs = pd.figure_trajectories(p, out / "fig5_trajectories.png", args.horizon, args.dt, args.duration)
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


def _pendulum_header(lines: list[str], args):
    from .apps import pendulum as pd

    p = pd.make(args.K)
    f = p.filter(args.horizon, args.dt)
    lines.append(f"pendulum: theta'' = sin(theta) + u, |u| <= {pd.U_MAX}; safety box |theta|, |theta_dot| <= pi")
    lines.append(f"backup: u_b = sat(-K x), K = {list(args.K)}; {p.report}")
    lines.append(str(f.margins))


def cmd_demo(args) -> int:
    out = _out(args.out)
    print(f"safefilter demo pendulum -> {out}", flush=True)
    t0 = time.time()
    lines: list[str] = []
    _pendulum_header(lines, args)
    args.vary = "both"
    _pendulum_sbi(args, out, lines)
    _pendulum_sim(args, out, lines)
    lines.append(f"total time {time.time() - t0:.1f} s")
    lines.append(f"figures and summary.txt written to {out}")
    return _report(out, "\n".join(lines))


def cmd_finite_time(args) -> int:
    """Figs. 6 and 7 (Sec. IV-D): SBI vs safe backward reachable set; trajectories to both sides."""
    import numpy as np

    from .apps import pendulum as pd

    out = _out(args.out)
    p = pd.make_finite_time()
    d = pd.figure6(p, out / "fig6_sbi_vs_sbrs.png", args.horizon, args.dt, args.grid)
    runs = pd.figure7(p, out / "fig7_finite_time_trajectories.png", args.horizon, args.dt, args.duration)
    lines = [f"Fig. 6 (T = {args.horizon:g}, grid {d['grid']} over {d['domain']}): {out / 'fig6_sbi_vs_sbrs.png'}",
             f"  safe backward reachable set: {100 * d['sbrs_fraction']:.1f}% of the grid; "
             f"SBI of Sec. III: {100 * d['sbi_fraction']:.2f}%",
             f"Fig. 7: {out / 'fig7_finite_time_trajectories.png'}"]
    for r in runs:
        hb = 0.05**2 - (r.x[:, 0] - np.pi / 2) ** 2 >= 0
        k = int(np.argmax(hb)) if hb.any() else len(hb)
        before = r.x[:k + 1]
        lines.append(f"  theta0 = {r.x[0, 0]:+.2f}: {'reached the hard stop at t = %.2f s' % r.t[k] if hb.any() else 'stayed'}"
                     f"; min theta before = {before[:, 0].min():+.4f} (limit -pi/2 = {-np.pi / 2:+.4f}), "
                     f"max |theta_dot| = {np.abs(before[:, 1]).max():.3f} (limit {np.pi / 3:.3f})")
    return _report(out, "\n".join(lines))


def cmd_segway(args) -> int:
    """Fig. 13 (Sec. VII-A): Segway tracking commanded positions, with and without the filter."""
    from .apps import segway

    out = _out(args.out)
    d = segway.figure13(out)
    return _report(out, segway.summary_text(d))


def cmd_optimal(args) -> int:
    """Fig. 8 (Sec. V): the backup OCP (39) over a grid, the MLP backup law, SBIs of both."""
    from .apps import pendulum_optimal as po

    out = _out(args.out)
    s = po.demo(out, grid=args.grid, full=args.full, backend=args.backend, workers=args.workers)
    return _report(out, po.summary_text(s))


def cmd_blend(args) -> int:
    """Figs. 9 and 10 (Sec. VI): the scalable blending filter with the ramp and damped switching."""
    from .apps import pendulum_blending as pb

    out = _out(args.out)
    p9, s9 = pb.figure9(out, args.K, args.horizon, args.dt, args.duration)
    p10, s10 = pb.figure10(out, args.K, args.horizon, args.dt, args.duration)
    text = (f"Fig. 9 (ramp (46), scale = {pb.SCALE} rad, scale_b = {pb.SCALE_B_FRACTION} x backup level): {p9}\n"
            f"  {s9}\nFig. 10 (ramp vs damped, zeta = {pb.ZETA} s): {p10}\n  {s10}\n")
    return _report(out, text)


def _print_lines(experiment, args) -> int:
    """Run one pendulum experiment that appends summary lines, and print them."""
    lines: list[str] = []
    experiment(args, _out(args.out), lines)
    print("\n".join(lines))
    return 0


def cmd_sbi(args) -> int:
    return _print_lines(_pendulum_sbi, args)


def cmd_sim(args) -> int:
    return _print_lines(_pendulum_sim, args)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="safefilter", description="Backup-set safety filters: demos and figures.")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p, out_default):
        p.add_argument("app", choices=["pendulum"], help="application")
        p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
        p.add_argument("--K", type=_parse_gain, default=(3.0, 3.0), help="backup gain, e.g. 3,3")
        p.add_argument("--horizon", type=positive_float, default=5.0, help="backup horizon T [s] (default 5)")
        p.add_argument("--dt", type=positive_float, default=0.01, help="rollout step [s] (default 0.01)")
        p.add_argument("--grid", type=grid_size, default=200, help="SBI grid points per axis (default 200)")
        p.add_argument("--gains", type=_parse_gains, default=[(1.5, 1.0), (2.0, 2.0), (3.0, 3.0), (8.0, 6.0)],
                       help="gains for Fig. 3, e.g. '1.5,1;3,3'")
        p.add_argument("--horizons", type=_parse_horizons, default=[1.0, 2.0, 3.0, 5.0], help="horizons for Fig. 4")
        p.add_argument("--duration", type=positive_float, default=10.0, help="simulated time for Fig. 5 [s]")

    p = sub.add_parser("demo", help="main demo: Figs. 3-5 and a summary")
    common(p, "out/demo")
    p.set_defaults(func=checked(cmd_demo, p, _pendulum_check("horizon", "horizons", "duration")))
    p = sub.add_parser("sbi", help="safe backward images (Fig. 3: --vary gains, Fig. 4: --vary horizons)")
    common(p, "out/sbi")
    p.add_argument("--vary", choices=["gains", "horizons", "both"], default="both")
    p.set_defaults(func=checked(cmd_sbi, p, _pendulum_check("horizon", "horizons")))
    p = sub.add_parser("sim", help="closed-loop trajectories under the implicit filter (Fig. 5)")
    common(p, "out/sim")
    p.set_defaults(func=checked(cmd_sim, p, _pendulum_check("horizon", "duration")))
    p = sub.add_parser("finite-time", help="finite-time safety (Sec. IV-D): Figs. 6 and 7")
    common(p, "out/finite_time")
    p.set_defaults(func=checked(cmd_finite_time, p, _pendulum_check("horizon", "duration")),
                   horizon=11.0, duration=12.0)
    p = sub.add_parser("blend", help="scalable blending filter (Sec. VI): Figs. 9 and 10")
    common(p, "out/blend")
    p.set_defaults(func=checked(cmd_blend, p, _pendulum_check("horizon", "duration")))
    p = sub.add_parser("segway", help="Segway (Sec. VII-A): Fig. 13 with and without the filter")
    p.add_argument("--out", default="out/segway", help="output folder (default out/segway)")
    p.set_defaults(func=cmd_segway)
    p = sub.add_parser("optimal", help="optimal backup laws (Sec. V): backup OCP on a grid, MLP backup, Fig. 8")
    p.add_argument("app", choices=["pendulum"], help="application")
    p.add_argument("--out", default="out/optimal", help="output folder (default out/optimal; OCP cache in OUT/ocp_cache)")
    p.add_argument("--grid", type=grid_size, default=30, help="OCP grid points per axis (default 30)")
    p.add_argument("--full", action="store_true", help="the paper's 200 x 200 OCP grid (overrides --grid)")
    p.add_argument("--backend", choices=["process", "ray", "serial"], default="process",
                   help="where the OCPs run (default: a local process pool)")
    p.add_argument("--workers", type=positive_int, default=None, help="process-pool size (default: all cores)")
    p.set_defaults(func=cmd_optimal)
    from .verify.cli import add_parser as add_verify_parser

    add_verify_parser(sub)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
