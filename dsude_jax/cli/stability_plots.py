"""The region map's figure (``studies.stability.region_map``): one panel per verdict, (55)'s
boundaries drawn on each. Drawing lives here, beside the Monte Carlo plots
(``montecarlo_report``); the study returns numbers only."""

from __future__ import annotations

import numpy as np

from ..model.controllers import DSUDEGains
from ..sim.metrics import OK, Status
from ..studies.stability import RegionMap

GOOD, BAD, GREY, AMBER = "#8fd19e", "#f4a3a3", "#d9d9d9", "#f7d58b"
TITLE = "Stability regions; solid: Tf1 + 1/k1 = Ts2, dashed: 1/Ts3 = 2 (1/Tf2 + k2); contours: 14-16 s RMS"


def _panels(m: RegionMap) -> list[tuple[str, np.ndarray, list[str], list[str]]]:
    """(title, category per cell, colours, labels) for each verdict."""
    sim = np.select([m.sim == OK, m.sim == Status.OSCILLATING, m.sim == Status.UNRESOLVED], [0, 1, 3], 2)
    return [
        ("paper (55)", np.where(m.holds55, 0, 1), [GOOD, BAD], ["holds", "fails"]),
        ("linear about hover, no delay", np.where(m.alpha0 < 0, 0, 1), [GOOD, BAD], ["Hurwitz", "unstable"]),
        (
            f"linear about hover, td = {m.td:g} s",
            np.where(m.unconverged, 2, np.where(m.alpha_td < 0, 0, 1)),
            [GOOD, BAD, GREY],
            ["stable", "unstable", "not converged"],
        ),
        ("nonlinear simulation", sim, [GOOD, AMBER, BAD, GREY], ["converged", "oscillating", "diverged", "unresolved"]),
    ]


def _panel(ax, m: RegionMap, X, Y, title, z, colors, labels, marks: dict) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    ax.pcolormesh(X, Y, z, cmap=ListedColormap(colors), vmin=-0.5, vmax=len(colors) - 0.5, shading="auto")
    for c, style in ((m.margins.c4, "-"), (m.margins.c5, "--")):
        worst = np.min(c, axis=-1)
        if worst.min() < 0 < worst.max():
            ax.contour(X, Y, worst, levels=[0.0], colors="k", linestyles=style, linewidths=1.2)
    ax.set_title(title)
    ax.legend([plt.Rectangle((0, 0), 1, 1, color=c) for c in colors], labels, fontsize=7, loc="lower right")
    for name, gm in marks.items():
        xv, yv = float(np.ravel(getattr(gm, m.x_name))[0]), float(np.ravel(getattr(gm, m.y_name))[0])
        if m.x.min() <= xv <= m.x.max() and m.y.min() <= yv <= m.y.max():
            ax.plot(xv, yv, "k*", ms=10)
            ax.annotate(name, (xv, yv), textcoords="offset points", xytext=(5, 5), fontsize=8)
    if m.log:
        ax.set_xscale("log")
        ax.set_yscale("log")


def regions(m: RegionMap, marks: dict | None = None, rms: bool = True):
    """2 x 2 figure of a region map: (55), the linear loop without and with the dead time, the
    simulation (with the converged cells' RMS as contours when ``rms``); ``marks``: named gain
    sets drawn where their (x, y) falls in the plane (default Table 1 and Table 3)."""
    import matplotlib.pyplot as plt

    if marks is None:
        # Table 3 differs from Table 1 in more than two gains: only its (x, y) is marked.
        marks = {"Table 1": DSUDEGains.table1(), "Table 3 (x, y only)": DSUDEGains.table3()}
    fig, axes = plt.subplots(2, 2, figsize=(10, 8.5), sharex=True, sharey=True)
    X, Y = np.meshgrid(m.x, m.y)
    for ax, panel in zip(axes.flat, _panels(m)):
        _panel(ax, m, X, Y, *panel, marks)
    if rms:
        r = np.where(m.sim == OK, np.degrees(np.max(m.rms, axis=-1)), np.nan)
        if np.isfinite(r).any():
            cs = axes[1, 1].contour(X, Y, r, levels=6, colors="k", linewidths=0.6, alpha=0.7)
            axes[1, 1].clabel(cs, fmt="%.2f deg", fontsize=6)
    for ax in axes[1]:
        ax.set_xlabel(m.x_name)
    for ax in axes[:, 0]:
        ax.set_ylabel(m.y_name)
    fig.suptitle(TITLE, fontsize=10)
    fig.tight_layout()
    return fig
