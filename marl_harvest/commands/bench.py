"""``marl-harvest bench``: throughput figures, one subcommand each.

  marl-harvest bench sim           the batched simulator and the AEC env (also plain ``bench``)
  marl-harvest bench solvers       solve time per instance of each method
  marl-harvest bench policy PATH   greedy inference time of a policy file against OR-Tools
  marl-harvest bench envs          every environment API's agent-steps per second
  marl-harvest bench training      training throughput of this code

Figures, not tests: the machine is shared and noisy, so each figure is the best of a
few repeats, and the batched figure is printed beside the AEC one from the same run.
An agent-step is one decision of one arm in one instance (a target or WAIT), with the
legal-action mask computed for the next decision.

The sizes are bounded (:data:`MAX_BENCH_TARGETS` and the products below it) so that a run
finishes: an episode is about ``targets`` steps and each step works over every target.
The old spellings, ``bench --solvers N,...``, ``bench --policy PATH``, ``bench --envs`` and
``bench --training F``, run the same subcommands. Training speed against another git revision
is a developer tool of the repository: ``python benchmarks/bench_training.py --against REV``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_harvest.argtypes import (
    arm_count,
    instance_count,
    positive_int,
    target_count,
    target_counts,
    time_limit,
)
from marl_harvest.errors import HarvestError
from marl_harvest.experiments.common import format_time
from marl_harvest.scenario import Scenario

#: The most targets per instance any bench subcommand runs at.
MAX_BENCH_TARGETS = 1000
#: bench sim: batch x targets^2 at most this (a repeat is ~targets steps over batch x targets
#: entries each): 1,024 instances up to 128 targets, 16 at 1,000.
MAX_SIM_WORK = 1 << 24
#: bench sim: AEC episodes x targets at most this (the AEC figure's steps per repeat).
MAX_AEC_STEPS = 10_000
#: bench envs: batch x targets of the batched envs at most this (1,024 up to 128 targets).
MAX_ENV_ENTRIES = 1 << 17
#: bench solvers / bench policy: instances per target count at most this.
MAX_BENCH_COUNT = 100
#: The target counts bench solvers and bench policy measure by default.
DEFAULT_SIZES = (10, 20, 50, 100)
#: The scenarios bench training measures by default (shipped scenario names).
TRAINING_SCENARIOS = ("cube10_2arm", "cube20_2arm")


@dataclass
class BenchResult:
    name: str
    steps: int
    seconds: float

    @property
    def rate(self) -> float:
        return self.steps / self.seconds


def _scored_rule(sim):
    """A cheap deterministic rule: the legal action with the highest fixed per-target score."""
    scores = sim.targets[..., 0] * 7.31 % 1.0  # a fixed, instance-dependent order of targets
    scores = torch.cat([scores, torch.full_like(scores[:, :1], -1.0)], 1)

    def decide(mask: torch.Tensor) -> torch.Tensor:
        return torch.where(mask, scores, -2.0).argmax(1)

    return decide


def bench_batched(
    batch: int = 1024,
    n: int = 20,
    m: int = 2,
    repeats: int = 5,
    dtype: torch.dtype = torch.float64,
    threads: int = 1,
) -> tuple[BenchResult, BenchResult]:
    """Agent-steps per second of HarvestSim over whole episodes at batch size ``batch``.

    Returns two figures from the same runs: time in the simulator alone (``step`` and the
    next ``action_mask``), and end to end with a cheap decision rule in the loop.
    """
    from marl_harvest.sim import HarvestSim

    torch.set_num_threads(threads)
    insts = Scenario(name="bench", arms=m, targets=n).generate(batch, seed=0)
    best_sim = best_all = None
    label = f"B={batch} n={n} m={m} {str(dtype).removeprefix('torch.')} {threads}thr"
    for _ in range(repeats):
        sim = HarvestSim.from_instances(insts, dtype=dtype)
        decide = _scored_rule(sim)
        steps, t_sim = 0, 0.0
        t0 = time.perf_counter()
        mask = sim.action_mask()
        t_sim += time.perf_counter() - t0
        while not bool(sim.done.all()):
            steps += int((~sim.done).sum())
            action = decide(mask)
            t1 = time.perf_counter()
            sim.step(action)
            mask = sim.action_mask()
            t_sim += time.perf_counter() - t1
        t_all = time.perf_counter() - t0
        r_sim = BenchResult(f"simulator  {label}", steps, t_sim)
        r_all = BenchResult(f"with rule  {label}", steps, t_all)
        best_sim = r_sim if best_sim is None or r_sim.rate > best_sim.rate else best_sim
        best_all = r_all if best_all is None or r_all.rate > best_all.rate else best_all
    return best_sim, best_all


def bench_aec(n: int = 20, m: int = 2, episodes: int = 30, repeats: int = 3) -> BenchResult:
    """AEC ``env.step`` calls per second (random legal actions, ``observe`` via ``last()``)."""
    from marl_harvest import harvest_v0

    env = harvest_v0.env(scenario=Scenario(name="bench", arms=m, targets=n))
    rng = np.random.default_rng(0)
    best = None
    for _ in range(repeats):
        steps = 0
        t0 = time.perf_counter()
        for ep in range(episodes):
            env.reset(seed=ep)
            for _agent in env.agent_iter():
                obs, _, term, trunc, _ = env.last()
                if term or trunc:
                    env.step(None)
                    continue
                legal = np.flatnonzero(obs["action_mask"])
                env.step(int(legal[rng.integers(len(legal))]))
                steps += 1
        dt = time.perf_counter() - t0
        r = BenchResult(f"AEC env n={n} m={m}", steps, dt)
        best = r if best is None or r.rate > best.rate else best
    return best


def bench_sim(batch: int = 1024, n: int = 20, m: int = 2, episodes: int = 30) -> list[BenchResult]:
    """Print the figures; the first line is the headline (simulator, float64, one thread)."""
    results = []
    with torch.inference_mode():
        for dtype, threads in ((torch.float64, 1), (torch.float32, 1), (torch.float64, 2)):
            for r in bench_batched(batch, n, m, dtype=dtype, threads=threads):
                results.append(r)
                _print(r)
        torch.set_num_threads(1)
        results.append(bench_aec(n, m, episodes))
        _print(results[-1])
    return results


# ---------------------------------------------------------------------- environment APIs
# Each runner returns ``run(seconds) -> agent-steps per second`` with random legal actions
# (uniform over the mask). An agent-step is one decision of one (sub-)environment: one AEC
# ``step`` call (dead-agent steps included), one parallel ``step`` call (the arm to act chooses,
# the others send WAIT), or one row of a batched step (B per call, minus rows restarting).


def aec_runner(make: Any) -> Any:
    """A function running the AEC env ``make()`` with random legal actions for ``seconds``."""
    env = make()
    rng = np.random.default_rng(0)
    state = {"seed": 0}

    def run(seconds: float) -> float:
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            env.reset(seed=state["seed"])
            state["seed"] += 1
            for _agent in env.agent_iter():
                obs, _, term, trunc, _ = env.last()
                if term or trunc:
                    env.step(None)
                else:
                    env.step(int(rng.choice(np.flatnonzero(obs["action_mask"]))))
                steps += 1
        return steps / (time.perf_counter() - t0)

    return run


def parallel_runner(make: Any) -> Any:
    """The same for a PettingZoo parallel env: one ``step`` call is one agent-step."""
    env = make()
    rng = np.random.default_rng(0)
    state = {"seed": 0}

    def run(seconds: float) -> float:
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            obs, _ = env.reset(seed=state["seed"])
            state["seed"] += 1
            while env.agents:
                actions = {
                    a: int(rng.choice(np.flatnonzero(o["action_mask"]))) for a, o in obs.items()
                }
                obs, *_ = env.step(actions)
                steps += 1
        return steps / (time.perf_counter() - t0)

    return run


def torchrl_runner(env: Any, rows: int) -> Any:
    """A TorchRL env (batched or not) stepped with ``rand_action`` (the mask-aware spec) and
    ``step_and_maybe_reset``; ``rows`` agent-steps per step (the batch size)."""
    td = env.reset()

    def run(seconds: float) -> float:
        nonlocal td
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            td = env.rand_action(td)
            _, td = env.step_and_maybe_reset(td)
            steps += rows
        return steps / (time.perf_counter() - t0)

    return run


def vector_runner(env: Any) -> Any:
    """A Gymnasium vector env with random legal actions (argmax of uniform noise on the mask);
    rows that restart (NEXT_STEP autoreset) are not counted."""
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    ended = np.zeros(env.num_envs, dtype=bool)

    def run(seconds: float) -> float:
        nonlocal obs, ended
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            mask = obs["action_mask"]
            actions = np.argmax(rng.random(mask.shape) * mask, 1)
            obs, _, term, trunc, _ = env.step(actions)
            steps += int((~ended).sum())
            ended = term | trunc
        return steps / (time.perf_counter() - t0)

    return run


def bench_envs(
    n: int = 20, m: int = 2, batch: int = 1024, seconds: float = 1.0, rounds: int = 3
) -> str:
    """Agent-steps/s of every environment API, as one Markdown table, in one run, one thread.

    The envs run in turns, ``rounds`` times ``seconds`` each, and each keeps its best round, so
    a noisy machine hurts all alike. Ratios are to the harvest_v0 AEC env.
    """
    import warnings

    from marl_harvest import harvest_v0
    from marl_harvest.envs.vector import HarvestVectorEnv

    torch.set_num_threads(1)
    sc = Scenario(name=f"bench{n}", arms=m, targets=n)
    name = f"harvest_v0 (n = {n}, m = {m})"
    runs: dict[tuple[str, str], Any] = {
        (name, "AEC"): aec_runner(lambda: harvest_v0.env(scenario=sc)),
        (name, "parallel"): parallel_runner(lambda: harvest_v0.parallel_env(scenario=sc)),
    }
    try:
        from torchrl.envs import PettingZooWrapper

        from marl_harvest.envs.torchrl_env import HarvestTorchRLEnv

        runs[name, f"TorchRL batched env, B = {batch}"] = torchrl_runner(
            HarvestTorchRLEnv(sc, batch_size=batch, seed=0), batch
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "tested with PettingZoo 1.24.3"
            pz = PettingZooWrapper(
                harvest_v0.parallel_env(scenario=sc),
                use_mask=True, categorical_actions=True, return_state=True, seed=0,
            )  # fmt: skip
        runs[name, "TorchRL PettingZooWrapper (parallel)"] = torchrl_runner(pz, 1)
    except ImportError as e:
        print(f"(TorchRL envs not measured: {e})", file=sys.stderr)
    runs[f"Harvest-v0 single policy (n = {n}, m = {m})", f"Gymnasium vector env, B = {batch}"] = (
        vector_runner(HarvestVectorEnv(sc, num_envs=batch))
    )
    try:
        from pettingzoo.classic import connect_four_v3

        runs["connect_four_v3", "AEC"] = aec_runner(connect_four_v3.env)
    except ImportError as e:  # pettingzoo[classic] needs pygame
        print(f"(connect_four_v3 not measured: {e})", file=sys.stderr)
    best = dict.fromkeys(runs, 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(rounds):
            for key, run in runs.items():
                best[key] = max(best[key], run(seconds))
    ref = best[name, "AEC"]
    lines = ["| env | API | agent-steps/s | ratio to harvest_v0 AEC |", "|---|---|---:|---:|"]
    for (env_name, api), rate in best.items():
        lines.append(f"| {env_name} | {api} | {rate:,.0f} | {rate / ref:.2f} |")
    return "\n".join(lines)


#: Where each exact method still runs in reasonable time (largest n at m = 2).
SOLVER_LIMITS = {"exact": 20, "relaxed_bound": 16}


def bench_solvers(
    ns: tuple[int, ...] = (10, 20, 50, 100),
    m: int = 2,
    count: int = 10,
    methods: tuple[str, ...] = (
        "random",
        "divide",
        "nearest_neighbour",
        "ortools",
        "exact",
        "relaxed_bound",
    ),  # fmt: skip
    time_limit: float | None = None,
) -> str:
    """Mean solve time per instance of each method for each n, in one run, as a Markdown table.

    Batched methods solve the ``count`` instances in one batch (time / count); the others
    one by one. Methods missing from this build are left out.
    """
    from marl_harvest.solvers import SOLVERS, get_solver

    torch.set_num_threads(1)
    methods = tuple(k for k in methods if k.removesuffix("+ls") in SOLVERS)
    rows = {k: {} for k in methods}
    for n in ns:
        insts = Scenario(name="bench", arms=m, targets=n).generate(count, seed=0)
        for k in methods:
            if n > SOLVER_LIMITS.get(k, 10**9):
                continue
            solver = get_solver(k, time_limit)
            if getattr(solver, "batched", False):
                solver.solve(insts[:1], seed=0)  # warm-up: first calls pay for imports, caches
            plans = solver.solve(insts, seed=0)
            rows[k][n] = float(np.mean([p.solve_time_s for p in plans]))
    head = "| method | " + " | ".join(f"n = {n}" for n in ns) + " |"
    lines = [head, "|---|" + "---|" * len(ns)]
    for k in methods:
        cells = [format_time(rows[k][n]) if n in rows[k] else "–" for n in ns]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bench_policy(
    path: str, ns: tuple[int, ...] = (10, 20, 50, 100), m: int = 2, count: int = 10,
    ortools_limit: float = 1.0,
) -> str:  # fmt: skip
    """Greedy inference time per instance of a policy file against OR-Tools, one thread.

    ``one by one``: each instance decoded alone (latency); ``batched``: all ``count`` at once
    (time / count). OR-Tools gets ``ortools_limit`` seconds per instance, as in the tables.
    """
    from marl_harvest.policies import load_policy
    from marl_harvest.policies.decoding import solve
    from marl_harvest.solvers import get_solver

    torch.set_num_threads(1)
    policy = load_policy(path)
    lines = ["| n | policy greedy, one by one | policy greedy, batched | policy best of 8 "
             "symmetries, one by one | ortools |", "|---|---|---|---|---|"]  # fmt: skip
    for n in ns:
        insts = Scenario(name="bench", arms=m, targets=n).generate(count, seed=0)
        with torch.inference_mode():
            solve(policy, insts[:1])  # warm-up
            t0 = time.perf_counter()
            for inst in insts:
                solve(policy, [inst])
            single = (time.perf_counter() - t0) / count
            t0 = time.perf_counter()
            solve(policy, insts)
            batched = (time.perf_counter() - t0) / count
            t0 = time.perf_counter()
            for inst in insts[: max(1, count // 2)]:
                solve(policy, [inst], augment=True)
            aug = (time.perf_counter() - t0) / max(1, count // 2)
        ort = get_solver("ortools", ortools_limit).solve(insts[:2])
        ort_t = float(np.mean([p.solve_time_s for p in ort]))
        cells = [format_time(t) for t in (single, batched, aug, ort_t)]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: The training measurement, run by a fresh interpreter each time: ``scenario formulation
#: updates threads [sample_size]`` on the command line; prints ``[clock, [seconds, ...]]``, the
#: clock column of metrics.csv after each update. It uses only ``TrainConfig`` and ``train``,
#: so benchmarks/bench_training.py runs it on an older revision's package too.
TRAIN_PROBE = """
import csv, json, sys, tempfile
from marl_harvest.train import TrainConfig, train
scenario, formulation = sys.argv[1], sys.argv[2]
updates, threads, sample = int(sys.argv[3]), int(sys.argv[4]), sys.argv[5:]
size = {"sample_size": int(sample[0])} if sample else {}
with tempfile.TemporaryDirectory() as d:
    train(TrainConfig(scenario=scenario, formulation=formulation, updates=updates + 1,
                      val_every=10**9, out=d, threads=threads, **size))
    rows = list(csv.DictReader(open(d + "/metrics.csv")))
