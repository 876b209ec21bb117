"""Real-time factor of the pybullet world on the 30-apple, 2-arm tree scenario.

    python benchmarks/bench_physics.py [--seeds 0 1 2] [--time-step 0.004166]

The driver is deliberately simple (good enough for timing, not a policy): the apples are split
at the median height between the two arms (arm 0 the lower half, arm 1 the upper half) and each
idle arm takes the unpicked apple of its half nearest to its gripper. The skeleton comes with the
instance (``Scenario.generate`` fills ``Instance.skeleton``). Prints sim time, wall time, the
real-time factor (sim seconds per wall second), collisions and failed moves per seed.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from marl_harvest.physics.world import PhysicsConfig, PhysicsWorld
from marl_harvest.problem import Instance
from marl_harvest.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "tree_2arm.toml"


def drive(world: PhysicsWorld) -> int:
    """Pick every apple (each arm its own half of the heights, nearest first); return moves."""
    inst = world.instance
    z = inst.targets[:, 2]
    half = np.argsort(np.argsort(z, kind="stable"), kind="stable") >= inst.n_targets // 2
    owner = half.astype(int) if inst.n_arms == 2 else np.zeros(inst.n_targets, int)
    pending = np.ones(inst.n_targets, dtype=bool)  # not yet picked nor being picked

    def start(arm: int) -> None:
        mine = np.flatnonzero(pending & (owner == arm))
        if mine.size:
            d = np.linalg.norm(inst.targets[mine] - world.gripper_position(arm), axis=1)
            j = int(mine[np.argmin(d)])
            pending[j] = False
            world.begin(arm, j)

    moves = 0
    for k in range(inst.n_arms):
        start(k)
    while world.moving:
        for r in world.advance():
            moves += 1
            if r.failed:
                pending[r.target] = True
            start(r.arm)
    return moves


def bench(inst: Instance, config: PhysicsConfig) -> dict[str, float]:
    t0 = time.perf_counter()
    with PhysicsWorld(inst, config) as world:
        t1 = time.perf_counter()
        moves = drive(world)
        wall = time.perf_counter() - t1
        s = world.stats
        if not world.picked.all():
            raise RuntimeError(f"apples left: {np.flatnonzero(~world.picked).tolist()}")
    return {
        "build": t1 - t0,
        "sim": float(s["sim_time"]),
        "wall": wall,
        "moves": moves,
        "collisions": s["collisions"],
        "failed": s["failed_moves"],
        "steps": s["physics_steps"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--time-step", type=float, default=PhysicsConfig().time_step)
    args = ap.parse_args()
    config = PhysicsConfig(time_step=args.time_step)
    scenario = load_scenario(SCENARIO)
    total_sim = total_wall = 0.0
    print(f"tree_2arm, time step {config.time_step:.6g} s")
    for seed in args.seeds:
        (inst,) = scenario.generate(1, seed)
        r = bench(inst, config)
        total_sim += r["sim"]
        total_wall += r["wall"]
        print(
            f"seed {seed}: sim {r['sim']:.2f} s, wall {r['wall']:.3f} s, "
            f"RTF {r['sim'] / r['wall']:.1f}x, moves {r['moves']}, steps {r['steps']}, "
            f"collisions {r['collisions']}, failed {r['failed']} (build {r['build']:.3f} s)"
        )
    print(f"overall RTF {total_sim / total_wall:.1f}x ({total_sim:.1f} sim s / {total_wall:.3f} s)")


if __name__ == "__main__":
    main()
