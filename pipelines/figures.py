"""The reports' figures: one way to write a matplotlib figure as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drivelog import atomic


def save_png(fig: Any, path: Path, dpi: int = 120) -> None:
    """Lay the figure out, write it atomically as PNG to `path`, and free it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)
