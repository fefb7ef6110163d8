"""Statistics of Q: histograms, optimisation curves, scatter plots of two scores."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from jaxgws.plot.common import (
    ArrayLike,
    as_vector1,
    axes2d,
)


def plot_q_histogram(
    q: ArrayLike,
    *,
    ax: Axes | None = None,
    bins: int | Sequence[float] = 50,
    label: str | None = None,
    alpha: float = 0.6,
) -> Figure:
    """Histogram of Q values ``(k,)``; call again with the same ``ax`` and a ``label`` to overlay.

    Grasps that are not force closure have ``Q = 0`` and fall in the first bin; the title counts
    them.
    """
    q = as_vector1("q", q)
    if not np.all(np.isfinite(q)):
        raise ValueError("q contains NaN or inf")
    fig, ax = axes2d(ax, (6.0, 4.0))
    _, _, patches = ax.hist(q, bins=bins, alpha=alpha, label=label)
    for patch in patches:
        patch.set_gid("jaxgws:bar")
    ax.set_xlabel("Q")
    ax.set_ylabel("grasps")
    if label is not None:
        ax.legend()
    else:
        ax.set_title(f"{q.size} grasps, {int(np.sum(q <= 0))} not force closure (Q = 0)")
    return fig


def plot_q_curves(
    history: ArrayLike, *, ax: Axes | None = None, max_lines: int = 64, logy: bool = False
) -> Figure:
    """Optimisation curves: Q per step for every grasp of a batch, and their median.

    Args:
      history: ``(steps, batch)`` (or ``(steps,)`` for one grasp) Q after each step.
      max_lines: draw at most this many individual curves (the first ones); the median uses all.
      logy: logarithmic Q axis (non-positive values are not drawn).

    Returns:
      The figure, with one ``"jaxgws:curve"`` line per drawn grasp and a ``"jaxgws:median"`` line.
    """
    h = np.asarray(history, dtype=float)
    if h.ndim == 1:
        h = h[:, None]
    if h.ndim != 2 or h.shape[0] < 1 or h.shape[1] < 1:
        raise ValueError(f"history must have shape (steps, batch), got {np.shape(history)}")
    fig, ax = axes2d(ax, (6.0, 4.0))
    steps = np.arange(h.shape[0])
    for j in range(min(h.shape[1], int(max_lines))):
        (line,) = ax.plot(steps, h[:, j], color="tab:blue", alpha=0.3, linewidth=0.8)
        line.set_gid("jaxgws:curve")
    (median,) = ax.plot(steps, np.median(h, axis=1), color="black", linewidth=2, label="median")
    median.set_gid("jaxgws:median")
    ax.set_xlabel("step")
    ax.set_ylabel("Q")
    if logy:
        ax.set_yscale("log")
    ax.legend()
    return fig


def plot_scatter(
    x: ArrayLike,
    y: ArrayLike,
    *,
    xlabel: str = "x",
    ylabel: str = "y",
    logx: bool = False,
    logy: bool = False,
    ax: Axes | None = None,
    title: str | None = None,
    diagonal: bool = False,
    rank_correlation: bool = True,
    label: str | None = None,
) -> Figure:
    """Scatter of paired values ``x (k,)`` against ``y (k,)`` (e.g. CBF Q against exact Q).

    On a log axis, pairs with a non-positive value cannot be drawn; they are left out and counted in
    the legend. With ``rank_correlation`` the Spearman correlation of all ``k`` pairs is shown; with
    ``diagonal`` the line ``y = x`` is drawn.

    Returns:
      The figure, with one ``"jaxgws:scatter"`` collection.
    """
    from scipy.stats import spearmanr

    x, y = as_vector1("x", x), as_vector1("y", y)
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same shape, got {x.shape} and {y.shape}")
    fig, ax = axes2d(ax, (5.0, 5.0))
    keep = np.isfinite(x) & np.isfinite(y)
    if logx:
        keep &= x > 0
    if logy:
        keep &= y > 0
    parts = [] if label is None else [label]
    if rank_correlation and x.size >= 3:
        rho = spearmanr(x, y).statistic
        parts.append(f"Spearman rho = {rho:.2f}")
    if np.sum(~keep):
        parts.append(f"{int(np.sum(~keep))} not drawn")
    dots = ax.scatter(x[keep], y[keep], s=14, alpha=0.75, label=", ".join(parts) or None)
    dots.set_gid("jaxgws:scatter")
    if diagonal and np.any(keep):
        lo = min(x[keep].min(), y[keep].min())
        hi = max(x[keep].max(), y[keep].max())
        ax.plot([lo, hi], [lo, hi], color="gray", linestyle="--", linewidth=1, label="y = x")
    ax.set_xscale("log" if logx else "linear")
    ax.set_yscale("log" if logy else "linear")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if parts or diagonal:
        ax.legend(fontsize="small")
    return fig
