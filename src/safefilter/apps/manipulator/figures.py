"""Fig. 17 analogue: h(x) over time with and without the filter, a 3D snapshot (arm, human set, backup
trajectory), and the summary text."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .safety import N_Q
from .scenario import Run, Scenario, crossing_path, summary

#: How close the scripted human comes to each arm's base axis (m); inside the folded arm's reach (campaign.tube_radius).
CLOSEST = {"irb6640": 1.1, "ur10": 0.9}


def run_pair(scn: Scenario, duration: float, progress: bool = True) -> tuple[Run, Run]:
    """The scripted crossing with and without the filter (same path, same targets)."""
    path = crossing_path(duration + 1.0, v=min(0.9, scn.human.v_max), closest=CLOSEST[scn.arm.name])
    snap = (min(float(path[2, 0]), duration * 0.9),)  # the human's first closest approach
    return (scn.run(duration, path, filtered=True, snapshots=snap, progress=progress),
            scn.run(duration, path, filtered=False, progress=progress))


def plot_h(on: Run, off: Run, path: Path, title: str) -> Path:
    """h over time (the filter's safety value) and the physical clearance, with and without the filter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax[0].plot(off.t, off.h, color="tab:red", label="without filter")
    ax[0].plot(on.t, on.h, color="tab:blue", label="with filter")
    ax[0].axhline(0, color="k", lw=0.8)
    ax[0].set_ylabel("h(x): min of the filter's rows")
    ax[0].set_ylim(max(-1.0, min(np.nanmin(off.h), np.nanmin(on.h)) - 0.1), 1.5)
    ax[0].legend(loc="upper right")
    ax[0].set_title(title)
    ax[1].plot(off.t, off.clearance, color="tab:red", label="without filter")
    ax[1].plot(on.t, on.clearance, color="tab:blue", label="with filter")
    ax[1].axhline(0, color="k", lw=0.8)
    ax[1].set_ylabel("robot-human clearance (m)")
    ax[1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_snapshot(scn: Scenario, run: Run, path: Path) -> Path:
    """3D: the arm's spheres, the human's reachable capsule at the snapshot, and the backup trajectory."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if run.backup_traj:
        t, traj, c, s = run.backup_traj[0]
        centres = jax.jit(scn.mf.sphere_centres)
        for j, y in enumerate(traj[:: max(1, len(traj) // 6)]):
            P = np.asarray(centres(y[:N_Q]))
            ax.plot(P[:, 0], P[:, 1], P[:, 2], "o-", color=(0.2, 0.4, 0.9, 0.3 + 0.7 * (j == 0)), ms=3)
        tool = np.array([np.asarray(centres(y[:N_Q]))[-1] for y in traj])
        ax.plot(tool[:, 0], tool[:, 1], tool[:, 2], color="tab:green", label="backup trajectory (tool)")
        th = np.linspace(0, 2 * np.pi, 40)
        for tt, col in ((s, "tab:purple"), (s + scn.horizon, "gold")):
            r = scn.human.radius(tt)
            for z in np.linspace(0, scn.human.height, 5):
                ax.plot(c[0] + r * np.cos(th), c[1] + r * np.sin(th), np.full_like(th, z), color=col, lw=0.8)
        ax.set_title(f"t = {t:.2f} s: arm, human set at +0 s (purple) and +T (yellow)")
    ax.set_xlim(-3, 4)
    ax.set_ylim(-3.5, 3.5)
    ax.set_zlim(0, 4)
    ax.set_xlabel("a (m)")
    ax.set_ylabel("b (m)")
    ax.set_zlabel("c (m)")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_all(out: Path, arm_name: str = "irb6640", duration: float = 30.0, horizon: float = 1.5, dt: float = 0.01,
            progress: bool = True, figures: Path | None = None) -> dict:
    """Both runs, both figures (into ``figures`` or ``out``), summary.json; returns the summary."""
    from .model import ARMS

    scn = Scenario(ARMS[arm_name](), horizon=horizon, dt=dt)
    on, off = run_pair(scn, duration, progress)
    fig_dir = Path(figures) if figures is not None else out
    fig_dir.mkdir(parents=True, exist_ok=True)
    d = {"arm": arm_name, "duration_s": duration, "horizon": horizon, "dt": dt,
         "with_filter": summary(on), "without_filter": summary(off),
         "figures": [str(plot_h(on, off, fig_dir / f"manipulator_{arm_name}_h.png",
                                f"{arm_name}: h(x) with and without the filter (Fig. 17)")),
                     str(plot_snapshot(scn, on, fig_dir / f"manipulator_{arm_name}_snapshot.png"))]}
    (out / f"summary_{arm_name}.json").write_text(json.dumps(d, indent=2))
    return d


def summary_text(d: dict) -> str:
    """One line per run."""
    lines = [f"{d['arm']}: {d['duration_s']:g} s, T = {d['horizon']:g} s, dt = {d['dt']:g} s"]
    for k in ("with_filter", "without_filter"):
        s = d[k]
        lines.append(f"  {k}: min h {s['min_h']:.3f}, min clearance {s['min_clearance_m']:.3f} m, "
                     f"time in contact {s['time_in_contact_s']:.2f} s, targets/min {s['targets_per_minute']:.1f}, "
                     f"intervention rate {s['intervention_rate']:.3f}, fallback steps {s['fallback_steps']}")
    return "\n".join(lines)


def random_walks(out: Path, arm_name: str = "irb6640", trials: int = 10, duration: float = 5.0, seed: int = 0,
                 progress: bool = True) -> dict:
    """A small random check (not the >= 10^3-trial campaign): ``trials`` filtered runs with the human on a
    random walk at up to v_max (outside the backup tube), the same task cycle; counts contacts (clearance < 0) and states with h < 0. Writes walks_<arm>.json."""
    from tqdm import tqdm

    from .model import ARMS
    from .scenario import random_walk

    scn = Scenario(ARMS[arm_name]())
    rng = np.random.default_rng(seed)
    rows = []
    for _ in tqdm(range(trials), disable=not progress, desc="random walks"):
        path = random_walk(rng, duration + 1.0, scn.human.v_max, keep_out=CLOSEST[arm_name], box=3.5)
        s = summary(scn.run(duration, path, filtered=True))
        rows.append(s)
    d = {"arm": arm_name, "trials": trials, "duration_s": duration, "seed": seed,
         "contacts": sum(r["time_in_contact_s"] > 0 for r in rows), "h_negative": sum(r["min_h"] < 0 for r in rows),
         "min_h": min(r["min_h"] for r in rows), "min_clearance_m": min(r["min_clearance_m"] for r in rows),
         "fallback_steps": sum(r["fallback_steps"] for r in rows)}
    (out / f"walks_{arm_name}.json").write_text(json.dumps(d, indent=2))
    return d
