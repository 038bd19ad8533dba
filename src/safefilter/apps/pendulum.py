"""Nonlinear inverted pendulum, paper Sec. III-C: theta'' = sin(theta) + u, |u| <= 1.5."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ..backup import LinearBackup, LyapunovReport, lyapunov_backup_set
from ..filters import ImplicitFilter
from ..sets import Box, Ellipsoid
from ..systems import ControlAffine

U_MAX = 1.5


def system(u_max: float = U_MAX) -> ControlAffine:
    """x = [theta, theta_dot], x' = [theta_dot, sin(theta)] + [0, 1] u, eq. (26)."""
    return ControlAffine(
        f=lambda x: jnp.array([x[1], jnp.sin(x[0])]),
        g=lambda x: jnp.array([[0.0], [1.0]]),
        u_min=[-u_max], u_max=[u_max], n=2, name="pendulum",
    )


def safety_set() -> Box:
    """The box |theta| <= pi, |theta_dot| <= pi (edge 2 pi, Fig. 3)."""
    return Box([-np.pi, -np.pi], [np.pi, np.pi])


@dataclass(frozen=True)
class Pendulum:
    """Everything the pendulum examples need, built consistently."""

    system: ControlAffine
    safety: Box
    backup: object
    backup_set: Ellipsoid
    report: LyapunovReport
    K: tuple

    def filter(self, horizon: float = 5.0, dt: float = 0.01, **kw) -> ImplicitFilter:
        return ImplicitFilter(self.system, self.safety, self.backup, self.backup_set, horizon, dt, **kw)


def make(K=(3.0, 3.0), u_max: float = U_MAX) -> Pendulum:
    """Backup u_b = sat(-K x) (27), backup set a Lyapunov level set of the linearised loop."""
    sys = system(u_max)
    safety = safety_set()
    backup = LinearBackup(np.asarray(K, dtype=np.float64)[None, :]).saturated(sys)
    bset, rep = lyapunov_backup_set(sys, backup, safety, np.zeros(2))
    return Pendulum(sys, safety, backup, bset, rep, tuple(float(k) for k in K))


# --------------------------------------------------------------------------- experiments (Figs. 3-5)

def sbi_grid(p: Pendulum, horizon: float, dt: float = 0.01, num: int = 200, progress: bool = False):
    """SBI values on a num x num grid over the safety box; returns (X, Y, values, area fraction)."""
    from ..analysis import grid_2d, safe_backward_image

    X, Y, G = grid_2d(p.safety.lower, p.safety.upper, num)
    vals = safe_backward_image(p.system, p.safety, p.backup, p.backup_set, horizon, dt, G, progress=progress)
    V = np.asarray(vals.value)
    return X, Y, V, float(np.mean(V >= 0))


def figure_sbi(cases, out_path, title, dt=0.01, num=200, progress=True):
    """Plot SBIs of several (label, Pendulum, horizon) cases; returns {label: area fraction}."""
    from .. import plot

    colors = ["tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:cyan"]
    fig, ax = plot.figure()
    areas = {}
    for (label, p, T), c in zip(cases, colors):
        X, Y, V, area = sbi_grid(p, T, dt, num, progress)
        areas[label] = area
        plot.draw_level_zero(ax, X, Y, V, c, f"SBI {label} ({100 * area:.1f}% of box)")
    p0 = cases[0][1]
    plot.draw_box(ax, p0.safety.lower, p0.safety.upper)
    for label, p, _ in cases:
        plot.draw_ellipse(ax, p.backup_set.P, p.backup_set.level, label=None, lw=1.0)
    ax.plot([], [], color="k", lw=1.0, label="backup sets")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    plot.save(fig, out_path)
    return areas


def zero_velocity_extent(p: Pendulum, horizon: float, dt: float = 0.01, num: int = 801) -> float:
    """Largest |theta| with theta_dot = 0 inside the SBI (for picking Fig. 5 initial states)."""
    from ..analysis import safe_backward_image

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
    from .. import plot
    from ..sim import simulate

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
        lc = plot.colored_trajectory(ax, r.x[:end], r.u[:end - 1], system.u_max[0])
        results.append(r)
    fig.colorbar(lc, ax=ax, label=r"$|u_{act}| / u_{max}$")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    plot.save(fig, out_path)
    return results


def default_angles(p: Pendulum, horizon: float, dt: float = 0.01, count: int = 9) -> np.ndarray:
    """Initial angles (at rest) spread over 95 % of the SBI's zero-velocity extent."""
    a = zero_velocity_extent(p, horizon, dt)
    return np.linspace(-0.95 * a, 0.95 * a, count)


def draw_sbi_sets(ax, p: Pendulum, sbi, horizon: float):
    """SBI contour (from ``sbi_grid``), safety box and backup ellipse, equal axes."""
    from .. import plot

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
                             title or f"u_des = 0, T = {horizon:g}, K = {list(p.K)}",
                             lambda ax: draw_sbi_sets(ax, p, sbi, horizon), progress)


# --------------------------------------------------------------------------- finite time (Sec. IV-D)

