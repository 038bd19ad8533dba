"""The scalable (blending) filter on the pendulum, paper Sec. VI-B: Figs. 9 and 10.

Normalisation used here (BlendingFilter's ``scale`` / ``scale_b``):

* ``SCALE = 1.0`` rad: h_{S_T} is a distance to the safety box in rad or rad/s
  along the backup rollout (edges at +-pi), so the backup law starts to be
  blended in when the rollout comes within 1 rad(/s) of the box; this is the
  paper's (46) with h in rad.
* ``scale_b = level / 2`` (``SCALE_B_FRACTION``): the backup set is the
  ellipsoid x'Px <= level (level ~ 0.176 for K = [3, 3]), so h_b(x_T) never
  exceeds ``level``; with this scale the terminal term stops counting
  (>= 1) once the rollout ends inside the half-level ellipsoid, which every
  rollout that converges does for T = 5.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...filters.blending import BlendingFilter
from .figures import default_angles, draw_sbi_sets, sbi_grid
from .model import Pendulum, make

SCALE = 1.0
SCALE_B_FRACTION = 0.5
ZETA = 0.3  # s, damping of the "damped" switching (49) in Fig. 10 (0.3 halves the late oscillation vs 0.1)

SWITCH_LABELS = {"ramp6": "ramp (46)", "damped": "damped (47)-(49)", "exp": "exponential (66)-(67)"}


def blending_filter(p: Pendulum, horizon: float = 5.0, dt: float = 0.01, switching="ramp6", **kw) -> BlendingFilter:
    """BlendingFilter on the pendulum with the normalisation above (kw override it)."""
    kw = {"scale": SCALE, "scale_b": SCALE_B_FRACTION * p.backup_set.level} | kw
    if switching == "damped":
        kw.setdefault("zeta", ZETA)
    return BlendingFilter(p.system, p.safety, p.backup, p.backup_set, horizon, dt, switching=switching, **kw)


def run_from_rest(p: Pendulum, filt, angles, duration: float, dt: float):
    """Closed loops with u_des = 0 from (theta0, 0), all at once (simulate_batch)."""
    from ...sim import simulate_batch

    X0 = np.stack([np.asarray(angles, float), np.zeros(len(angles))], 1)
    steps = int(round(duration / dt))
    return simulate_batch(p.system, filt, X0, np.zeros((len(angles), steps, 1)), dt)


def _panel(ax, p: Pendulum, res, horizon: float, title: str, sbi=None):
    """One Fig. 5-style panel: SBI, safety box, backup set, trajectories coloured by |u_act|."""
    from ... import plot

    draw_sbi_sets(ax, p, sbi if sbi is not None else sbi_grid(p, horizon, 0.01, 200), horizon)
    lc = None
    every = max(1, int(round(1.0 / float(res.t[1] - res.t[0])))) if np.ndim(res.t) == 1 else max(
        1, int(round(1.0 / float(res.t[0, 1] - res.t[0, 0]))))
    for xs, us in zip(res.x, res.u):
        lc = plot.colored_trajectory(ax, xs, us, p.system.u_max[0], marks_every=every)
    ax.plot([], [], "o", mfc="none", mec="k", label="start")
    ax.plot([], [], ".", color="k", label="every 1 s")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_title(title)
    plot.legend_below(ax)
    return lc


def _summary(p: Pendulum, res) -> dict:
    """Numbers printed with the figures: safety margin, effort, chattering."""
    margin = float(np.min(np.concatenate([res.x - p.safety.lower, p.safety.upper - res.x], -1)))
    u = res.u[..., 0]
    return {
        "min_margin_to_box": margin,
        "mean_abs_u": float(np.mean(np.abs(u))),
        "total_variation_u": float(np.mean(np.sum(np.abs(np.diff(u, axis=1)), axis=1))),  # per run
        "mean_lambda": float(np.mean(res.info.extra.weight)),
        "fallbacks": int(np.sum(res.info.status != 0)),
    }


def _angles(p: Pendulum, horizon: float, dt: float, angles):
    return default_angles(p, horizon, dt) if angles is None else np.asarray(angles, float)


def figure9(out_dir, K=(3.0, 3.0), horizon: float = 5.0, dt: float = 0.01, duration: float = 10.0, angles=None):
    """Fig. 9: ramp switching (46), u_des = 0, from rest at several angles. Returns (path, summary)."""
    from ... import plot

    p = make(K)
    th = _angles(p, horizon, dt, angles)
    res = run_from_rest(p, blending_filter(p, horizon, dt, "ramp6"), th, duration, dt)
    fig, ax = plot.figure()
    lc = _panel(ax, p, res, horizon, f"Fig. 9: scalable filter, ramp (46): u_des = 0, T = {horizon:g} s, K = {list(p.K)}")
    fig.colorbar(lc, ax=ax, label=r"$|u_{act}| / u_{max}$")
    path = plot.save(fig, Path(out_dir) / "fig9_blending_ramp.png")
    return path, _summary(p, res) | {"angles": th.round(3).tolist()}


def figure10(out_dir, K=(3.0, 3.0), horizon: float = 5.0, dt: float = 0.01, duration: float = 10.0, angles=None,
             switchings=("ramp6", "damped", "exp")):
    """Fig. 10: the same runs under several switching functions, side by side. Returns (path, {name: summary})."""
    from ... import plot

    p = make(K)
    th = _angles(p, horizon, dt, angles)
    sbi = sbi_grid(p, horizon, 0.01, 200)
    fig, axes = plot.figure(ncols=len(switchings), figsize=(4.6 * len(switchings) + 1.0, 5.6), layout="constrained")
    axes = np.atleast_1d(axes)
    out, lc = {}, None
    for ax, sw in zip(axes, switchings):
        filt = blending_filter(p, horizon, dt, sw)
        res = run_from_rest(p, filt, th, duration, dt)
        extra = f", zeta = {filt.zeta:g} s" if sw == "damped" else ""
        lc = _panel(ax, p, res, horizon, f"{SWITCH_LABELS.get(sw, str(sw))}{extra}", sbi)
        out[sw] = _summary(p, res)
    fig.colorbar(lc, ax=list(axes), label=r"$|u_{act}| / u_{max}$", shrink=0.8)
    fig.suptitle(f"Fig. 10: scalable filter, switching functions, u_des = 0, T = {horizon:g} s, K = {list(p.K)}")
    path = plot.save(fig, Path(out_dir) / "fig10_blending_switching.png")
    return path, out
