"""Training curves as one PNG of small panels (imitation and PPO runs write one per run)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from unveiler.core.records import atomic_path


def plot_curves(
    curves: Mapping[str, Sequence[float]], x: str, keys: Sequence[str], path: Path, x_label: str, columns: int | None = None, marker: str | None = None
) -> None:
    """One panel per ``keys`` entry, ``curves[key]`` against ``curves[x]``, written atomically
    as a PNG at ``path``; ``columns`` panels per row (all in one row by default)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = columns or len(keys)
    rows = -(-len(keys) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3 * rows))
    for ax, key in zip(np.atleast_1d(axes).flat, keys):
        ax.plot(curves[x], curves[key], marker=marker)
        ax.set_title(key.replace("_", " "))
        ax.set_xlabel(x_label)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)  # named: the temporary file's suffix is not .png
    plt.close(fig)
