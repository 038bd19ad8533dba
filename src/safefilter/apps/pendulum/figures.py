"""Pendulum experiments of Sec. III-C: SBIs on grids (Figs. 3, 4) and closed loops under the filter (Fig. 5)."""

from __future__ import annotations

import numpy as np

from ...systems import ControlAffine
from .model import Pendulum


COLORS = ["tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:cyan"]


def sbi_grid(p: Pendulum, horizon: float, dt: float = 0.01, num: int = 200, progress: bool = False):
    """SBI values on a num x num grid over the safety box; returns (X, Y, values, area fraction)."""
    from ...analysis import grid_2d, safe_backward_image

    X, Y, G = grid_2d(p.safety.lower, p.safety.upper, num)
    vals = safe_backward_image(p.system, p.safety, p.backup, p.backup_set, horizon, dt, G, progress=progress)
    V = np.asarray(vals.value)
    return X, Y, V, float(np.mean(V >= 0))


def figure_sbi(cases, out_path, title, dt=0.01, num=200, progress=True):
    """Plot SBIs of several (label, Pendulum, horizon) cases; returns {label: area fraction}."""
    from ... import plot

    fig, ax = plot.figure()
    areas = _sbi_panel(ax, cases, dt, num, progress)
    ax.set_title(title)
    plot.save(fig, out_path)
    return areas


def common_backup_set(pendulums):
    """One backup set invariant under every pendulum's backup law: a level set of V = x^T P x, P of the
    first pendulum whose Lyapunov matrix works for all (the smallest gain's, in Fig. 3), at the smallest
    level verified for all of them.

    lyapunov_backup_set with that P verifies, for each law, the largest level at which V decreases on
    the boundary (and rollouts stay inside); the smallest of those levels is invariant for all laws.
    Raises ValueError when no such P is found. Returns (the pendulums with that set, levels).
    """
    from dataclasses import replace

    from ...backup import lyapunov_backup_set
    from ...sets import Ellipsoid

    errors = []
    for src in pendulums:  # the first gain's P, else the next one's, ...
        P = src.backup_set.P
        try:
            levels = [float(lyapunov_backup_set(q.system, q.backup, q.safety, np.zeros(2), P=P)[0].level)
                      for q in pendulums]
        except ValueError as e:
            errors.append(f"P of K={list(src.K)}: {e}")
            continue
        common = Ellipsoid(P, min(levels), np.zeros(2))
        return [replace(q, backup_set=common) for q in pendulums], levels
    raise ValueError("no gain's Lyapunov matrix gives a backup set invariant for all the gains: " + "; ".join(errors))


def figure_sbi_gains(gains, out_path, horizon: float, dt=0.01, num=200, progress=True):
    """Fig. 3 in two panels: (a) each gain with its own Lyapunov backup set (the library's construction),
    (b) all gains with one common backup set invariant for all of them (``common_backup_set``).

    Returns ({label: area}, {label: area}, common levels).
    """
    from ... import plot
    from .model import make

    ps = [make(K) for K in gains]
    common, levels = common_backup_set(ps)
    labels = [f"K={list(K)}" for K in gains]
    fig, axs = plot.figure(ncols=2, figsize=(12.0, 6.2))
    own = _sbi_panel(axs[0], list(zip(labels, ps, [horizon] * len(ps))), dt, num, progress)
    axs[0].set_title(f"Fig. 3a: own backup set per gain, T = {horizon:g} s")
    com = _sbi_panel(axs[1], list(zip(labels, common, [horizon] * len(ps))), dt, num, progress)
    axs[1].set_title(f"Fig. 3b: one common backup set, T = {horizon:g} s")
    plot.save(fig, out_path)
    return own, com, levels


def _sbi_panel(ax, cases, dt, num, progress):
    """SBIs of (label, Pendulum, horizon) cases with their backup sets on one axes; returns the areas."""
    from ... import plot

    areas = {}
    for (label, p, T), c in zip(cases, COLORS):
        X, Y, V, area = sbi_grid(p, T, dt, num, progress)
        areas[label] = area
        plot.draw_level_zero(ax, X, Y, V, c, f"SBI {label} ({100 * area:.1f}% of box)")
    p0 = cases[0][1]
    plot.draw_box(ax, p0.safety.lower, p0.safety.upper)
    drawn = []
    one = all(np.array_equal(p.backup_set.P, p0.backup_set.P) and p.backup_set.level == p0.backup_set.level
              for _, p, _ in cases)
    for (label, p, _), c in zip(cases, COLORS):  # one outline per distinct backup set, in its SBI's colour
        if any(np.array_equal(p.backup_set.P, q.P) and p.backup_set.level == q.level for q in drawn):
            continue
        drawn.append(p.backup_set)
        plot.draw_ellipse(ax, p.backup_set.P, p.backup_set.level, color="k" if one else c, ls="--", lw=1.2,
                          label="backup set" if one else f"backup set {label}")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_aspect("equal")
    plot.legend_below(ax)
    return areas


