"""Real-time factor of the PyBullet backend on the 30-apple, 2-arm tree scenario.

    python benchmarks/bench_physics.py [--seeds 0 1 2] [--time-step 0.004166] [--threads 1]

Each seed is one whole episode of ``harvest_v0``'s pybullet backend (a
:class:`~marl_harvest.backends.pybullet.PhysicsEpisode`) played closed loop by nearest neighbour:
the simulator's rules, the decisions, and the physics. Prints sim time (the physical makespan),
wall time, the real-time factor (sim seconds per wall second), the share of the wall time spent
stepping PyBullet (``PhysicsWorld.advance``), collisions and failed moves. The goal is 50x.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from marl_harvest.backends.control import RuleController, run_episode
from marl_harvest.backends.pybullet import PhysicsEpisode
from marl_harvest.physics.world import PhysicsConfig
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "tree_2arm.toml"


def bench(scenario, inst, config: PhysicsConfig) -> dict[str, float]:
    ep = PhysicsEpisode(scenario, config)
    t0 = time.perf_counter()
    ep.reset(instance=inst)
    world = ep.world
    spent = [0.0]
    advance = world.advance

    def timed(*a, **k):
        t = time.perf_counter()
        try:
            return advance(*a, **k)
        finally:
            spent[0] += time.perf_counter() - t

    world.advance = timed  # count the time in physics; the episode calls it
    run_episode(ep, RuleController(get_solver("nearest_neighbour"), seed=0))
    wall = time.perf_counter() - t0
    out = {
        "sim": float(ep.sim.makespan[0]),
        "wall": wall,
        "physics": spent[0],
        "collisions": ep.record.collisions,
        "failed": ep.record.failed,
        "moves": len(ep.record.moves),
        "truncated": ep.truncated,
    }
    ep.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--time-step", type=float, default=PhysicsConfig().time_step)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    config = PhysicsConfig(time_step=args.time_step)
    scenario = load_scenario(SCENARIO)
    total_sim = total_wall = total_phys = 0.0
    print(f"tree_2arm, nearest_neighbour closed loop, time step {config.time_step:.6g} s")
    for seed in args.seeds:
        (inst,) = scenario.generate(1, seed)
        bench(scenario, inst, config)  # warm-up (imports, first torch calls)
        r = bench(scenario, inst, config)
        total_sim += r["sim"]
        total_wall += r["wall"]
        total_phys += r["physics"]
        print(
            f"seed {seed}: sim {r['sim']:.2f} s, wall {r['wall']:.3f} s, "
            f"RTF {r['sim'] / r['wall']:.1f}x ({100 * r['physics'] / r['wall']:.0f} % stepping "
            f"PyBullet), moves {r['moves']}, collisions {r['collisions']}, failed {r['failed']}"
            + (", TRUNCATED" if r["truncated"] else "")
        )
    print(
        f"overall RTF {total_sim / total_wall:.1f}x ({total_sim:.1f} sim s / {total_wall:.3f} s; "
        f"physics alone {total_sim / total_phys:.1f}x)"
    )


if __name__ == "__main__":
    main()