clock = "cpu_s" if rows[0].get("cpu_s") else "wall_s"
print(json.dumps([clock, [float(r[clock]) for r in rows]]))
"""


def train_probe(code: Path | None, scenario: str, formulation: str, updates: int,
                threads: int, sample_size: int | None = None) -> tuple[str, float]:  # fmt: skip
    """Seconds per update (the first, warm-up update left out) of a fresh training process
    running the package found under ``code`` (None: this package), and the clock's name."""
    import json
    import os
    import subprocess

    env = dict(os.environ)
    # -P: the working directory is not put first on sys.path, so PYTHONPATH decides the code.
    env["PYTHONPATH"] = str(code if code is not None else Path(__file__).resolve().parents[2])
    args = [sys.executable, "-P", "-c", TRAIN_PROBE, scenario, formulation, str(updates),
            str(threads), *([str(sample_size)] if sample_size else [])]  # fmt: skip
    try:
        out = subprocess.run(args, env=env, capture_output=True, text=True, check=True).stdout
    except subprocess.CalledProcessError as e:
        last = (e.stderr.strip().splitlines() or [f"exit status {e.returncode}"])[-1]
        raise HarvestError(f"training on {scenario} failed: {last}") from None
    clock, times = json.loads(out.strip().splitlines()[-1])
    return clock, (times[-1] - times[0]) / updates


