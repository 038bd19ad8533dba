"""The pendulum's robust SBI against the declared bound (issue #18): ``python -m safefilter.apps.pendulum.robust``.

Area of the robust SBI (robust.RobustSBI: every vertex field's backup rollout safe and ending in the
robustly invariant backup set) as the declared bound grows, for +-m parameter mismatch on (gravity,
input gain) and for |d| <= w on theta'', and the sets themselves for m = 0.1 and w = 0.05.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ...analysis import SafeBackwardImage, grid_2d
from ...robust import RobustSBI, robust_backup_set
from .campaign import HORIZON, robust_parts
from .model import make

DT = 0.01
MISMATCH = (0.025, 0.05, 0.075, 0.1, 0.125, 0.15)
DISTURBANCE = (0.01, 0.025, 0.05, 0.075, 0.1)


def robust_values(p, grid, horizon: float = HORIZON, dt: float = DT, **decl) -> np.ndarray:
    """The robust SBI value on ``grid`` for one declared bound (mismatch=m or disturbance=w)."""
    _, ro = robust_parts(p, **decl)
    bset = robust_backup_set(p.system, p.backup, None, p.backup_set, rollout=ro)
    return RobustSBI(p.system, p.safety, p.backup, bset, ro, horizon, dt)(grid)


def areas(num: int = 81, horizon: float = HORIZON) -> dict:
    """{'nominal': area, 'mismatch': [(m, area)], 'disturbance': [(w, area)], 'grid': (X, Y, values)} in rad^2/s."""
    p = make()
    X, Y, G = grid_2d(p.safety.lower, p.safety.upper, num)
    cell = (X[0, 1] - X[0, 0]) * (Y[1, 0] - Y[0, 0])
    nom = np.asarray(SafeBackwardImage(p.system, p.safety, p.backup, p.backup_set, horizon, DT)(G).value)
    out = {"nominal": float((nom >= 0).sum() * cell), "mismatch": [], "disturbance": [],
           "sets": {"nominal": nom}, "X": X, "Y": Y}
    for m in MISMATCH:
        v = robust_values(p, G, horizon, mismatch=m)
        out["mismatch"].append((m, float((v >= 0).sum() * cell)))
        if m == 0.1:
            out["sets"]["mismatch 0.1"] = v
    for w in DISTURBANCE:
        v = robust_values(p, G, horizon, disturbance=w)
        out["disturbance"].append((w, float((v >= 0).sum() * cell)))
        if w == 0.05:
            out["sets"]["|d| <= 0.05"] = v
    return out


def figure(path, num: int = 81) -> dict:
    """Robust SBI area against the bound (left) and the sets (right); returns the numbers."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    a = areas(num)
    fig, axs = plt.subplots(1, 2, figsize=(10, 4))
    ax = axs[0]
    m, am = zip(*a["mismatch"])
    w, aw = zip(*a["disturbance"])
    ax.plot((0,) + m, (a["nominal"],) + am, "o-", label="parameter mismatch +-m (x = m)")
    ax.plot((0,) + w, (a["nominal"],) + aw, "s-", label="additive |d| <= w on theta'' (x = w)")
    ax.set_xlabel("declared bound")
    ax.set_ylabel(r"robust SBI area [rad$^2$/s]")
    ax.set_title("pendulum, T = 5 s: robust SBI vs the bound")
    ax.legend(fontsize=8)
    ax = axs[1]
    for (name, v), col in zip(a["sets"].items(), ("k", "tab:blue", "tab:orange")):
        ax.contour(a["X"], a["Y"], v, levels=[0.0], colors=col)
        ax.plot([], [], color=col, label=name)
    ax.set_xlabel(r"$\theta$ [rad]")
    ax.set_ylabel(r"$\dot\theta$ [rad/s]")
    ax.set_title("robust SBI boundaries")
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return a


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--figure", default="docs/figures/robust_sbi.png")
    ap.add_argument("--num", type=int, default=81, help="grid points per axis (default 81)")
    args = ap.parse_args(argv)
    a = figure(args.figure, args.num)
    print(f"nominal SBI area {a['nominal']:.3f}")
    for k in ("mismatch", "disturbance"):
        print(k, " ".join(f"{b:g}: {v:.3f} ({100 * v / a['nominal']:.1f} %)" for b, v in a[k]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
