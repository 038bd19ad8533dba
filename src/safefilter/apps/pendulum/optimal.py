"""Optimal backup laws on the pendulum (paper Sec. V, Fig. 8).

1. Solve the backup OCP (39) with cost (43) over a grid of initial states
   (CasADi + IPOPT, ``safefilter.optimal``); the feasible initial states are
   the optimal set S_T^{u*} of (40). Terminal set: the backup set of the
   linear law K = [3, 3] (``pendulum.make((3, 3)).backup_set``).
2. Fit the 2 x 35 tanh MLP to u*(x0) on the feasible states; saturate it
   smoothly into |u| <= 1.5 (a valid backup law). Training data and loss
   weights: ``training_data`` (``TRAINING``: the loss weighted on the optimal
   set's boundary states, the best measured variant, docs/reproduction.md).
3. Backup set of the MLP: ``lyapunov_backup_set`` with the linear law's P.
   If that shows the K = [3, 3] backup set itself is invariant under the MLP
   (V decreases under the MLP up to a level >= the linear set's level, and
   rollouts from its boundary stay in it), the MLP uses *the same* S_b as
   the linear law and the OCP, so the three sets of Fig. 8 are comparable
   and S^{mlp} <= S^{u*} holds by (40); otherwise the MLP's own Lyapunov
   set is used (and the summary says so).
4. Fig. 8: SBI of the linear law, the optimal set, SBI of the MLP law, T = 5.

``demo(out_dir, grid=30, full=False)`` runs all of it (``full``: the paper's
200 x 200 OCP grid; the OCP results are cached per chunk under
``out_dir/ocp_cache``, so an interrupted run resumes).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .model import make

HORIZON = 5.0
DT = 0.01


def ocp_settings(p=None, horizon: float = HORIZON, **kw):
    """The backup OCP for the pendulum with the K = [3, 3] backup set as terminal set."""
    from ...optimal import OCPSettings

    p = make((3.0, 3.0)) if p is None else p
    return OCPSettings.for_pendulum(p, horizon, **kw)


def lqr_gain(R: float = 0.1, Q=(10.0, 1.0)) -> np.ndarray:
    """LQR gain (1, 2) of the cost (43) for the pendulum linearised at 0 (an optional anchor for the MLP fit)."""
    import scipy.linalg

    A = np.array([[0.0, 1.0], [1.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    S = scipy.linalg.solve_continuous_are(A, B, np.diag(Q), np.array([[R]]))
    return (B.T @ S) / R


def solve_grid(p, num: int, *, horizon: float = HORIZON, cache_dir=None, backend: str = "process",
               workers=None, chunk_size: int = 60, progress: bool = True, **kw):
    """OCP dataset on the num x num grid over the safety box (the grid of ``sbi_grid``)."""
    from ...optimal import grid_states, solve_dataset

    s = ocp_settings(p, horizon)
    X, Y, G = grid_states(s, num)
    ds = solve_dataset(s, G, cache_dir=cache_dir, chunk_size=chunk_size, backend=backend, workers=workers,
                       progress=progress, **kw)
    return X, Y, ds


def row_priority(num: int) -> list[int]:
    """Grid rows (theta_dot index; one chunk per row) in the order the full grid solves them.

    The pendulum's OCP is point-symmetric (f(-x, -u) = -f(x, u), symmetric cost, box and
    terminal ellipse), so row j and row num-1-j have mirrored feasible sets. The lower half is
    solved first, in van der Corput order (every prefix spread evenly over it), with the mirror of
    its second row early as a check of the symmetry; the upper half follows.
    """
    from ...optimal.dataset import chunk_priority

    half = chunk_priority(num // 2)
    first = half[:2] + [num - 1 - half[1]] + half[2:]
    return first + [j for j in range(num) if j not in set(first)]


def grid_progress(p, num: int, cache_dir, horizon: float = HORIZON) -> dict:
    """Feasible fraction of the num x num OCP grid from the rows solved so far (one chunk per row).

    Each solved row also stands for its mirror (row_priority); ``area_estimate`` is the feasible
    fraction over the solved rows and their mirrors (exact when every row is solved), and
    ``symmetry_mismatch`` counts grid points where a row and its mirror, both solved, disagree.
    """
    from ...optimal import grid_states
    from ...optimal.dataset import _read_chunk, states_key

    s = ocp_settings(p, horizon)
    _, _, G = grid_states(s, num)
    folder = Path(cache_dir) / states_key(s, G, num)
    rows, times = {}, []
    for j in range(num):
        r = _read_chunk(folder, j, G[j * num:(j + 1) * num])
        if r is not None:
            rows[j] = r["feasible"].astype(bool)
            times.append(float(np.sum(r["solve_time"])))
    covered = {}
    for j, f in rows.items():
        covered[j] = f
        covered.setdefault(num - 1 - j, f[::-1])  # (theta, theta_dot) -> (-theta, -theta_dot)
    mism = sum(int(np.sum(rows[j] != rows[num - 1 - j][::-1])) for j in rows if num - 1 - j in rows and j < num - 1 - j)
    pairs = sum(1 for j in rows if num - 1 - j in rows and j < num - 1 - j)
    return {"rows_solved": len(rows), "rows": num, "states_solved": len(rows) * num,
            "rows_covered_with_mirrors": len(covered),
            "area_estimate": float(np.mean(np.concatenate(list(covered.values())))) if covered else float("nan"),
            "complete": len(rows) == num, "symmetry_pairs_checked": pairs, "symmetry_mismatch": mism,
            "solve_time_per_state_s": float(np.sum(times) / (len(rows) * num)) if rows else float("nan"),
            "cache": str(folder)}


def boundary_weights(feasible_grid: np.ndarray, weight: float) -> np.ndarray:
    """Loss weight per grid state (flattened like the grid): ``weight`` on feasible states with an
    infeasible (or off-grid) 4-neighbour, the optimal set's boundary, 1 elsewhere."""
    F = np.asarray(feasible_grid, bool)
    pad = np.pad(F, 1, constant_values=False)
    inner = pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    return np.where(F & ~inner, float(weight), 1.0).ravel()