def bench_training(
    scenarios: Sequence[str] | None = None,
    updates: int = 3,
    formulation: str = "multi",
    rounds: int = 1,
    threads: int = 1,
    sample_size: int | None = None,
) -> str:
    """Training throughput (episodes per second) of this code's default config, each
    measurement in a fresh process, best of ``rounds``. ``scenarios``: TOML paths (default
    :data:`TRAINING_SCENARIOS`); ``sample_size``: episodes per update (default: the config's).
    """
    from marl_harvest.data import scenario_path
    from marl_harvest.scenario import load_scenario
    from marl_harvest.train import TrainConfig

    paths = [str(p) for p in scenarios or [scenario_path(s) for s in TRAINING_SCENARIOS]]
    for p in paths:  # a bad file is one line here, not a traceback from the child
        load_scenario(p)
    episodes = sample_size or TrainConfig().sample_size
    lines = ["| scenario | episodes / s | s / update |", "|---|---|---|"]
    clock = ""
    for sc in paths:
        best = float("inf")
        for _ in range(rounds):
            clock, t = train_probe(None, sc, formulation, updates, threads, sample_size)
            best = min(best, t)
        lines.append(f"| {Path(sc).stem} | {episodes / best:,.0f} | {best:.2f} |")
    unit = "CPU" if clock == "cpu_s" else "wall"
    return (
        "\n".join(lines) + f"\n({unit} seconds per update, {threads} thread(s), best of {rounds})"
    )