def zero_velocity_extent(p: Pendulum, horizon: float, dt: float = 0.01, num: int = 801) -> float:
    """Largest |theta| with theta_dot = 0 inside the SBI (for picking Fig. 5 initial states)."""
    from ...analysis import safe_backward_image

    th = np.linspace(0.0, np.pi, num)
    G = np.stack([th, np.zeros_like(th)], 1)
    inside = np.asarray(safe_backward_image(p.system, p.safety, p.backup, p.backup_set, horizon, dt, G).inside)
    return float(th[np.argmin(inside)] if not inside.all() else np.pi) - (th[1] - th[0])


def trajectory_figure(system: ControlAffine, filt, x0s, duration: float, dt: float, out_path, title: str,
                      draw_sets, progress: bool = True, stop=None):
    """Closed loops with u_des = 0 from each x0, coloured by |u_act| / u_max (Figs. 5, 7, 9, 10 style).

    ``draw_sets(ax)`` draws the sets behind the trajectories; ``stop(x)`` (optional) ends the
    drawn trajectory at the first state where it is true (e.g. the hard stop of Fig. 7).
    Returns the SimResults (full length).
    """
    from ... import plot
    from ...sim import simulate

    fig, ax = plot.figure()
    draw_sets(ax)
    it = x0s
    if progress:
        from tqdm import tqdm

        it = tqdm(x0s, desc="trajectories", unit="run")
    results = []
    for x0 in it:
        r = simulate(system, filt, np.asarray(x0, dtype=np.float64), duration, dt)
        end = len(r.x)
        if stop is not None:
            hits = [k for k in range(len(r.x)) if stop(r.x[k])]
            end = hits[0] + 1 if hits else end
            if hits:
                ax.plot(*r.x[hits[0], :2], "k.", ms=8)
        lc = plot.colored_trajectory(ax, r.x[:end], r.u[:end - 1], system.u_max[0],
                                     marks_every=max(1, int(round(1.0 / dt))))
        results.append(r)
    fig.colorbar(lc, ax=ax, label=r"$|u_{act}| / u_{max}$")
    ax.plot([], [], "o", mfc="none", mec="k", label="start")
    ax.plot([], [], ".", color="k", label="every 1 s")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_title(title)
    plot.legend_below(ax, ncol=3)
    plot.save(fig, out_path)
    return results


def default_angles(p: Pendulum, horizon: float, dt: float = 0.01, count: int = 8) -> np.ndarray:
    """Initial angles (at rest) spread over 95 % of the SBI's zero-velocity extent, 0 left out (an
    equilibrium: u_des = 0 from there never moves)."""
    a = zero_velocity_extent(p, horizon, dt)
    th = np.linspace(-0.95 * a, 0.95 * a, count + (count % 2 == 0))
    return th[np.abs(th) > 1e-12][:count] if count % 2 == 0 else th[:count]


def draw_sbi_sets(ax, p: Pendulum, sbi, horizon: float):
    """SBI contour (from ``sbi_grid``), safety box and backup ellipse, equal axes."""
    from ... import plot

    X, Y, V, _ = sbi
    plot.draw_level_zero(ax, X, Y, V, "tab:blue", f"SBI (T = {horizon:g})")
    plot.draw_box(ax, p.safety.lower, p.safety.upper)
    plot.draw_ellipse(ax, p.backup_set.P, p.backup_set.level)
    ax.set_aspect("equal")


def figure_trajectories(p: Pendulum, out_path, horizon=5.0, dt=0.01, duration=10.0, angles=None, progress=True,
                        filt=None, title=None):
    """Fig. 5 (or another filter's version with ``filt``): u_des = 0 from rest at several angles."""
    filt = p.filter(horizon, dt) if filt is None else filt
    angles = default_angles(p, horizon, dt) if angles is None else angles
    sbi = sbi_grid(p, horizon, dt, 200)
    x0s = [np.array([a, 0.0]) for a in angles]
    return trajectory_figure(p.system, filt, x0s, duration, dt, out_path,
                             title or f"Fig. 5: implicit filter, u_des = 0, T = {horizon:g} s, K = {list(p.K)}",
                             lambda ax: draw_sbi_sets(ax, p, sbi, horizon), progress)


