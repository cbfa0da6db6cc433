"""The paper's figures from results tables (matplotlib, written as PNG).

Each function takes the frames that :mod:`analysis.metrics` returns (or a results frame) and writes
one PNG; it returns the path. Colours are fixed per method so figures compare across runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from . import metrics as M
from . import results as R

METHOD_COLORS = {"exact": "#333333", "exact-blind": "#999999", "learned": "#d62728", "trajectory": "#1f77b4",
                 "trajectory-pi": "#9ecae1", "supervised": "#2ca02c"}
METHOD_STYLES = {"exact": "--", "exact-blind": "--"}  # the exact limits dashed, the methods solid
_FALLBACK = ("#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _color(method: str, i: int) -> str:
    return METHOD_COLORS.get(method, _FALLBACK[i % len(_FALLBACK)])


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    _plt().close(fig)
    return path


def fig_p_true(by_step: pl.DataFrame, path: Path, title: str = "Average true-configuration probability") -> Path:
    """Fig. 4: mean P(true θ) per step and method with its 95 % band (``metrics.p_true_by_step``)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, (method,) in enumerate(by_step.select(R.METHOD).unique(maintain_order=True).iter_rows()):
        d = by_step.filter(pl.col(R.METHOD) == method).sort(R.STEP)
        c = _color(method, i)
        ax.plot(d[R.STEP], d["mean_p_true"], color=c, label=method, lw=2, ls=METHOD_STYLES.get(method, "-"))
        ax.fill_between(d[R.STEP], d["mean_p_true_lo"], d["mean_p_true_hi"], color=c, alpha=0.15, lw=0)
    ax.set(xlabel="step k", ylabel="mean P(true θ | Z₀:ₖ)", ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="center right", fontsize=8)
    return _save(fig, path)


def fig_cells(cells: pl.DataFrame, path: Path, options: dict[str, str] | None = None) -> Path:
    """Fig. 3: per uncertain cell, the mean probability of its true option per step and method
    (``metrics.cell_true_by_step``); one panel per cell."""
    plt = _plt()
    labels = sorted(cells["cell"].unique().to_list(), key=int)
    fig, axes = plt.subplots(1, len(labels), figsize=(3.0 * len(labels), 3.2), sharey=True, squeeze=False)
    methods = cells.select(R.METHOD).unique(maintain_order=True)[R.METHOD].to_list()
    for ax, label in zip(axes[0], labels):
        for i, method in enumerate(methods):
            d = cells.filter((pl.col("cell") == label) & (pl.col(R.METHOD) == method)).sort(R.STEP)
            ax.plot(d[R.STEP], d["mean_p_true_option"], color=_color(method, i), label=method, lw=2,
                    ls=METHOD_STYLES.get(method, "-"))
        ax.set(title=f"cell {label}" + (f" ({options[label]})" if options and label in options else ""),
               xlabel="step k", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean P(true option)")
    axes[0][-1].legend(loc="lower right", fontsize=8)
    fig.suptitle("Average true probability of each uncertain cell", y=1.03)
    return _save(fig, path)


def fig_trajectory(frame: pl.DataFrame, scenario, observations: np.ndarray, path: Path,
                   truth: np.ndarray | None = None) -> Path:
    """Fig. 1: one recording's per-cell posteriors over time (each option but the first of every
    cell), beside the maze with the observed (and true) trajectory."""
    plt = _plt()
    d = frame.sort(R.STEP)
    fig, (ax_m, ax) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1, 2]})
    grid = np.array([[{"#": 0.15, "H": 0.55}.get(ch, 1.0) for ch in row] for row in scenario.grid])
    ax_m.imshow(grid, cmap="gray", vmin=0, vmax=1)
    for label in scenario.cell_labels:
        r, c = scenario.cell_position(label)
        ax_m.add_patch(plt.Rectangle((c - 0.5, r - 0.5), 1, 1, color="#f2c744", alpha=0.8))
        ax_m.text(c, r, label, ha="center", va="center", fontsize=11, weight="bold")
    for r, row in enumerate(scenario.grid):
        for c, ch in enumerate(row):
            if ch in "SH":
                ax_m.text(c, r, ch, ha="center", va="center", fontsize=11, color="#b00" if ch == "H" else "#070")
    ax_m.plot(observations[:, 1], observations[:, 0], "o-", color="#2a6fdb", ms=4, lw=1, label="observed")
    if truth is not None:
        ax_m.plot(truth[:, 1], truth[:, 0], "-", color="#2ca02c", lw=2, alpha=0.7, label="true")
    ax_m.set_xticks([])
    ax_m.set_yticks([])
    ax_m.legend(loc="lower right", fontsize=8)
    i = 0
    for label, opts in scenario.cells:
        for option in opts[1:]:
            ax.plot(d[R.STEP], d[f"cell{label}_{option}"], lw=2, label=f"cell {label}: {option}",
                    color=_FALLBACK[i % len(_FALLBACK)] if i >= 4 else ("#d62728", "#1f77b4", "#2ca02c", "#9467bd")[i])
            i += 1
    ax.set(xlabel="step k", ylabel="posterior marginal", ylim=(-0.02, 1.02), title="Per-cell posteriors over time")
    ax.grid(alpha=0.3)
    ax.legend(loc="center right", fontsize=8)
    return _save(fig, path)