def _print(r: BenchResult) -> None:
    print(
        f"{r.name:<38} {r.rate:>12,.0f} steps/s  ({r.steps:,} steps in {r.seconds:.3f} s)",
        flush=True,
    )


# ----------------------------------------------------------------------------- the command


def _check_sizes(mode: str, flag: str, sizes: Sequence[int]) -> None:
    for n in sizes:
        if n > MAX_BENCH_TARGETS:
            raise HarvestError(
                f"{flag} {n}: bench {mode} runs at most {MAX_BENCH_TARGETS:,} targets"
            )


def _check_product(
    mode: str, flag: str, value: int, n: int, per_target: int, limit: int, what: str
) -> None:
    """``value`` x ``n`` ** ``per_target`` at most ``limit``; the error names the most that fits."""
    if value * n**per_target > limit:
        raise HarvestError(
            f"{flag} {value} at --targets {n}: bench {mode} runs at most {what} = {limit:,}; "
            f"at {n} targets use {flag} {limit // n**per_target} or less"
        )


def _check_count(mode: str, count: int) -> None:
    if count > MAX_BENCH_COUNT:
        raise HarvestError(
            f"--count {count}: bench {mode} runs at most {MAX_BENCH_COUNT} instances per size"
        )


def cmd_sim(args: argparse.Namespace) -> int:
    _check_sizes("sim", "--targets", [args.targets])
    _check_product("sim", "--batch", args.batch, args.targets, 2, MAX_SIM_WORK, "batch x targets^2")
    _check_product(
        "sim", "--episodes", args.episodes, args.targets, 1, MAX_AEC_STEPS, "episodes x targets"
    )
    bench_sim(batch=args.batch, n=args.targets, m=args.arms, episodes=args.episodes)
    return 0


