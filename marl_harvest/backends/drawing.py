"""``render_mode="rgb_array"`` for the analytic backend: the episode's state as an image.

A side view (x, z) of the platform: apples coloured by state (red free, arm colour while an
arm picks it, grey picked), each arm's SCARA reach drawn as a line from its rail to where its
gripper is (or is going), and on the right each arm's zone on the rail, which is what the
collision rule is about. Drawn with matplotlib's Agg canvas, so it needs no display.
"""

from __future__ import annotations

import numpy as np

from marl_harvest.problem import Instance
from marl_harvest.sim import HarvestSim


def draw_state(sim: HarvestSim, instance: Instance, b: int = 0, size=(480, 320)) -> np.ndarray:
    """(H, W, 3) uint8 picture of instance ``b`` of ``sim`` now."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    np_ = sim.ops.numpy
    free, picking, _ = (np_(x[b]) for x in sim.target_status())
    busy, lo, hi = (np_(x[b]) for x in sim.zones())
    pos = np_(sim.pos[b])
    t = instance.targets
    fig = Figure(figsize=(size[0] / 80, size[1] / 80), dpi=80)
    FigureCanvasAgg(fig)
    ax, rail = fig.subplots(1, 2, gridspec_kw={"width_ratios": [4, 1]})
    colours = [f"C{k}" for k in range(instance.n_arms)]
    current = np_(sim.current[b])
    col = np.array(["0.6"] * len(t), dtype=object)
    col[free] = "red"
    for k in range(instance.n_arms):
        if busy[k] and current[k] < len(t):
            col[current[k]] = colours[k]
    ax.scatter(t[:, 0], t[:, 2], c=list(col), s=25, edgecolors="k", linewidths=0.3)
    for k, home in enumerate(instance.homes):
        ax.plot([home[0], pos[k, 0]], [pos[k, 2], pos[k, 2]], color=colours[k], lw=3)
        rail.add_patch(
            matplotlib.patches.Rectangle(
                (k, lo[k]), 0.8, max(hi[k] - lo[k], 0.01), color=colours[k]
            )
        )
    zs = np.concatenate([t[:, 2], instance.homes[:, 2]])
    for a in (ax, rail):
        a.set_ylim(zs.min() - 0.05, zs.max() + 0.05)
    rail.set_xlim(-0.2, instance.n_arms)
    rail.set_xticks(
        [k + 0.4 for k in range(instance.n_arms)], [f"arm_{k}" for k in range(instance.n_arms)]
    )
    rail.set_title("zones", fontsize=8)
    ax.set_title(
        f"t = {float(np_(sim.now)[b]):.2f} s, makespan {float(np_(sim.makespan)[b]):.2f} s",
        fontsize=8,
    )
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("z (m)", fontsize=8)
    fig.tight_layout()
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
