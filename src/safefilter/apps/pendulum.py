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


def figure_trajectories(p: Pendulum, out_path, horizon=5.0, dt=0.01, duration=10.0, angles=None, progress=True):
    """Fig. 5: closed loops with u_des = 0 from rest at several angles, coloured by |u_act|."""
    from .. import plot
    from ..sim import simulate

    filt = p.filter(horizon, dt)
    if angles is None:
        a = zero_velocity_extent(p, horizon, dt)
        angles = np.linspace(-0.95 * a, 0.95 * a, 9)
    fig, ax = plot.figure()
    X, Y, V, area = sbi_grid(p, horizon, dt, 200)
    plot.draw_level_zero(ax, X, Y, V, "tab:blue", f"SBI (T = {horizon:g})")
    plot.draw_box(ax, p.safety.lower, p.safety.upper)
    plot.draw_ellipse(ax, p.backup_set.P, p.backup_set.level)
    results = []
    it = angles
    if progress:
        from tqdm import tqdm

        it = tqdm(angles, desc="trajectories", unit="run")
    for th0 in it:
        r = simulate(p.system, filt, np.array([th0, 0.0]), duration, dt)
        lc = plot.colored_trajectory(ax, r.x, r.u, p.system.u_max[0])
        results.append(r)
    fig.colorbar(lc, ax=ax, label=r"$|u_{act}| / u_{max}$")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_title(f"u_des = 0, T = {horizon:g}, K = {list(p.K)}")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    plot.save(fig, out_path)
    return results
