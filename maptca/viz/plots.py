"""Training curves and bar charts as PNG files (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - the backend must be chosen first


def plot_curves(history: Sequence[dict[str, float]], x: str, keys: Sequence[str], path: str | Path,
                title: str) -> Path:
    """One panel per metric in `keys` against `x`, from rows of `history`."""
    keys = [k for k in keys if any(k in row for row in history)]
    fig, axes = plt.subplots(1, max(len(keys), 1), figsize=(3.2 * max(len(keys), 1), 2.8), squeeze=False)
    for ax, k in zip(axes[0], keys):
        xs = [row[x] for row in history if k in row]
        ax.plot(xs, [row[k] for row in history if k in row], marker="o", ms=3)
        ax.set_title(k, fontsize=9)
        ax.set_xlabel(x, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


METHOD_COLORS = {"DA-MAT": "#9e9e9e", "TCA": "#4c78a8", "MAP-TCA": "#f58518"}


def plot_success_bars(columns: Sequence[str], cells: dict[str, Sequence[dict]], path: str | Path, title: str,
                      paper: dict[str, Sequence[float | None]] | None = None) -> Path:
    """Grouped bars: per column the success rate of each method with its 95 % interval (`cells[method]` rows
    with ``rate`` and ``ci95``); the paper's rates, when given, as black ticks."""
    methods = list(cells)
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(columns), 3.0))
    for j, m in enumerate(methods):
        xs = [i + (j - (len(methods) - 1) / 2) * width for i in range(len(columns))]
        rates = [c["rate"] for c in cells[m]]
        err = [[r - c["ci95"][0] for r, c in zip(rates, cells[m])], [c["ci95"][1] - r for r, c in zip(rates, cells[m])]]
        ax.bar(xs, rates, width, yerr=err, capsize=2, label=m, color=METHOD_COLORS.get(m))
        for x, p in zip(xs, (paper or {}).get(m, [])):
            if p is not None:
                ax.plot([x - width / 2, x + width / 2], [p, p], color="k", lw=1.2)
    ax.set_xticks(range(len(columns)), columns, fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate", fontsize=8)
    ax.set_title(title + ("  (black: paper)" if paper else ""), fontsize=9)
    ax.legend(fontsize=7, ncol=len(methods))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