def cmd_solvers(args: argparse.Namespace) -> int:
    _check_sizes("solvers", args.sizes_flag, args.sizes)
    _check_count("solvers", args.count)
    print(f"solve time per instance, m = {args.arms}, {args.count} instances per n, 1 thread")
    print(bench_solvers(args.sizes, m=args.arms, count=args.count, time_limit=args.time_limit))
    return 0


def cmd_policy(args: argparse.Namespace) -> int:
    from marl_harvest.solvers.policy_solver import PolicySolver, check_arm_count

    _check_sizes("policy", args.sizes_flag, args.sizes)
    _check_count("policy", args.count)
    check_arm_count(PolicySolver(args.path).policy, args.path, args.arms, "--arms")
    print(f"greedy inference per instance, m = {args.arms}, {args.count} instances, 1 thread")
    limit = args.time_limit if args.time_limit is not None else 1.0
    print(bench_policy(args.path, args.sizes, m=args.arms, count=args.count, ortools_limit=limit))
    return 0


def cmd_envs(args: argparse.Namespace) -> int:
    _check_sizes("envs", "--targets", [args.targets])
    _check_product(
        "envs", "--batch", args.batch, args.targets, 1, MAX_ENV_ENTRIES, "batch x targets"
    )
    print(f"agent-steps/s, random legal actions, n = {args.targets}, m = {args.arms}, 1 thread")
    print(bench_envs(args.targets, args.arms, args.batch, args.seconds, args.rounds))
    return 0