def trajectory_tails(ds, intervals: int) -> tuple[np.ndarray, np.ndarray]:
    """(states, inputs) at the first ``intervals`` OCP nodes after t = 0 of each feasible solution.

    By the principle of optimality the tail of u* from node k is optimal for the remaining horizon
    T - t_k, close to the T-problem's u*(x_k) for small t_k: extra samples along the optimal paths
    (near the origin, where the grid alone has few)."""
    from ...optimal import get_ocp

    ocp = get_ocp(ds.settings)
    X, U = [], []
    for i in np.nonzero(ds.feasible)[0]:
        nodes, _ = ocp.rollout(ds.states[i], ds.U[i])
        X.append(nodes[1:intervals + 1])
        U.append(ds.U[i][1:intervals + 1])
    return np.concatenate(X), np.concatenate(U)


#: Training-data choices of the Fig. 8 MLP (see ``training_data``); the default is the best measured
#: variant of docs/reproduction.md ("Fig. 8").
TRAINING = {"mirror": False, "boundary_weight": 5.0, "tails": 0}


def training_data(ds, grid_shape=None, *, mirror: bool = False, boundary_weight: float = 1.0, tails: int = 0):
    """(states, u*, weights) for the MLP fit from the OCP dataset ``ds``.

    ``mirror``: add (-x, -u*) for each (x, u*) (the pendulum's OCP is point-symmetric, row_priority);
    ``boundary_weight``: loss weight on the optimal set's boundary states (boundary_weights; needs
    ``grid_shape``); ``tails``: add the first ``tails`` nodes of each optimal path (trajectory_tails).
    """
    F = ds.feasible
    X, U = ds.states[F], ds.u0[F]
    w = np.ones(len(X))
    if boundary_weight != 1.0:
        if grid_shape is None:
            raise ValueError("boundary_weight needs grid_shape (the OCP grid's (ny, nx))")
        w = boundary_weights(F.reshape(grid_shape), boundary_weight)[F]
    if tails:
        Xt, Ut = trajectory_tails(ds, tails)
        X, U, w = np.concatenate([X, Xt]), np.concatenate([U, Ut]), np.concatenate([w, np.ones(len(Xt))])
    if mirror:
        X, U, w = np.concatenate([X, -X]), np.concatenate([U, -U]), np.concatenate([w, w])
    return X, U, w


