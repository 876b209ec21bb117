"""Figures people would rather look at than read: training curves from ``metrics.csv``."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

from marl_harvest.atomic import atomic_write
from marl_harvest.errors import HarvestError
from marl_harvest.inputs import MAX_DATA_BYTES, read_file

#: The x axes of :func:`plot_training`: metrics column, divisor, label.
X_AXES = {
    "wall": ("wall_s", 60, "wall time (min, this machine)"),
    "cpu": ("cpu_s", 60, "CPU time of the run (min, one torch thread)"),
    "updates": ("update", 1, "updates"),
}


def plot_training(
    runs: Sequence[str | Path],
    out: str | Path,
    labels: Sequence[str] | None = None,
    references: dict[str, float] | None = None,
    x: str = "wall",
    ratio: bool = False,
) -> Path:
    """Validation (and training) makespan against time for each run folder, one PNG.

    ``references``: horizontal lines, e.g. ``{"nearest_neighbour": 8.15}`` on the same set.
    ``x``: the axis, ``wall`` (minutes), ``cpu`` (the run's CPU minutes: runs with
    ``--clock cpu``) or ``updates``. ``ratio``: the runs trained on a mix of sizes, whose
    validation figure is the mean ratio to nearest neighbour over a grid (and whose training
    makespans, of a different size each update, are left out).
    """
    if x not in X_AXES:
        raise ValueError(f"x must be one of {tuple(X_AXES)}, got {x!r}")
    column, scale, xlabel = X_AXES[x]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    lows = list((references or {}).values())
    for i, run in enumerate(runs):
        rows = metrics_rows(run)
        label = labels[i] if labels else Path(run).name
        if any(not r.get(column) for r in rows):
            raise ValueError(f"{run}: metrics.csv has no {column!r} column (older run)")
        try:
            t = [float(r[column]) / scale for r in rows]
            train = [] if ratio else [float(r["train_makespan"]) for r in rows]
            v = [(ti, float(r["val_makespan"])) for ti, r in zip(t, rows, strict=True)
                 if r["val_makespan"]]  # fmt: skip
        except (KeyError, TypeError, ValueError) as e:
            raise HarvestError(
                f"{run}/metrics.csv: not a training run's metrics ({e!r:.80})"
            ) from None
        if not ratio:
            ax.plot(t, train, alpha=0.25, lw=0.8, color=f"C{i}")
        ax.plot(*zip(*v, strict=True), color=f"C{i}", lw=1.8, label=f"{label} (validation, greedy)")
        lows += [y for _, y in v]
    for j, (name, value) in enumerate((references or {}).items()):
        ax.axhline(value, ls="--", lw=1, color=f"C{len(runs) + j}", label=name)
    ax.set_xlabel(xlabel)
    if ratio:
        ax.set_ylabel("greedy / nearest neighbour (mean over the grid)")
        ax.set_title("training on a mix of sizes: greedy validation")
    else:
        ax.set_ylabel("mean makespan (s)")
        ax.set_title("training: faint = sampled training episodes, bold = greedy validation")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if lows:
        top = max((references or {}).values(), default=min(lows)) * (1.05 if ratio else 1.3)
        ax.set_ylim(min(lows) * (0.99 if ratio else 0.97), top)
    out = Path(out)
    fig.tight_layout()
    fmt = out.suffix.lstrip(".").lower() or "png"
    inputs = [Path(run) / "metrics.csv" for run in runs]
    try:  # a temp file, then a rename: never through a link, never over a run's metrics
        atomic_write(out, lambda f: fig.savefig(f, format=fmt), binary=True, inputs=inputs)
    finally:
        plt.close(fig)
    return out


def metrics_rows(run: str | Path) -> list[dict]:
    """The rows of ``run/metrics.csv``, read through the input gate (a size limit, UTF-8)."""
    path = Path(run) / "metrics.csv"
    data = read_file(path, MAX_DATA_BYTES, "a training run's metrics.csv")
    try:
        return list(csv.DictReader(io.StringIO(data.decode("utf-8"))))
    except (UnicodeDecodeError, csv.Error) as e:
        raise HarvestError(f"{path}: not a training run's metrics ({e!r:.80})") from None