def _against(rev: str) -> None:
    """``--against REV`` (training against a git revision) is repository tooling now."""
    raise HarvestError(
        f"--against {rev}: bench training measures this code only; to compare with a git "
        f"revision run python benchmarks/bench_training.py --against {rev} in a checkout"
    )


def cmd_training(args: argparse.Namespace) -> int:
    if args.against is not None:
        _against(args.against)
    print(f"training throughput, default config, {args.threads} thread(s)")
    scenarios = [s for s in args.scenarios.split(",") if s] if args.scenarios else None
    print(
        bench_training(
            scenarios, formulation=args.formulation, rounds=args.rounds, threads=args.threads
        )
    )
    return 0


def _sim_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "sim",
        help="the batched simulator and the AEC env (the default)",
        description="Agent-steps per second of the batched simulator (float64 and float32, 1 "
        "and 2 threads; alone and with a cheap rule) and of the AEC env, whole episodes. "
        f"Sizes: at most {MAX_BENCH_TARGETS:,} targets, batch x targets^2 at most "
        f"{MAX_SIM_WORK:,} (1,024 instances up to {math.isqrt(MAX_SIM_WORK // 1024)} targets), "
        "episodes x targets at most "
        f"{MAX_AEC_STEPS:,}.",
    )
    p.add_argument(
        "--batch",
        type=instance_count,
        default=1024,
        metavar="B",
        help="instances simulated at once (default 1024)",
    )
    p.add_argument(
        "--targets",
        type=target_count,
        default=20,
        metavar="N",
        help=f"targets per instance, 1..{MAX_BENCH_TARGETS} (default 20)",
    )
    p.add_argument("--arms", type=arm_count, default=2, metavar="M", help="arms (default 2)")
    p.add_argument(
        "--episodes", type=positive_int, default=30, help="AEC episodes per repeat (default 30)"
    )
    p.set_defaults(bench_run=cmd_sim)
    return p


