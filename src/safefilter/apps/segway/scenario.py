"""The Segway scenario of Fig. 13 (Sec. VII-A): a nominal LQR tracking commanded positions,
simulated with and without the implicit filter."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import PUBLISHED_K, U_MAX, Segway, make


#: Commanded positions (t_start s, p_ref m): inside (0.5), outside (1.5), inside (-0.5), then outside and
#: aggressive (-3: a 2.5 m step saturates the nominal LQR long enough that, unfiltered, the Segway falls).
SCHEDULE = ((0.0, 0.0), (2.0, 0.5), (7.0, 1.5), (13.0, -0.5), (19.0, -3.0))
DURATION = 26.0
FELL = np.pi / 2  # |psi - psi_eq| beyond this: fallen over


@dataclass(frozen=True)
class Tracker:
    """Nominal LQR tracking a piecewise-constant position: u_des = clip(-K (x - [p_ref(t), 0, psi_eq, 0]))."""

    K: np.ndarray  # (1, 4)
    x_eq: np.ndarray
    schedule: tuple  # ((t_start, p_ref), ...), t_start increasing, first 0
    u_max: float = U_MAX

    def p_ref(self, t):
        ts = np.array([s[0] for s in self.schedule])
        ps = np.array([s[1] for s in self.schedule])
        return ps[np.clip(np.searchsorted(ts, np.asarray(t) + 1e-9, side="right") - 1, 0, None)]

    def __call__(self, t, x):
        ref = self.x_eq.copy()
        ref[0] = self.p_ref(t)
        u = -self.K @ (np.asarray(x) - ref)
        return np.clip(u, -self.u_max, self.u_max)


def nominal(seg: Segway, schedule=SCHEDULE, K=None) -> Tracker:
    """The nominal controller: default gain the published K_b (more aggressive than the backup law)."""
    K = -np.asarray(PUBLISHED_K, float)[None, :] if K is None else np.atleast_2d(np.asarray(K, float))
    return Tracker(K, seg.x_eq, tuple((float(t), float(p)) for t, p in schedule), float(seg.system.u_max[0]))


def random_schedule(seed: int, duration: float, hold=(1.0, 4.0), p_range=(-2.5, 2.5)) -> tuple:
    """A random piecewise-constant command (hold times and positions uniform)."""
    rng = np.random.default_rng(seed)
    t, out = 0.0, []
    while t < duration:
        out.append((t, float(rng.uniform(*p_range))))
        t += float(rng.uniform(*hold))
    return tuple(out)


def fall_index(seg: Segway, x: np.ndarray) -> int | None:
    """First sample with |psi - psi_eq| > pi/2, or None."""
    bad = np.nonzero(np.abs(x[:, 2] - seg.psi_eq) > FELL)[0]
    return int(bad[0]) if bad.size else None


def run(seg: Segway, filt=None, schedule=SCHEDULE, duration: float = DURATION, dt: float = 0.01,
        substeps: int = 4, x0=None, K_nom=None):
    """Simulate the tracking scenario; filt = None: the nominal LQR alone (clipped to |u| <= 20)."""
    from ...sim import simulate

    tr = nominal(seg, schedule, K_nom)
    x0 = seg.x_eq if x0 is None else np.asarray(x0, float)
    return simulate(seg.system, filt, x0, duration, dt, nominal=tr, substeps=substeps), tr


def summarize_run(seg: Segway, res, tr: Tracker, settle: float = 4.0) -> dict:
    """Extremes, safety violation, fall and tracking error of one run (statistics up to a fall)."""
    x, t = res.x, res.t
    k_fall = fall_index(seg, x)
    end = len(t) if k_fall is None else k_fall + 1
    xs = x[:end]
    lo, hi = seg.safety.lower, seg.safety.upper
    viol_p = max(float(np.max(lo[0] - xs[:, 0])), float(np.max(xs[:, 0] - hi[0])))  # m
    viol_psi = max(float(np.max(lo[2] - xs[:, 2])), float(np.max(xs[:, 2] - hi[2])))  # rad
    viol = max(viol_p, viol_psi)
    # tracking error where the command is inside the safety set, `settle` s after each command change
    ts = np.array([s[0] for s in tr.schedule])
    pr = tr.p_ref(t[:end])
    since = t[:end] - ts[np.searchsorted(ts, t[:end] + 1e-9, side="right") - 1]
    sel = (np.abs(pr) <= hi[0]) & (since >= settle)
    err = np.abs(xs[:, 0] - pr)[sel]
    d = {
        "p_min": float(xs[:, 0].min()), "p_max": float(xs[:, 0].max()),
        "psi_min": float(xs[:, 2].min()), "psi_max": float(xs[:, 2].max()),
        # largest distance outside the box per coordinate (negative: closest approach from inside)
        "max_violation_p_m": viol_p, "max_violation_psi_rad": viol_psi,
        "max_violation": viol, "left_safety_set": bool(viol > 1e-6),
        "fell": k_fall is not None, "fall_time": None if k_fall is None else float(t[k_fall]),
        "tracking_err_inside_rms": float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan"),
        "tracking_err_inside_max": float(err.max()) if err.size else float("nan"),
        "u_abs_max": float(np.abs(res.u[:max(end - 1, 1)]).max()),
        "v_abs_max": float(np.abs(xs[:, 1]).max()), "psi_dot_abs_max": float(np.abs(xs[:, 3]).max()),
        # the Theorem 1 margin was sampled on seg.domain: did the run stay in it?
        "inside_domain": bool(np.all((xs >= seg.domain[0] - 1e-9) & (xs <= seg.domain[1] + 1e-9))),
    }
    if res.info is not None:
        d["status_counts"] = res.status_counts()
        d["h_min_min"] = float(np.min(res.info.h_min))
    return d


def input_metrics(seg: Segway, res, tr: Tracker, step=(2.0, 7.0)) -> dict:
    """What a reader sees in Fig. 13's input panel: fallbacks, total variation of u (A), the closest
    approach to the box per coordinate, and the mean |u - u_des| during the step to p_ref = 0.5 m
    (``step``: that command's interval, a target inside the set)."""
    d = summarize_run(seg, res, tr)
    u, t = res.u[:, 0], res.t[:-1]
    st = np.zeros(len(t), int) if res.info is None else np.asarray(res.info.status).reshape(-1)
    sel = (t >= step[0]) & (t < step[1])
    counts = res.status_counts()
    return {
        "steps": int(len(t)), "ok": int(np.sum(st == 0)),
        "fallbacks": int(np.sum(st >= 2)),  # FALLBACK_* (u_b or a verified input): the QP was empty
        "fallback_rate": float(np.mean(st >= 2)), "relaxed": int(np.sum(st == 1)), "status_counts": counts,
        "total_variation_A": float(np.sum(np.abs(np.diff(u)))),
        "min_distance_p_m": -d["max_violation_p_m"], "min_distance_psi_rad": -d["max_violation_psi_rad"],
        "mean_change_in_step_A": float(np.mean(np.abs(res.u[sel, 0] - res.u_des[sel, 0]))),
        "tracking_err_inside_rms": d["tracking_err_inside_rms"], "fell": d["fell"],
    }


def blending_filter(seg: Segway, horizon: float = 1.0, dt: float = 0.01, switching="ramp6", **kw):
    """The blending filter (Sec. VI) on the Segway, the smooth comparison of Fig. 13: h in m / rad
    (scale 1), the terminal term on half the backup level (scale_b), as the pendulum's Fig. 9."""
    from ...filters.blending import BlendingFilter

    kw = {"scale": 1.0, "scale_b": 0.5 * seg.backup_set.level, "domain": seg.domain} | kw
    return BlendingFilter(seg.system, seg.safety, seg.backup, seg.backup_set, horizon, dt, switching=switching, **kw)


#: Filter formulations compared on Fig. 13's run (docs/segway.md, "Fallbacks at the boundary"): name ->
#: (kind, keyword arguments of Segway.filter / blending_filter). "default" is Segway.filter's default.
FORMULATIONS = {
    "default (alpha = 3, alpha_b = 0.25)": ("qp", {}),
    "default, T = 0.5 s": ("qp", {"horizon": 0.5}),
    "default, verified fallback": ("qp", {"fallback": "verified"}),
    "paper rows, alpha = 1": ("qp", {"initial_rows": "paper", "alpha": 1.0, "alpha_b": 1.0}),
    "shifted rows, alpha = 1": ("qp", {"alpha": 1.0, "alpha_b": 1.0}),
    "shifted rows, alpha = 1, verified fallback": ("qp", {"alpha": 1.0, "alpha_b": 1.0, "fallback": "verified"}),
    "shifted rows, alpha = 1, T = 0.5 s": ("qp", {"alpha": 1.0, "alpha_b": 1.0, "horizon": 0.5}),
    "shifted rows, alpha = 10, alpha_b = 1": ("qp", {"alpha": 10.0, "alpha_b": 1.0}),
    "shifted rows, alpha = 1, alpha_b = 0.3": ("qp", {"alpha": 1.0, "alpha_b": 0.3}),
    "shifted rows, alpha = 3, alpha_b = 1": ("qp", {"alpha": 3.0, "alpha_b": 1.0}),
    "shifted rows, alpha = 3, alpha_b = 0.3": ("qp", {"alpha": 3.0, "alpha_b": 0.3}),
    "shifted rows, alpha = 3, alpha_b = 0.1": ("qp", {"alpha": 3.0, "alpha_b": 0.1}),
    "shifted rows, alpha = 1, relaxed (M = 1e4)": ("qp", {"alpha": 1.0, "alpha_b": 1.0, "relax": 1e4}),
    "blending ramp (46)": ("blend", {}),
}


def compare_formulations(seg: Segway | None = None, names=None, horizon: float = 1.0, dt: float = 0.01,
                         progress: bool = False, formulations: dict | None = None) -> dict:
    """input_metrics of Fig. 13's run for each of ``formulations`` (default FORMULATIONS; same format:
    name -> (kind, keyword arguments)), or the subset ``names``; same commands for all."""
    seg = make() if seg is None else seg
    forms = FORMULATIONS if formulations is None else formulations
    out = {}
    names = list(forms) if names is None else list(names)
    it = names
    if progress:
        from tqdm import tqdm

        it = tqdm(names, desc="Fig. 13 formulations", unit="run")
    for name in it:
        kind, kw = forms[name]
        kw = dict(kw)
        T = kw.pop("horizon", horizon)
        filt = blending_filter(seg, T, dt, **kw) if kind == "blend" else seg.filter(T, dt, **kw)
        res, tr = run(seg, filt)
        out[name] = input_metrics(seg, res, tr) | {"horizon": T}
    return out


def comparison_text(table: dict) -> str:
    """One line per formulation of compare_formulations()."""
    lines = ["  formulation: fallbacks of steps, total variation of u, closest approach p / psi, "
             "mean |u - u_des| in the step to 0.5 m"]
    for name, m in table.items():
        lines.append(f"  {name}: {m['fallbacks']} of {m['steps']} ({100 * m['fallback_rate']:.1f} %"
                     + (f"; {m['relaxed']} relaxed" if m["relaxed"] else "") + "), "
                     f"TV {m['total_variation_A']:.0f} A, {m['min_distance_p_m']:.3f} m / "
                     f"{m['min_distance_psi_rad']:.3f} rad, {m['mean_change_in_step_A']:.2f} A"
                     + (" (fell)" if m["fell"] else ""))
    return "\n".join(lines)


def figure13(out_dir, seg: Segway | None = None, schedule=SCHEDULE, duration: float = DURATION,
             horizon: float = 1.0, dt: float = 0.01, substeps: int = 4) -> dict:
    """Fig. 13: position, pitch and input vs time with and without the filter; writes fig13_segway.png."""
    import time
    from pathlib import Path

    from ... import plot

    seg = make() if seg is None else seg
    filt = seg.filter(horizon, dt)
    r0, tr = run(seg, None, schedule, duration, dt, substeps)
    t0 = time.perf_counter()
    r1, _ = run(seg, filt, schedule, duration, dt, substeps)
    wall = time.perf_counter() - t0
    rb, _ = run(seg, blending_filter(seg, horizon, dt), schedule, duration, dt, substeps)
    d = {"without_filter": summarize_run(seg, r0, tr), "with_filter": summarize_run(seg, r1, tr),
         "input_with_filter": input_metrics(seg, r1, tr), "input_blending": input_metrics(seg, rb, tr)}
    d["setup"] = {
        "psi_eq": seg.psi_eq, "backup_K": (-seg.K[0]).tolist(), "nominal_K": (-tr.K[0]).tolist(),
        "backup_set_level": float(seg.backup_set.level), "backup_set_verified": bool(seg.report.verified),
        "epsilon": np.asarray(filt.epsilon).tolist(), "alpha": float(filt.alpha(1.0)),
        "alpha_b": float(filt.alpha_b(1.0)), "horizon": horizon, "dt": dt, "substeps": substeps,
        "schedule": [list(s) for s in schedule], "duration": duration,
        "filtered_run_wall_s": wall, "filtered_run_us_per_step": 1e6 * wall / (len(r1.t) - 1),
    }

    fig, axs = plot.figure(nrows=3, sharex=True, figsize=(8.0, 8.0))
    k0 = fall_index(seg, r0.x)
    e0 = len(r0.t) if k0 is None else k0 + 1
    lbl0 = "without filter" + ("" if k0 is None else f" (falls at t = {r0.t[k0]:.2f} s)")
    c0, c1 = "tab:red", "tab:blue"
    ax = axs[0]
    ax.step(r1.t, tr.p_ref(r1.t), where="post", color="0.5", lw=1.2, label="commanded $p_{ref}$")
    ax.plot(r0.t[:e0], r0.x[:e0, 0], color=c0, label=lbl0)
    ax.plot(r1.t, r1.x[:, 0], color=c1, label="with implicit filter")
    for b in (seg.safety.lower[0], seg.safety.upper[0]):
        ax.axhline(b, color="k", ls="--", lw=1.0)
    ax.set_ylabel("position p [m]")
    ax.legend(loc="lower left", fontsize=8)
    ax = axs[1]
    ax.plot(r0.t[:e0], r0.x[:e0, 2], color=c0)
    if k0 is not None:
        ax.plot(r0.t[k0], r0.x[k0, 2], "x", color=c0, ms=8, label=r"fallen: $|\psi - \psi_{eq}| > \pi/2$")
    ax.plot(r1.t, r1.x[:, 2], color=c1)
    for b in (seg.safety.lower[2], seg.safety.upper[2]):
        ax.axhline(b, color="k", ls="--", lw=1.0, label=None)
    ax.axhline(seg.psi_eq, color="0.5", ls=":", lw=1.0, label=r"$\psi_{eq}$")
    ax.set_ylim(min(-1.0, seg.psi_eq - FELL - 0.2), 1.0)
    ax.set_ylabel(r"pitch $\psi$ [rad]")
    ax.legend(loc="lower left", fontsize=8)
    ax = axs[2]
    ax.plot(r0.t[:e0 - 1], r0.u[:e0 - 1, 0], color=c0, lw=0.8, label="$u$ (without filter)")
    ax.plot(r1.t[:-1], r1.u_des[:, 0], color=c1, lw=0.6, alpha=0.35, label="$u_{des}$ (with filter)")
    ax.plot(r1.t[:-1], r1.u[:, 0], color=c1, lw=0.8, label="$u_{act}$ (with filter)")
    for b in (seg.system.u_min[0], seg.system.u_max[0]):
        ax.axhline(b, color="k", ls="--", lw=1.0)
    ax.set_ylabel("input u [A]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="lower left", fontsize=8)
    if k0 is not None:
        for ax in axs:
            ax.axvline(r0.t[k0], color=c0, ls=":", lw=1.0)
    axs[0].set_title(f"Segway, implicit filter T = {horizon:g} s, dt = {dt:g} s (dashed: safety set / input bounds)")
    path = plot.save(fig, Path(out_dir) / "fig13_segway.png")
    d["figure"] = str(path)
    return d


def summary_text(d: dict) -> str:
    """Human-readable summary of figure13()'s dict."""
    s = d["setup"]
    lines = [
        "Segway (paper Sec. VII-A, Fig. 13)",
        f"  psi_eq = {s['psi_eq']:.6f} rad; backup u_b = sat(K_b (x - x_eq)), K_b = "
        f"{np.round(s['backup_K'], 4).tolist()}; nominal gain {np.round(s['nominal_K'], 4).tolist()}",
        f"  backup set level {s['backup_set_level']:.5g} (verified={s['backup_set_verified']}); "
        f"Theorem 1 eps = {np.round(s['epsilon'], 4).tolist()}; T = {s['horizon']:g} s, dt = {s['dt']:g} s"
        + (f"; class-K gains alpha = {s['alpha']:g}, alpha_b = {s['alpha_b']:g} 1/s" if "alpha" in s else ""),
        f"  command schedule (t, p_ref): {s['schedule']} over {s['duration']:g} s",
    ]
    for key in ("without_filter", "with_filter"):
        r = d[key]
        lines.append(
            f"  {key.replace('_', ' ')}: p in [{r['p_min']:.3f}, {r['p_max']:.3f}], psi in "
            f"[{r['psi_min']:.3f}, {r['psi_max']:.3f}], left safety set: {r['left_safety_set']} "
            f"(max violation: p {r['max_violation_p_m']:+.3f} m, psi {r['max_violation_psi_rad']:+.3f} rad; "
            f"negative = closest approach from inside), fell: {r['fell']}"
            + ("" if r["fall_time"] is None else f" at t = {r['fall_time']:.2f} s")
            + f", tracking error (command inside, settled) rms {r['tracking_err_inside_rms']:.3g} m "
            f"max {r['tracking_err_inside_max']:.3g} m"
            + (f", status {r['status_counts']}" if "status_counts" in r else ""))
    if "input_with_filter" in d:
        lines.append(comparison_text({"implicit filter (this run)": d["input_with_filter"],
                                      "blending ramp (46), same commands": d["input_blending"]}))
    lines.append(f"  filtered run: {s['filtered_run_us_per_step']:.0f} us per control step (filter + plant)")
    return "\n".join(lines)