def fit_backup(ds, p, *, steps: int = 10000, seed: int = 0, grid_shape=None, training: dict | None = None, **kw):
    """MLP backup law fitted to the feasible OCP states of dataset ``ds`` (``training``: training_data's
    options, default TRAINING; ``grid_shape``: the OCP grid's (ny, nx), default the square grid when the
    states form one; kw: fit_mlp_backup's, e.g. width, depth)."""
    from ...optimal import fit_mlp_backup

    F = ds.feasible
    if F.sum() < 10:
        raise ValueError(f"only {int(F.sum())} feasible OCP states: too few to fit a backup law")
    if grid_shape is None:  # the square grid of grid_states / solve_grid, when the states form one
        num = int(round(np.sqrt(len(ds.states))))
        grid_shape = (num, num) if num * num == len(ds.states) else None
    X, U, w = training_data(ds, grid_shape, **(TRAINING if training is None else training))
    return fit_mlp_backup(X, U, p.system.u_min, p.system.u_max, steps=steps, seed=seed,
                          in_scale=p.safety.upper, weights=w, **kw)


def _invariant_under(system, law, bset, horizon: float = 10.0, dt: float = 0.01, samples: int = 720) -> float:
    """min over t in [0, horizon] of h_b(phi_t(x)) from the boundary of the 2-D ellipsoid ``bset`` under ``law``."""
    from ...flow import integrate

    a = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    L = np.linalg.cholesky(np.linalg.inv(bset.P))
    pts = bset.center + np.sqrt(bset.level) * (L @ np.stack([np.cos(a), np.sin(a)])).T
    traj = np.asarray(integrate(system.closed_loop(law), jnp.asarray(pts), dt, int(round(horizon / dt))))
    d = traj - bset.center
    return float(np.min(bset.level - np.einsum("bti,ij,btj->bt", d, bset.P, d)))


def mlp_backup_set(p, law):
    """(backup set, description) for the MLP law; see the module docstring, step 3."""
    from ...backup import lyapunov_backup_set

    bs_own, rep = lyapunov_backup_set(p.system, law, p.safety, np.zeros(2), P=p.backup_set.P)
    lin = p.backup_set
    if rep.verified and rep.level_decrease >= lin.level:
        min_hb = _invariant_under(p.system, law, lin)
        if min_hb >= -1e-9 * lin.level:
            return lin, (f"the K=[3,3] backup set (level {lin.level:.4g}) is invariant under the MLP law: "
                         f"lyapunov_backup_set(P=P_lin) finds V decreasing up to {rep.level_decrease:.4g}, "
                         f"rollouts (10 s) from its boundary keep h_b >= {min_hb:.2e}; same S_b as the OCP")
    return bs_own, (f"own Lyapunov set of the MLP closed loop ({rep}); NOT the OCP's terminal set")


BEST_LINEAR_K = (2.0, 2.0)  # the largest linear SBI of Fig. 3 (own backup sets, T = 5): the paper's baseline


def sbi_values(p, backup, backup_set, G, horizon: float = HORIZON, dt: float = DT):
    from ...analysis import safe_backward_image

    v = safe_backward_image(p.system, p.safety, backup, backup_set, horizon, dt, G.reshape(-1, 2))
    return np.asarray(v.value).reshape(G.shape[:-1])