def _sizes_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--sizes",
        type=target_counts,
        default=DEFAULT_SIZES,
        metavar="N,N,...",
        help=f"target counts, each 1..{MAX_BENCH_TARGETS} (default 10,20,50,100)",
    )
    p.add_argument(
        "--count",
        type=instance_count,
        default=10,
        help=f"instances per size, 1..{MAX_BENCH_COUNT} (default 10)",
    )
    p.add_argument("--arms", type=arm_count, default=2, metavar="M", help="arms (default 2)")
    p.set_defaults(sizes_flag="--sizes")


def _solvers_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "solvers",
        help="solve time per instance of each method",
        description="Mean solve time per instance of each method at each size, one thread, "
        "as a Markdown table (batched methods solve the instances in one batch).",
    )
    _sizes_flags(p)
    p.add_argument(
        "--time-limit",
        type=time_limit,
        metavar="S",
        help="seconds per instance for ortools and exact (default: theirs)",
    )
    p.set_defaults(bench_run=cmd_solvers)
    return p


def _policy_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "policy",
        help="greedy inference time of a policy file against OR-Tools",
        description="Greedy inference time per instance of a policy file (one by one, "
        "batched, best of 8 symmetries) against OR-Tools, one thread, as a Markdown table.",
    )
    p.add_argument("path", metavar="PATH", help="a policy file (.pt)")
    _sizes_flags(p)
    p.add_argument(
        "--time-limit",
        type=time_limit,
        metavar="S",
        help="OR-Tools' seconds per instance (default 1)",
    )
    p.set_defaults(bench_run=cmd_policy)
    return p


def _envs_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "envs",
        help="every environment API's agent-steps per second",
        description="Agent-steps per second of every environment API (AEC, parallel, the "
        "TorchRL and Gymnasium batched envs, connect_four_v3 where it imports) with random "
        "legal actions, in turns, best round kept, as a Markdown table. Sizes: at most "
        f"{MAX_BENCH_TARGETS:,} targets, batch x targets at most {MAX_ENV_ENTRIES:,}.",
    )
    p.add_argument(
        "--targets",
        type=target_count,
        default=20,
        metavar="N",
        help=f"targets per instance, 1..{MAX_BENCH_TARGETS} (default 20)",
    )
    p.add_argument("--arms", type=arm_count, default=2, metavar="M", help="arms (default 2)")
    p.add_argument(
        "--batch",
        type=instance_count,
        default=1024,
        metavar="B",
        help="batch size of the batched envs (default 1024)",
    )
    p.add_argument(
        "--seconds",
        type=time_limit,
        default=1.0,
        metavar="S",
        help="seconds per env and round (default 1)",
    )
    p.add_argument("--rounds", type=positive_int, default=3, help="rounds, best kept (default 3)")
    p.set_defaults(bench_run=cmd_envs)
    return p


def _training_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "training",
        help="training throughput of this code",
        description="Training throughput (episodes per second) of the default config, each "
        "measurement a fresh process. Against another git revision: python "
        "benchmarks/bench_training.py --against REV (in a checkout).",
    )
    p.add_argument(
        "formulation",
        nargs="?",
        choices=["multi", "single"],
        default="multi",
        help="the policy formulation (default multi)",
    )
    p.add_argument(
        "--scenarios",
        metavar="TOML,...",
        help="scenario files (default: the shipped cube10_2arm, cube20_2arm)",
    )
    p.add_argument("--rounds", type=positive_int, default=3, help="rounds, best kept (default 3)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--against", help=argparse.SUPPRESS)  # refused: see benchmarks/
    p.set_defaults(bench_run=cmd_training)
    return p


