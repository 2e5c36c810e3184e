"""Matplotlib for the experiment grid's figures (``figures.py``, ``sweep_figure.py``):
pyplot without a display, and a figure written out as PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend, imported at the first figure rather than
    with this module: importing matplotlib is slow, and a grid draws only at its end."""
    import matplotlib

    # Grids render on machines with no display (CI, a remote box over ssh).
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(plt: Any, fig: Any, out: Path) -> Path:
    """Lay ``fig`` out, write it to ``out`` as PNG, and close it (pyplot keeps every open
    figure alive until then); return ``out``."""
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
