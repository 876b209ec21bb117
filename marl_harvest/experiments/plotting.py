"""The experiments' matplotlib parts: a headless backend, atomic PNG writes, and the
velocity x grasp-time heat maps (shared so every grid figure reads the same way).

matplotlib is imported only when a figure is drawn, so computing an experiment does not
need it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest.atomic import atomic_write


def png_path(path_prefix: Path, suffix: str = "") -> Path:
    """``PREFIX{suffix}.png``: an experiment's figure files share its name as their prefix."""
    return path_prefix.with_name(f"{path_prefix.name}{suffix}.png")


def save_figure(fig: Any, path: Path) -> None:
    """Write ``fig`` to ``path`` as a PNG (temp file, then rename) and close it."""
    import matplotlib.pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png"), binary=True)
    plt.close(fig)


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def heatmaps(
    vs: Sequence[float],
    gs: Sequence[float],
    panels: list[tuple[str, np.ndarray, str]],
    at: tuple[int, int],
    title: str,
) -> Any:
    plt = pyplot()
    from matplotlib.patches import Rectangle

    fig, axes = plt.subplots(
        1, len(panels), figsize=(5.2 * len(panels), 4.6), dpi=120, squeeze=False
    )
    for ax, (name, grid, cmap) in zip(axes[0], panels, strict=True):
        z = grid.T  # rows: grasp time, columns: velocity
        finite = z[np.isfinite(z)]
        kw: dict[str, Any] = {}
        if cmap in ("RdBu", "RdBu_r") and finite.size:
            lim = float(np.abs(finite).max()) or 1.0
            kw = {"vmin": -lim, "vmax": lim}
        im = ax.imshow(z, origin="lower", cmap=cmap, aspect="auto", **kw)
        for j in range(len(gs)):
            for i in range(len(vs)):
                if np.isfinite(z[j, i]):
                    rgb = np.array(im.cmap(im.norm(z[j, i]))[:3])
                    dark = float(rgb @ [0.299, 0.587, 0.114]) < 0.5  # light text on dark cells
                    text = f"{z[j, i]:.0f}" if abs(z[j, i]) >= 9.95 else f"{z[j, i]:.1f}"
                    colour = "w" if dark else "k"
                    ax.text(i, j, text, ha="center", va="center", fontsize=6.5, color=colour)
        ax.add_patch(Rectangle((at[0] - 0.5, at[1] - 0.5), 1, 1, fill=False, ec="red", lw=2))
        ax.set_xticks(range(len(vs)), [f"{v:g}" for v in vs])
        ax.set_yticks(range(len(gs)), [f"{g:g}" for g in gs])
        ax.set_xlabel("velocity v (m/s)")
        ax.set_ylabel("grasp time g (s)")
        ax.set_title(name, fontsize=10)
        fig.colorbar(im, ax=ax, shrink=0.85)
    fig.suptitle(f"{title}; red: v = 1, g = 1 (training point)", fontsize=11)
    fig.tight_layout()
    return fig
