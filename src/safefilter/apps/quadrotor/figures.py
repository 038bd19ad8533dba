"""The quadrotor's figures: top view of cave, map and trajectory (Fig. 32), desired vs filtered velocity
(Fig. 26), backup trajectories near a wall (Fig. 28), restricted-FOV mapping (Figs. 33-35)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .mapping import FREE, OCCUPIED  # noqa: E402
from .safety import FilterConfig, backup_rollout, make_filter  # noqa: E402
from .scenario import RunResult  # noqa: E402


def top_view(r: RunResult, path: Path) -> Path:
    """Fig. 32: the cave (grey), the OctoMap at flight height (free yellow, occupied red), the trajectory
    coloured by speed."""
    cave = r.cave
    res = 0.25 if r.config.small else 0.5
    mask, xs, ys = cave.free_mask(res)
    fig, ax = plt.subplots(figsize=(6, 8) if r.config.small else (7, 12))
    ax.imshow(mask.T, origin="lower", extent=[0, cave.size[0], 0, cave.size[1]], cmap="Greys", alpha=0.35)
    if r.map_grid is not None:
        g = r.map_grid
        k = int(round((cave.height / 2 - r.map_origin[2]) / 0.25))
        sl = g[:, :, min(max(k, 0), g.shape[2] - 1)]
        rgba = np.zeros(sl.shape + (4,))
        rgba[sl == FREE] = (1.0, 0.85, 0.1, 0.45)
        band = g[:, :, max(k - 2, 0):k + 3]  # walls at flight height (floor and ceiling hits left out)
        rgba[(band == OCCUPIED).any(axis=2)] = (0.8, 0.1, 0.1, 0.9)
        x0, y0 = r.map_origin[0], r.map_origin[1]
        ext = [x0, x0 + g.shape[0] * 0.25, y0, y0 + g.shape[1] * 0.25]
        ax.imshow(np.transpose(rgba, (1, 0, 2)), origin="lower", extent=ext, interpolation="nearest")
    sp = np.linalg.norm(r.v, axis=1)
    sc = ax.scatter(r.p[:, 0], r.p[:, 1], c=sp, s=1, cmap="viridis", vmin=0, vmax=5)
    fig.colorbar(sc, ax=ax, label="speed (m/s)", shrink=0.6)
    m = r.metrics
    ax.set_title(f"{m['mode']}: explored {100 * m['explored fraction']:.0f}% in {m['flight time s']:.0f} s, "
                 f"min clearance {m['min distance to cave surface m']:.2f} m", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.set_xlim(-2, cave.size[0] + 2)
    ax.set_ylim(-2, cave.size[1] + 2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def velocities(r: RunResult, path: Path, window: tuple[float, float] | None = None) -> Path:
    """Fig. 26: |V_des| (planner), |V_perf| (performance filter), |V_safe| (safety filter), |v| (vehicle),
    the backup weight and the distance to the closest point and to the true surface."""
    t = r.t
    sel = np.ones_like(t, bool) if window is None else (t >= window[0]) & (t <= window[1])
    fig, ax = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    for v, lab in ((r.v_des, "V_des (planner)"), (r.v_perf, "V_perf (performance filter)"),
                   (r.v_safe, "V_safe (safety filter)"), (r.v, "vehicle speed")):
        ax[0].plot(t[sel], np.linalg.norm(v[sel], axis=1), label=lab, lw=1)
    ax[0].set_ylabel("speed (m/s)")
    ax[0].legend(fontsize=7, ncol=2)
    ax[1].plot(t[sel], 1 - r.weight[sel], lw=1, label="lambda (weight on V_perf, (67))")
    ax[1].set_ylabel("lambda")
    ax[1].set_ylim(-0.05, 1.05)
    ax[1].legend(fontsize=7)
    ax[2].plot(t[sel], r.d_points[sel], lw=1, label="closest cloud point")
    ax[2].plot(t[sel], r.sdf[sel], lw=1, label="true cave surface (SDF)")
    ax[2].axhline(r.config.filter.delta_h, color="r", ls="--", lw=1, label="Delta_h")
    ax[2].axhline(r.config.filter.delta_s, color="orange", ls=":", lw=1, label="Delta_s")
    ax[2].set_ylabel("distance (m)")
    ax[2].set_xlabel("t (s)")
    ax[2].set_ylim(0, 3)
    ax[2].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def backup_near_wall(path: Path, cfg: FilterConfig = FilterConfig()) -> Path:
    """Fig. 28: a vehicle flying at 4 m/s at 45 degrees towards a wall of points, under the blending filter on
    the velocity model; the backup trajectory from every 5th filter step (colour: time), and the vehicle."""
    import jax.numpy as jnp

    from .safety import NearestPoints, performance_filter

    ys = np.linspace(-2, 12, 141)
    zs = np.linspace(0.5, 2.5, 5)
    Y, Z = np.meshgrid(ys, zs)
    wall = np.c_[np.full(Y.size, 4.0), Y.ravel(), Z.ravel()]
    filt = make_filter(cfg, len(wall))
    nn = NearestPoints(wall, cfg.near)
    x = np.array([0.0, 0.0, 1.5, 2.83, 2.83, 0.0])
    v_des = np.array([2.83, 2.83, 0.0])
    fig, axs = plt.subplots(1, 2, figsize=(8, 6), sharey=True)
    for ax, perf in zip(axs, (False, True)):
        xs = x.copy()
        traj = [xs[:3].copy()]
        for k in range(300):
            near = nn(xs[:3])
            vin = np.asarray(performance_filter(xs, v_des, near, cfg)[0]) if perf else v_des
            u, info = filt(xs, vin, params={"points": wall, "near": near})
            if k % 5 == 0 and k < 150:
                b = np.asarray(backup_rollout(jnp.asarray(xs), jnp.asarray(near), cfg))
                ax.plot(b[:, 0], b[:, 1], color=plt.cm.plasma(k / 150), lw=1.4, zorder=3)
                ax.plot(b[-1, 0], b[-1, 1], "o", color="0.5", ms=3, zorder=3)
            xs = xs + 0.01 * np.r_[xs[3:], (np.asarray(u) - xs[3:]) / cfg.tau_v]
            traj.append(xs[:3].copy())
        traj = np.array(traj)
        ax.plot(traj[:, 0], traj[:, 1], "k", lw=0.8, label="vehicle (velocity model)", zorder=2)
        ax.scatter(wall[:, 0], wall[:, 1], s=2, c="r", label="points")
        ax.axvline(4.0 - cfg.delta_h, color="r", ls="--", lw=1, label="hard margin")
        ax.axvline(4.0 - cfg.delta_s, color="orange", ls=":", lw=1, label="soft margin")
        ax.set_title(f"backup trajectories, {'with' if perf else 'without'} performance filter", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal")
        ax.set_xlim(-0.5, 4.5)
        ax.set_ylim(-0.5, 8.0)
    axs[0].set_ylabel("y (m)")
    axs[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fov_mapping(r: RunResult, path: Path) -> Path:
    """Figs. 33-35: restricted-FOV envelope at the snapshot times: the camera's scan (grey), the safety
    envelope from the map (occupied + frontier voxel centres, blue), the vehicle and its heading."""
    snaps = r.snapshots
    if not snaps:
        raise ValueError("the run has no snapshots (run(..., snapshot_times=...))")
    fig, axs = plt.subplots(1, len(snaps), figsize=(5 * len(snaps), 4.8), squeeze=False)
    for ax, s in zip(axs[0], snaps):
        sc = s["scan"]
        band = np.abs(s["cloud"][:, 2] - s["p"][2]) < 0.6
        ax.scatter(sc[:, 0], sc[:, 1], s=1, c="0.6", label="camera scan")
        ax.scatter(s["cloud"][band, 0], s["cloud"][band, 1], s=2, c="tab:blue",
                   label="envelope (occupied + frontier voxels, |dz| < 0.6 m)")
        ax.plot(*s["p"][:2], "ko", ms=6, label="vehicle")
        ax.plot([s["p"][0], s["p"][0] + 2.0 * np.cos(s["yaw"])], [s["p"][1], s["p"][1] + 2.0 * np.sin(s["yaw"])],
                "k-", lw=2, label="camera axis (yaw)")
        ax.set_title(f"t = {s['t']:.1f} s", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(s["p"][0] - 10, s["p"][0] + 10)
        ax.set_ylim(s["p"][1] - 10, s["p"][1] + 10)
    axs[0][0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_figures(r: RunResult, out: Path, prefix: str = "") -> list[Path]:
    """Top view and velocity figures of a run (and the FOV figure when it has snapshots)."""
    out = Path(out)
    paths = [top_view(r, out / f"{prefix}top_view.png"), velocities(r, out / f"{prefix}velocities.png")]
    if r.config.fov and r.snapshots:
        paths.append(fov_mapping(r, out / f"{prefix}fov_mapping.png"))
    return paths