def fig_eta(by_step: pl.DataFrame, path: Path, eta_col: str = R.ETA, title: str = "Ablation of the Boltzmann η",
            reference: pl.DataFrame | None = None, reference_label: str = "exact-blind") -> Path:
    """Fig. 5: mean P(true θ) per step for each behaviour-model η; ``reference`` (a
    ``metrics.p_true_by_step`` frame of one method) is drawn dashed, as the behaviour-blind limit."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    etas = sorted(by_step[eta_col].unique().to_list())
    cmap = plt.get_cmap("viridis")
    for i, eta in enumerate(etas):
        d = by_step.filter(pl.col(eta_col) == eta).sort(R.STEP)
        ax.plot(d[R.STEP], d["mean_p_true"], color=cmap(i / max(1, len(etas) - 1)), lw=2, label=f"η = {eta:g}")
    if reference is not None:
        d = reference.sort(R.STEP)
        ax.plot(d[R.STEP], d["mean_p_true"], color="#999999", lw=2, ls="--", label=reference_label)
    ax.set(xlabel="step k", ylabel="mean P(true θ | Z₀:ₖ)", ylim=(0, 1.02), title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def fig_eta_grid(grid: pl.DataFrame, path: Path, value: str = "mean_p_true_steps",
                 title: str = "mean P(true θ) over the steps") -> Path:
    """Heat map of ``value`` over (simulated human's η, model's η): columns ``human_eta``, ``eta``."""
    plt = _plt()
    hs = sorted(grid["human_eta"].unique().to_list())
    ms = sorted(grid[R.ETA].unique().to_list())
    z = np.full((len(hs), len(ms)), np.nan)
    for row in grid.iter_rows(named=True):
        z[hs.index(row["human_eta"]), ms.index(row[R.ETA])] = row[value]
    fig, ax = plt.subplots(figsize=(6, 4.6))
    im = ax.imshow(z, cmap="magma", vmin=0, vmax=1, origin="lower")
    for i in range(len(hs)):
        for j in range(len(ms)):
            if np.isfinite(z[i, j]):
                ax.text(j, i, f"{z[i, j]:.2f}", ha="center", va="center", color="w" if z[i, j] < 0.6 else "k", fontsize=8)
    ax.set_xticks(range(len(ms)), [f"{m:g}" for m in ms])
    ax.set_yticks(range(len(hs)), [f"{h:g}" for h in hs])
    ax.set(xlabel="model η (inference)", ylabel="simulated human η", title=title)
    fig.colorbar(im, ax=ax)
    return _save(fig, path)


def standard_figures(frame: pl.DataFrame | pl.LazyFrame, out: Path) -> dict[str, Path]:
    """The figures that any results table supports: Fig. 4 and Fig. 3."""
    out, steps = Path(out), M.series_steps(frame)
    return {
        "p_true": fig_p_true(M.p_true_by_step(frame, steps), out / "fig4_p_true.png"),
        "cells": fig_cells(M.cell_true_by_step(frame, steps), out / "fig3_cells.png"),
    }