@dataclass(frozen=True)
class FiniteTimePendulum:
    """Sec. IV-D: must not pass theta = -pi/2; hard stop at theta = pi/2 (the backup set)."""

    system: ControlAffine
    safety: Box
    backup: object
    backup_set: object
    domain: tuple

    def filter(self, horizon: float = 11.0, dt: float = 0.01, **kw):
        from ..filters.finite_time import FiniteTimeFilter

        return FiniteTimeFilter(self.system, self.safety, self.backup, self.backup_set, horizon, dt,
                                domain=self.domain, **kw)

    def implicit_filter(self, horizon: float = 11.0, dt: float = 0.01, **kw):
        return ImplicitFilter(self.system, self.safety, self.backup, self.backup_set, horizon, dt,
                              domain=self.domain, **kw)


def make_finite_time(band: float = 0.05, u_max: float = U_MAX) -> FiniteTimePendulum:
    """Safety set theta >= -pi/2, |theta_dot| <= pi/3 (open toward +pi/2); backup set the band
    |theta - pi/2| <= band as h_b = band^2 - (theta - pi/2)^2 (twice differentiable);
    backup u_b = sat(10 (pi/10 - theta_dot)). Sampling domain for the margins: theta <= pi/2 + 0.5."""
    from ..backup import saturate
    from ..sets import FunctionSet

    sys = system(u_max)
    safety = Box([-np.pi / 2, -np.pi / 3], [np.inf, np.pi / 3])
    backup = saturate(lambda x: jnp.array([10.0 * (np.pi / 10 - x[1])]), sys)
    bset = FunctionSet(lambda x: band**2 - (x[0] - np.pi / 2) ** 2, 2,
                       bounds=([np.pi / 2 - band, -np.inf], [np.pi / 2 + band, np.inf]))
    domain = (np.array([-np.pi / 2, -np.pi / 3]), np.array([np.pi / 2 + 0.5, np.pi / 3]))
    return FiniteTimePendulum(sys, safety, backup, bset, domain)


def figure6(p: FiniteTimePendulum, out_path, horizon: float = 11.0, dt: float = 0.01, num: int = 200,
            progress: bool = True) -> dict:
    """Fig. 6: the SBI of Sec. III vs the safe backward reachable set (32), same backup law and set."""
    from .. import plot
    from ..analysis import grid_2d, safe_backward_image, safe_backward_reachable_set

    X, Y, G = grid_2d(p.domain[0], p.domain[1], num)
    sbrs = safe_backward_reachable_set(p.system, p.safety, p.backup, p.backup_set, horizon, dt, G, progress=progress)
    sbi = safe_backward_image(p.system, p.safety, p.backup, p.backup_set, horizon, dt, G, progress=progress)
    in_r, in_i = np.asarray(sbrs.inside), np.asarray(sbi.inside)
    fig, ax = plot.figure()
    plot.draw_level_zero(ax, X, Y, in_r.astype(float) - 0.5, "tab:green", f"safe backward reachable set ({100 * in_r.mean():.1f}%)", fill=True)
    if in_i.any():
        plot.draw_level_zero(ax, X, Y, in_i.astype(float) - 0.5, "tab:blue", f"SBI ({100 * in_i.mean():.2f}%)", fill=True)
    else:
        ax.plot([], [], color="tab:blue", label="SBI (empty on this grid)")
    _draw_finite_time_sets(ax, p)
    ax.set_title(f"T = {horizon:g}, u_b = 10 (pi/10 - theta_dot)")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.legend(loc="lower right", fontsize=8)
    plot.save(fig, out_path)
    return {"sbrs_fraction": float(in_r.mean()), "sbi_fraction": float(in_i.mean()), "grid": f"{num}x{num}",
            "domain": [p.domain[0].tolist(), p.domain[1].tolist()]}


def _draw_finite_time_sets(ax, p: FiniteTimePendulum):
    lo, hi = p.domain
    ax.axvline(-np.pi / 2, color="tab:red", lw=2, label="safety set edges")
    ax.axhline(np.pi / 3, color="tab:red", lw=2)
    ax.axhline(-np.pi / 3, color="tab:red", lw=2)
    b = p.backup_set.bounds()
    ax.axvspan(b[0][0], b[1][0], color="k", alpha=0.3, label="backup set (hard stop)")
    ax.set_xlim(lo[0] - 0.1, hi[0])
    ax.set_ylim(lo[1] - 0.1, hi[1] + 0.1)


def figure7(p: FiniteTimePendulum, out_path, horizon: float = 11.0, dt: float = 0.01, duration: float = 12.0,
            angles=None, progress: bool = True):
    """Fig. 7: u_des = 0 from rest, falling toward both sides under the finite-time filter."""
    filt = p.filter(horizon, dt)
    angles = np.array([-1.2, -0.8, -0.4, -0.1, 0.1, 0.4, 0.8, 1.2]) if angles is None else angles
    x0s = [np.array([a, 0.0]) for a in angles]
    return trajectory_figure(p.system, filt, x0s, duration, dt, out_path,
                             f"finite-time filter, u_des = 0, T = {horizon:g}",
                             lambda ax: _draw_finite_time_sets(ax, p), progress,
                             stop=lambda x: float(np.min(np.asarray(p.backup_set.h(x)))) >= 0)