def figure8(out_path, p, X_ocp, Y_ocp, feasible, law, law_set, *, horizon: float = HORIZON, dt: float = DT,
            fine: int = 200) -> dict:
    """Fig. 8: SBI of the linear law, the optimal set S_T^{u*} (OCP grid), SBI of the MLP law.

    Returns the areas (fractions of the safety box): on the OCP grid (all three, same points)
    and on the ``fine`` grid (the two SBIs)."""
    from ... import plot
    from ...analysis import grid_2d

    G_ocp = np.stack([X_ocp, Y_ocp], -1)
    V_lin_c = sbi_values(p, p.backup, p.backup_set, G_ocp, horizon, dt)
    V_nn_c = sbi_values(p, law, law_set, G_ocp, horizon, dt)
    Xf, Yf, Gf = grid_2d(p.safety.lower, p.safety.upper, fine)
    V_lin = sbi_values(p, p.backup, p.backup_set, Gf, horizon, dt)
    V_nn = sbi_values(p, law, law_set, Gf, horizon, dt)
    # the paper's baseline is "the largest SBI we found using linear feedback": K = [2, 2] in Fig. 3
    from .model import make

    best = make(BEST_LINEAR_K)
    V_best_c = sbi_values(p, best.backup, best.backup_set, G_ocp, horizon, dt)
    V_best = sbi_values(p, best.backup, best.backup_set, Gf, horizon, dt)
    Fg = np.asarray(feasible).reshape(X_ocp.shape)
    areas = {"linear": float(np.mean(V_lin_c >= 0)), "optimal": float(np.mean(Fg)), "mlp": float(np.mean(V_nn_c >= 0)),
             "best_linear": float(np.mean(V_best_c >= 0))}
    fine_areas = {"linear": float(np.mean(V_lin >= 0)), "mlp": float(np.mean(V_nn >= 0)),
                  "best_linear": float(np.mean(V_best >= 0))}
    gap = areas["optimal"] - areas["best_linear"]
    # share of the gap between the best linear SBI and the optimal set that the MLP closes (same grid)
    areas["gap_closed_vs_best_linear"] = float((areas["mlp"] - areas["best_linear"]) / gap) if gap > 0 else float("nan")
    n_ocp = X_ocp.shape[0]
    on = f"{n_ocp}x{n_ocp}"
    fig, ax = plot.figure()
    ax.contourf(X_ocp, Y_ocp, Fg.astype(float), levels=[0.5, 1.5], colors=["tab:orange"], alpha=0.25)
    ax.contour(X_ocp, Y_ocp, Fg.astype(float), levels=[0.5], colors=["tab:orange"], linewidths=1.8)
    ax.plot([], [], color="tab:orange", lw=6, alpha=0.4,
            label=f"optimal set $S_T^{{u^*}}$ (OCP feasible; {on}: {100 * areas['optimal']:.1f}%)")
    for key, V, c, name in (("linear", V_lin, "tab:blue", f"linear K={list(p.K)}"),
                            ("best_linear", V_best, "tab:purple", f"linear K={list(BEST_LINEAR_K)}"),
                            ("mlp", V_nn, "tab:green", "MLP backup")):
        plot.draw_level_zero(ax, Xf, Yf, V, c, f"SBI {name} ({on}: {100 * areas[key]:.1f}%; "
                                               f"{fine}^2: {100 * fine_areas[key]:.1f}%)")
    plot.draw_box(ax, p.safety.lower, p.safety.upper)
    plot.draw_ellipse(ax, p.backup_set.P, p.backup_set.level, label="backup set (K=[3,3])")
    if law_set is not p.backup_set:
        plot.draw_ellipse(ax, law_set.P, law_set.level, label="backup set (MLP)", ls="--")
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_title(f"Fig. 8: linear, optimal and MLP backup laws, T = {horizon:g}")
    plot.legend_below(ax, ncol=1)
    ax.set_aspect("equal")
    plot.save(fig, out_path)
    return {"ocp_grid": areas, "fine_grid": fine_areas, "fine": fine}


