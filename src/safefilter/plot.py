"""The paper's kinds of figures, saved as PNG (matplotlib, Agg backend), and as PDF/SVG on request.

``SAFEFILTER_FIGURE_FORMATS=pdf,svg`` (environment) or ``set_formats("pdf")`` makes every ``save``
also write those vector files next to the PNG (same name, other suffix).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

#: Font sizes readable at one-column width (the figures are ~6.4 in wide, shrunk to ~3.5 in).
STYLE = {"font.size": 11, "axes.titlesize": 11, "axes.labelsize": 11, "legend.fontsize": 9,
         "xtick.labelsize": 10, "ytick.labelsize": 10}
_FORMATS: list[str] = []
VECTOR_FORMATS = ("pdf", "svg", "eps")


def set_formats(*formats: str) -> None:
    """Extra vector formats every ``save`` writes besides the PNG (e.g. ``set_formats("pdf", "svg")``)."""
    bad = [f for f in formats if f not in VECTOR_FORMATS]
    if bad:
        raise ValueError(f"figure formats must be among {VECTOR_FORMATS}, got {bad}")
    _FORMATS[:] = list(formats)


def extra_formats() -> list[str]:
    """The vector formats ``save`` adds: set_formats, else $SAFEFILTER_FIGURE_FORMATS (comma-separated)."""
    if _FORMATS:
        return list(_FORMATS)
    env = [f.strip().lower() for f in os.environ.get("SAFEFILTER_FIGURE_FORMATS", "").split(",") if f.strip()]
    bad = [f for f in env if f not in VECTOR_FORMATS]
    if bad:
        raise ValueError(f"SAFEFILTER_FIGURE_FORMATS must list formats among {VECTOR_FORMATS}, got {bad}")
    return env


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(STYLE)
    return plt


def draw_box(ax, lower, upper, pad: float = 0.06, **kw):
    """Outline of a 2-D box (the safety set), with the axes padded by ``pad`` of its size so it stays visible."""
    (x0, y0), (x1, y1) = lower, upper
    kw = {"color": "tab:red", "lw": 2, "label": "safety set"} | kw
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], **kw)
    if pad:
        dx, dy = pad * (x1 - x0), pad * (y1 - y0)
        ax.set_xlim(x0 - dx, x1 + dx)
        ax.set_ylim(y0 - dy, y1 + dy)


def legend_below(ax, ncol: int = 2, **kw):
    """The legend under the axes, off the data."""
    return ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=ncol, frameon=False, **kw)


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


def colored_trajectory(ax, xs, us, u_max, cmap="RdYlGn_r", lw=2.0, marks_every: int | None = None):
    """A 2-D state trajectory coloured by |u| / u_max (green = 0, red = u_max), Fig. 5 style.

    The start is a hollow circle; ``marks_every = k`` puts a small dot every k samples (time marks).
    """
    from matplotlib.collections import LineCollection

    xs = np.asarray(xs)
    ax.plot(*xs[0, :2], "o", mfc="none", mec="k", ms=6, zorder=5)
    if marks_every:
        ax.plot(xs[marks_every::marks_every, 0], xs[marks_every::marks_every, 1], ".", color="k", ms=2.5, zorder=4)

    seg = np.stack([xs[:-1, :2], xs[1:, :2]], axis=1)
    lc = LineCollection(seg, cmap=cmap, norm=_plt().Normalize(0.0, 1.0), linewidths=lw)
    lc.set_array(np.abs(np.asarray(us)).max(axis=1) / u_max)
    ax.add_collection(lc)
    return lc


def save(fig, path: str | Path) -> Path:
    """Write the figure as PNG (150 dpi) and in the extra vector formats (``extra_formats``); close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150, bbox_inches="tight")
    for fmt in extra_formats():
        fig.savefig(path.with_suffix("." + fmt), bbox_inches="tight")
    _plt().close(fig)
    return path


def figure(**kw):
    """A new figure and axes (plt.subplots) in the library's style."""
    return _plt().subplots(**({"figsize": (6.4, 5.6)} | kw))
