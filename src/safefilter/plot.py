"""The paper's kinds of figures, saved as PNG (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_box(ax, lower, upper, **kw):
    """Outline of a 2-D box (the safety set)."""
    (x0, y0), (x1, y1) = lower, upper
    kw = {"color": "tab:red", "lw": 2, "label": "safety set"} | kw
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], **kw)


def draw_ellipse(ax, P, level, center=(0.0, 0.0), **kw):
    """Boundary of {(x - c)^T P (x - c) <= level} in 2-D (the backup set)."""
    a = np.linspace(0, 2 * np.pi, 400)
    L = np.linalg.cholesky(np.linalg.inv(P))
    pts = np.asarray(center)[:, None] + np.sqrt(level) * L @ np.stack([np.cos(a), np.sin(a)])
    kw = {"color": "k", "lw": 1.5, "label": "backup set"} | kw
    ax.plot(pts[0], pts[1], **kw)


def draw_level_zero(ax, X, Y, V, color, label, fill=False):
    """Zero level set of V on the grid (X, Y), optionally filled where V >= 0."""
    if fill:
        ax.contourf(X, Y, V, levels=[0, np.inf], colors=[color], alpha=0.25)
    ax.contour(X, Y, V, levels=[0], colors=[color], linewidths=1.8)
    ax.plot([], [], color=color, lw=1.8, label=label)


def colored_trajectory(ax, xs, us, u_max, cmap="RdYlGn_r", lw=2.0):
    """A 2-D state trajectory coloured by |u| / u_max (green = 0, red = u_max), Fig. 5 style."""
    from matplotlib.collections import LineCollection

    seg = np.stack([xs[:-1, :2], xs[1:, :2]], axis=1)
    lc = LineCollection(seg, cmap=cmap, norm=_plt().Normalize(0.0, 1.0), linewidths=lw)
    lc.set_array(np.abs(np.asarray(us)).max(axis=1) / u_max)
    ax.add_collection(lc)
    return lc


def save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    _plt().close(fig)
    return path


def figure(**kw):
    return _plt().subplots(**({"figsize": (6.4, 5.6)} | kw))