SUBCOMMANDS: dict[str, Callable[[Any], argparse.ArgumentParser]] = {
    "sim": _sim_parser,
    "solvers": _solvers_parser,
    "policy": _policy_parser,
    "envs": _envs_parser,
    "training": _training_parser,
}

#: The old spellings: each flag of the old single ``bench`` parser, its type and action. A
#: run without a subcommand maps them onto one (see :func:`_old_spelling`).
OLD_FLAGS: dict[str, dict[str, Any]] = {
    "--batch": {"type": instance_count},
    "--targets": {"type": target_count},
    "--arms": {"type": arm_count},
    "--episodes": {"type": positive_int},
    "--solvers": {"type": target_counts},
    "--count": {"type": instance_count},
    "--time-limit": {"type": time_limit},
    "--policy": {},
    "--training": {"choices": ["multi", "single"]},
    "--against": {},
    "--scenarios": {},
    "--threads": {"type": positive_int},
    "--envs": {"action": "store_true"},
    "--seconds": {"type": time_limit},
    "--rounds": {"type": positive_int},
}
#: The old flags that chose a subcommand (of the same name), in the old order of precedence;
#: none of them: sim.
OLD_MODES = ("envs", "policy", "training", "solvers")


def _old_spelling(old: dict[str, Any], parsers: dict[str, Any]) -> argparse.Namespace:
    """The subcommand an old spelling means, with its flags: ``--solvers N,..`` is
    ``solvers --sizes N,..`` (with ``--policy``, ``policy PATH --sizes N,..``)."""
    if "against" in old:
        _against(old["against"])
    mode = next((m for m in OLD_MODES if m in old), "sim")
    old.pop("envs", None)
    positional = [old.pop(mode)] if mode in ("policy", "training") else []
    args = parsers[mode].parse_args(["--", *positional] if positional else [])
    if "solvers" in old:
        args.sizes, args.sizes_flag = old.pop("solvers"), "--solvers"
    for key, value in old.items():
        if not hasattr(args, key):
            flag = "--" + key.replace("_", "-")
            raise HarvestError(
                f"{flag} does not apply to bench {mode} "
                f"(marl-harvest bench {mode} --help lists its flags)"
            )
        setattr(args, key, value)
    return args


def cmd_bench(args: argparse.Namespace) -> int:
    old = {k.removeprefix("old_"): v for k, v in vars(args).items() if k.startswith("old_")}
    if args.bench_command is None:
        mapped = _old_spelling(old, args.bench_parsers)
        return mapped.bench_run(mapped)
    if old:
        flag = "--" + next(iter(old)).replace("_", "-")
        raise HarvestError(
            f"{flag} comes after the subcommand: marl-harvest bench {args.bench_command} {flag} ..."
        )
    return args.bench_run(args)


def add_commands(sub: Any) -> None:
    b = sub.add_parser(
        "bench",
        help="throughput figures: bench sim | solvers | policy | envs | training",
        description="Throughput figures, one subcommand each (plain bench: bench sim). "
        "marl-harvest bench SUBCOMMAND --help lists its flags and the sizes it accepts.",
        epilog="The old spellings still work: bench [--batch B --targets N --arms M "
        "--episodes E] (sim), bench --solvers N,... [--count C --time-limit S] (solvers), "
        "bench --policy PATH [--solvers N,...] (policy), bench --envs (envs), "
        "bench --training multi|single (training).",
    )
    modes = b.add_subparsers(dest="bench_command", title="subcommands", metavar="SUBCOMMAND")
    parsers = {name: make(modes) for name, make in SUBCOMMANDS.items()}
    for flag, spec in OLD_FLAGS.items():
        b.add_argument(
            flag,
            dest="old_" + flag[2:].replace("-", "_"),
            default=argparse.SUPPRESS,
            help=argparse.SUPPRESS,
            **spec,
        )
    b.set_defaults(func=cmd_bench, bench_parsers=parsers)
