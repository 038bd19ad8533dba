"""Figures and the summary of `safefilter exoskeleton` (Figs. 20, 21, 23-25 analogues)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .foot import FootGuide
from .joint import SHAPES, make_joint_guides
from .leg import foot
from .scenario import Simulator, foot_loop, joint_loop, summarize
from .users import USERS


def _phase(res, t_end):
    return res.t / t_end


def joint_figure(path, res, hip, knee, title: str):
    """30 steps overlaid: hip and knee angle with the guide tube (top), assistive torque u_v (bottom)."""
    from ... import plot

    fig, axs = plot.figure(nrows=2, ncols=2, sharex=True, figsize=(10.0, 6.5))
    s = _phase(res, hip.t_end)
    for j, g in enumerate((hip, knee)):
        ts = res.t
        qd, qb = np.asarray(g.q_des(ts)), np.asarray(g.q_bound(ts / g.t_end))
        ax = axs[0][j]
        for b in range(res.z.shape[0]):
            ax.plot(s, np.rad2deg(res.z[b, :, 2 * j]), color="tab:blue", lw=0.6, alpha=0.5)
        ax.plot(s, np.rad2deg(qd), color="k", lw=1.2, label="$q_{des}$")
        ax.plot(s, np.rad2deg(qd + qb), "k--", lw=1.0, label="guide $q_{des} \\pm q_{bound}$")
        ax.plot(s, np.rad2deg(qd - qb), "k--", lw=1.0)
        ax.set_ylabel(f"{g.params.name} flexion [deg]")
        ax.legend(fontsize=7, loc="best")
        ax = axs[1][j]
        for b in range(res.u.shape[0]):
            ax.plot(s[:-1], res.u[b, :, j], color="tab:red", lw=0.6, alpha=0.5)
        ax.set_ylabel(f"{g.params.name} $u_v$ [N m]")
        ax.set_xlabel("phase (time since toe-off / swing duration)")
    axs[0][0].set_title(title, fontsize=9, loc="left")
    return plot.save(fig, path)


def shapes_figure(path, results: dict, guides: dict):
    """Fig. 20 analogue: the hip over 30 steps in each guide shape (empty exoskeleton: no user, no feed-forward)."""
    from ... import plot

    fig, axs = plot.figure(nrows=1, ncols=len(results), sharey=True, figsize=(3.2 * len(results), 3.6))
    axs = np.atleast_1d(axs).ravel()
    for ax, (shape, res) in zip(axs, results.items()):
        g = guides[shape]
        s = _phase(res, g.t_end)
        qd, qb = np.asarray(g.q_des(res.t)), np.asarray(g.q_bound(res.t / g.t_end))
        for b in range(res.z.shape[0]):
            ax.plot(s, np.rad2deg(res.z[b, :, 0]), color="tab:blue", lw=0.6, alpha=0.5)
        ax.plot(s, np.rad2deg(qd), "k", lw=1.0)
        ax.plot(s, np.rad2deg(qd + qb), "k--", lw=1.0)
        ax.plot(s, np.rad2deg(qd - qb), "k--", lw=1.0)
        ax.set_title(shape, fontsize=9)
        ax.set_xlabel("phase")
    axs[0].set_ylabel("hip flexion [deg]")
    return plot.save(fig, path)


def foot_figure(path, results: dict, fg: FootGuide):
    """Figs. 23-25 analogue: swing-foot forward position vs phase for each user, with the guide's lower bound."""
    from ... import plot

    fig, axs = plot.figure(nrows=2, ncols=len(results), sharex=True, figsize=(3.2 * len(results), 6.0))
    axs = np.asarray(axs).reshape(2, len(results))
    import jax
    import jax.numpy as jnp

    fx = jax.jit(jax.vmap(jax.vmap(lambda q: foot(q, fg.leg)[0])))
    for i, (kind, res) in enumerate(results.items()):
        s = _phase(res, fg.t_end)
        px = np.asarray(fx(jnp.asarray(res.z[:, :, :2])))
        px_des = np.asarray(jax.vmap(lambda t: foot(fg.gait.joints(t), fg.leg)[0])(jnp.asarray(res.t)))
        ax = axs[0, i]
        for b in range(px.shape[0]):
            ax.plot(s, px[b], color="tab:blue", lw=0.6, alpha=0.5)
        ax.plot(s, px_des, "k", lw=1.2, label="nominal $p_x$")
        ax.plot(s, px_des - fg.eps_x, "k--", lw=1.0, label="guide $p_x^{des} - \\epsilon_x$")
        ax.set_title(kind, fontsize=9)
        ax = axs[1, i]
        for b in range(res.u.shape[0]):
            ax.plot(s[:-1], res.u[b, :, 0], color="tab:red", lw=0.6, alpha=0.5)
            ax.plot(s[:-1], res.u[b, :, 1], color="tab:orange", lw=0.6, alpha=0.5)
        ax.set_xlabel("phase")
    axs[0, 0].set_ylabel("foot forward position [m]")
    axs[0, 0].legend(fontsize=7)
    axs[1, 0].set_ylabel("$u_v$ hip (red), knee (orange) [N m]")
    return plot.save(fig, path)


