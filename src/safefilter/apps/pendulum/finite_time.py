"""Finite-time safety on the pendulum, Sec. IV-D: the bundle and Figs. 6, 7."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from ...filters import ImplicitFilter
from ...sets import Box
from ...systems import ControlAffine
from .figures import trajectory_figure
from .model import U_MAX, system


@dataclass(frozen=True)
class FiniteTimePendulum:
    """Sec. IV-D: must not pass theta = -pi/2; hard stop at theta = pi/2 (the backup set)."""

    system: ControlAffine
    safety: Box
    backup: object
    backup_set: object
    domain: tuple

    def filter(self, horizon: float = 11.0, dt: float = 0.01, **kw):
        from ...filters.finite_time import FiniteTimeFilter

        return FiniteTimeFilter(self.system, self.safety, self.backup, self.backup_set, horizon, dt,
                                domain=self.domain, **kw)

    def implicit_filter(self, horizon: float = 11.0, dt: float = 0.01, **kw):
        return ImplicitFilter(self.system, self.safety, self.backup, self.backup_set, horizon, dt,
                              domain=self.domain, **kw)


def make_finite_time(band: float = 0.05, u_max: float = U_MAX) -> FiniteTimePendulum:
    """Safety set theta >= -pi/2, |theta_dot| <= pi/3 (open toward +pi/2); backup set the band
    |theta - pi/2| <= band as h_b = band^2 - (theta - pi/2)^2 (twice differentiable);
    backup u_b = sat(10 (pi/10 - theta_dot)). Sampling domain for the margins: theta <= pi/2 + 0.5."""
    from ...backup import saturate
    from ...sets import FunctionSet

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
    from ... import plot
    from ...analysis import grid_2d, safe_backward_image, safe_backward_reachable_set

    X, Y, G = grid_2d(p.domain[0], p.domain[1], num)
    sbrs = safe_backward_reachable_set(p.system, p.safety, p.backup, p.backup_set, horizon, dt, G, progress=progress)
    sbi = safe_backward_image(p.system, p.safety, p.backup, p.backup_set, horizon, dt, G, progress=progress)
    in_r, in_i = np.asarray(sbrs.inside), np.asarray(sbi.inside)
    # the sets' outlines from continuous values (zero level), not from 0/1 masks (stair steps):
    # (32) is min(T - T_b, h_trajectory, cos~ - eps_b) >= 0 (T - T_b: the time to spare; unreached: -1)
    tb = np.asarray(sbrs.time_to_safety)
    cos_ok = np.where(tb == 0, 1.0, np.asarray(sbrs.cos_transversality) - sbrs.eps_b)
    v_r = np.minimum(np.minimum(np.where(np.isfinite(tb), horizon - tb, -1.0), np.asarray(sbrs.h_trajectory)), cos_ok)
    v_r = np.where(np.isnan(v_r), -1.0, v_r)
    fig, ax = plot.figure()
    plot.draw_level_zero(ax, X, Y, v_r, "tab:green", f"safe backward reachable set ({100 * in_r.mean():.1f}%)", fill=True)
    if in_i.any():
        plot.draw_level_zero(ax, X, Y, np.asarray(sbi.value), "tab:blue", f"SBI ({100 * in_i.mean():.2f}%)", fill=True)
    else:
        ax.plot([], [], color="tab:blue", label="SBI (empty on this grid)")
    _draw_finite_time_sets(ax, p)
    ax.set_title(f"Fig. 6: T = {horizon:g} s, u_b = 10 (pi/10 - theta_dot)")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    plot.legend_below(ax)
    plot.save(fig, out_path)
    left = X < p.backup_set.bounds()[0][0]  # the states left of the hard stop (theta < pi/2 - band)
    return {"sbrs_fraction": float(in_r.mean()), "sbi_fraction": float(in_i.mean()), "grid": f"{num}x{num}",
            "sbrs_fraction_left_of_stop": float(in_r[left].mean()),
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
