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