def run_all(out_dir, *, count: int = 30, seed: int = 0, shapes=SHAPES, progress: bool = True) -> dict:
    """Every figure and the summary numbers (a dict, also written as summary.json)."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bar = tqdm(total=len(shapes) + 2 * len(USERS) + 2, desc="exoskeleton", unit="batch", disable=not progress)
    summary: dict = {"settings": {"steps_per_case": count, "seed": seed}}

    # joint guides, every user (constant tube)
    hip, knee = make_joint_guides("constant")
    sim = Simulator(joint_loop(hip, knee))
    bar.update(1)
    joint = {}
    for i, kind in enumerate(USERS):
        res = sim.run(kind, count, seed=seed + i)
        joint[kind] = summarize(res)
        joint[kind]["figure"] = str(joint_figure(out / f"joint_{kind}.png", res, hip, knee,
                                                 f"joint guides, user: {kind} ({count} steps)"))
        bar.update(1)
    summary["joint"] = joint
    summary["joint_setup"] = {g.params.name: {"robust_mode": g.robust_mode, "delta_q_deg": float(np.rad2deg(g.delta_q)),
                                              "delta_u": g.delta_u, "impulse": g.check._asdict(),
                                              "params": {k: float(v) for k, v in vars(g.params).items() if k != "name"}}
                              for g in (hip, knee)}

    # Fig. 20 analogue: the empty exoskeleton (no user torque; the 75 % feed-forward leaves the leg lagging)
    # in every shape. (The paper's empty run also had no feed-forward; with these guide widths the PD backup
    # cannot hold the whole inertia torque inside the tube, the SBI is empty: refused, see docs.)
    shape_res, shape_guides, shape_sum = {}, {}, {}
    for shape in shapes:
        h_, k_ = (hip, knee) if shape == "constant" else make_joint_guides(shape)
        s_ = sim if shape == "constant" else Simulator(joint_loop(h_, k_))
        res = s_.run("none", count, seed=seed + 100)
        shape_res[shape], shape_guides[shape] = res, h_
        shape_sum[shape] = summarize(res)
        bar.update(1)
    summary["shapes_empty_exoskeleton"] = shape_sum
    summary["shapes_figure"] = str(shapes_figure(out / "fig20_guide_shapes.png", shape_res, shape_guides))

    # feature (foot) guide, every user
    fg = FootGuide()
    fsim = Simulator(foot_loop(fg))
    bar.update(1)
    foot_res, foot_sum = {}, {}
    for i, kind in enumerate(USERS):
        foot_res[kind] = fsim.run(kind, count, seed=seed + 200 + i)
        foot_sum[kind] = summarize(foot_res[kind])
        bar.update(1)
    summary["foot"] = foot_sum
    summary["foot_figure"] = str(foot_figure(out / "fig23_25_foot_guide.png", foot_res, fg))
    bar.close()
    summary["wall_s"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    return summary


def summary_text(d: dict) -> str:
    """The summary as a table per guide and user type."""
    lines = ["Exoskeleton virtual guides (paper Sec. VII-C), "
             f"{d['settings']['steps_per_case']} steps per case, seed {d['settings']['seed']}"]
    for name, s in d["joint_setup"].items():
        lines.append(f"  {name}: robust SBI (60) by {s['robust_mode']}; impulse response >= 0: "
                     f"{s['impulse']['nonnegative']} (damping ratio {s['impulse']['damping_ratio']:.2f}); "
                     f"delta_q = {s['delta_q_deg']:.3g} deg, delta_u = {s['delta_u']:.3g} N m")
    head = (f"  {'guide':<8} {'user':<11} {'viol.':>5} {'min h':>7} {'mean|u_v| hip,knee [N m]':>25} "
            f"{'assisted':>8} {'w clipped':>9} {'fallbacks':>9}")
    lines.append(head)
    for guide, key in (("joint", "joint"), ("foot", "foot")):
        for kind, r in d[key].items():
            lines.append(f"  {guide:<8} {kind:<11} {r['violations']:>5d} {r['min_guide_h']:>7.3f} "
                         f"{r['mean_abs_u'][0]:>12.2f}, {r['mean_abs_u'][1]:<11.2f} "
                         f"{100 * r['assisted_fraction']:>7.1f}% {100 * r['human_torque_clipped_fraction']:>8.1f}% "
                         f"{r['fallbacks']:>9d}")
    for shape, r in d["shapes_empty_exoskeleton"].items():
        lines.append(f"  empty exoskeleton, {shape} tube: violations {r['violations']}, min h {r['min_guide_h']:.3f}, "
                     f"mean |u_v| {r['mean_abs_u'][0]:.2f} / {r['mean_abs_u'][1]:.2f} N m")
    lines.append(f"  (assisted: |u_v| > 0.5 N m on a joint; w clipped: the user model asked for more than the "
                 f"torque bound; wall {d['wall_s']:.0f} s)")
    return "\n".join(lines)