def demo(out_dir="out/optimal", grid: int = 30, full: bool = False, *, backend: str = "process", workers=None,
         cache_dir=None, train_steps: int = 10000, progress: bool = True) -> dict:
    """Sec. V end to end: OCP grid -> MLP fit -> backup set -> Fig. 8. Returns (and writes) a summary.

    ``full``: the paper's 200 x 200 OCP grid: 40000 solves at 0.9 to 2.5 s of solver time each
    (measured on a loaded 2-core machine; infeasible states take longest), so about 10 to 20 hours
    on 2 cores; with ``backend="ray"`` on a cluster it scales with the cores. One chunk per grid
    row, in ``row_priority`` order, cached per row: an interrupted run resumes, and
    ``grid_progress`` estimates the area from the rows done so far.
    """
    from ...optimal import save_mlp_backup

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    num = 200 if full else int(grid)
    cache_dir = out / "ocp_cache" if cache_dir is None else Path(cache_dir)
    t0 = time.time()
    p = make((3.0, 3.0))
    # one chunk per grid row, the lower half first (row_priority): a run stopped early leaves evenly spread rows
    X, Y, ds = solve_grid(p, num, cache_dir=cache_dir, backend=backend, workers=workers, progress=progress,
                          chunk_size=num, priority=row_priority(num))
    law, rep = fit_backup(ds, p, steps=train_steps, progress=progress, grid_shape=X.shape)
    weights = save_mlp_backup(out / "mlp_backup.eqx", law)
    law_set, set_desc = mlp_backup_set(p, law)
    areas = figure8(out / "fig8_optimal_backup.png", p, X, Y, ds.feasible, law, law_set)
    a = areas["ocp_grid"]
    F = ds.feasible
    summary = {
        "grid": f"{num}x{num}", "horizon": HORIZON, "ocp": ds.settings.to_dict(), "ocp_key": ds.settings.key(),
        "terminal_set": f"the K=[3,3] backup set {p.backup_set!r}",
        "ocp_wall_time_s": ds.wall_time, "ocp_chunks_computed": len(ds.computed), "ocp_chunks_loaded": len(ds.loaded),
        "ocp_backend": backend, "cache": str(ds.cache_path),
        "solve_time_per_state_s": {"all": float(ds.solve_time.mean()),
                                   "feasible": float(ds.solve_time[F].mean()) if F.any() else None,
                                   "infeasible": float(ds.solve_time[~F].mean()) if (~F).any() else None},
        "status_counts": ds.status_counts(), "feasible_fraction": ds.fraction_feasible,
        "max_violation_feasible": float(ds.violation[F].max()) if F.any() else None,
        "mlp_train": {"samples": rep.samples, "steps": rep.steps, "mse": rep.final_loss, "rmse": rep.rmse,
                      "max_abs_error": rep.max_abs_error, "time_s": rep.train_time,
                      "gain_at_origin": list(rep.gain_at_origin)},
        "mlp_weights": str(weights), "mlp_backup_set": set_desc,
        "areas_ocp_grid": a, "areas_fine_grid": areas["fine_grid"], "fine_grid": f"{areas['fine']}x{areas['fine']}",
        "mlp_minus_linear_ocp_grid": a["mlp"] - a["linear"],
        "mlp_over_linear_ocp_grid": a["mlp"] / a["linear"] if a["linear"] > 0 else None,
        "mlp_minus_linear_fine_grid": areas["fine_grid"]["mlp"] - areas["fine_grid"]["linear"],
        "figure": str(out / "fig8_optimal_backup.png"), "total_time_s": time.time() - t0,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=repr))
    return summary


def summary_text(s: dict) -> str:
    a, f = s["areas_ocp_grid"], s["areas_fine_grid"]
    st = s["solve_time_per_state_s"]
    return "\n".join([
        f"backup OCP (39), cost (43), T = {s['horizon']:g}, grid {s['grid']}: {100 * s['feasible_fraction']:.1f}% "
        f"feasible; {s['ocp_wall_time_s']:.1f} s ({s['ocp_chunks_computed']} chunks solved, "
        f"{s['ocp_chunks_loaded']} from cache {s['cache']})",
        f"  solve time per state: {st['all']:.3f} s (feasible {st['feasible']}, infeasible {st['infeasible']}); "
        f"statuses {s['status_counts']}",
        f"  terminal set: {s['terminal_set']}",
        f"MLP 2x35 tanh: MSE {s['mlp_train']['mse']:.3e} (RMSE {s['mlp_train']['rmse']:.3f}) on "
        f"{s['mlp_train']['samples']} states, {s['mlp_train']['steps']} steps, {s['mlp_train']['time_s']:.1f} s; "
        f"weights {s['mlp_weights']}",
        f"  MLP backup set: {s['mlp_backup_set']}",
        f"Fig. 8 areas (fraction of the safety box) on the OCP grid {s['grid']}: linear {100 * a['linear']:.2f}%, "
        f"optimal {100 * a['optimal']:.2f}%, MLP {100 * a['mlp']:.2f}%  (MLP - linear = "
        f"{100 * s['mlp_minus_linear_ocp_grid']:+.2f} points)",
        f"  on the {s['fine_grid']} grid: linear {100 * f['linear']:.2f}%, MLP {100 * f['mlp']:.2f}% "
        f"(MLP - linear = {100 * s['mlp_minus_linear_fine_grid']:+.2f} points)",
        f"  the paper's baseline, the largest linear SBI (K = {list(BEST_LINEAR_K)}): {100 * a['best_linear']:.2f}% "
        f"on the OCP grid ({100 * f['best_linear']:.2f}% on {s['fine_grid']}); the MLP closes "
        f"{100 * a['gap_closed_vs_best_linear']:.0f}% of its gap to the optimal set (same grid)",
        f"figure: {s['figure']}; total {s['total_time_s']:.1f} s",
    ])


if __name__ == "__main__":  # pragma: no cover
    import sys

    print(summary_text(demo(sys.argv[1] if len(sys.argv) > 1 else "out/optimal")))
