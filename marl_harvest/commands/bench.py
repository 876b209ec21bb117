"""``marl-harvest bench``: throughput of the batched simulator and of the AEC environment.

Figures, not tests: the machine is shared and noisy, so each figure is the best of a
few repeats, and the batched figure is printed beside the AEC one from the same run.
An agent-step is one decision of one arm in one instance (a target or WAIT), with the
legal-action mask computed for the next decision.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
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
from marl_harvest.scenario import Scenario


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


def main(batch: int = 1024, n: int = 20, m: int = 2, episodes: int = 30) -> list[BenchResult]:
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
        cells = [_ms(rows[k][n]) if n in rows[k] else "–" for n in ns]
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
        lines.append(f"| {n} | {_ms(single)} | {_ms(batched)} | {_ms(aug)} | {_ms(ort_t)} |")
    return "\n".join(lines)


#: Run by a fresh interpreter for each training measurement, so that the code under test (this
#: checkout, or an older revision's files on PYTHONPATH) is the only thing that differs.
_TRAIN_PROBE = """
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


def _code_at(revision: str, into: Path) -> Path:
    """The package as it was at git ``revision``, extracted under ``into`` (for --against)."""
    import io
    import subprocess
    import tarfile

    from marl_harvest.problem import HarvestError

    root = Path(__file__).resolve().parents[2]
    try:
        top = subprocess.run(["git", "-C", str(root), "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
        archive = subprocess.run(["git", "-C", top, "archive", revision, "marl_harvest"],
                                 capture_output=True, check=True).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as e:
        err = getattr(e, "stderr", b"") or b""
        why = (err.decode(errors="replace") if isinstance(err, bytes) else err).strip()
        raise HarvestError(
            f"--against {revision}: not a git revision of this checkout "
            f"({(why.splitlines() or [str(e)])[0]})"
        ) from None
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def _train_probe(code: Path | None, scenario: str, formulation: str, updates: int,
                 threads: int, sample_size: int | None = None) -> tuple[str, float]:  # fmt: skip
    """Seconds per update (the first, warm-up update left out) of a fresh training process."""
    import json
    import os
    import subprocess

    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code)
    else:  # this checkout's package, whatever the working directory
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    # -P: the working directory is not put first on sys.path, so PYTHONPATH decides the code.
    args = [
        sys.executable,
        "-P",
        "-c",
        _TRAIN_PROBE,
        scenario,
        formulation,
        str(updates),
        str(threads),
    ]
    args += [str(sample_size)] if sample_size else []
    out = subprocess.run(args, env=env, capture_output=True, text=True, check=True).stdout
    clock, times = json.loads(out.strip().splitlines()[-1])
    return clock, (times[-1] - times[0]) / updates


def bench_training(
    scenarios: tuple[str, ...] = ("scenarios/cube10_2arm.toml", "scenarios/cube20_2arm.toml"),
    updates: int = 3,
    formulation: str = "multi",
    against: str | None = None,
    rounds: int = 1,
    threads: int = 1,
    sample_size: int | None = None,
) -> str:
    """Training throughput (episodes per second) of the default config, each measurement in a
    fresh process. ``against``: also the code of that git revision, in alternating turns in the
    same run (best of ``rounds`` each), and the ratio. ``sample_size``: episodes per update
    (default: the config's)."""
    import tempfile

    from marl_harvest.train import TrainConfig

    episodes = sample_size or TrainConfig().sample_size
    with tempfile.TemporaryDirectory() as tmp:
        old = _code_at(against, Path(tmp)) if against else None
        head = "| scenario | episodes / s | s / update |"
        if against:
            head = f"| scenario | {against}: episodes / s | this code: episodes / s | ratio |"
        lines = [head, "|" + "---|" * (head.count("|") - 1)]
        for sc in scenarios:
            best_new = best_old = math.inf
            clock = ""
            for r in range(rounds):  # alternating turns (and order), so load hits both alike
                for code in (None, old) if r % 2 == 0 else (old, None):
                    if code is None:
                        clock, t = _train_probe(
                            None, sc, formulation, updates, threads, sample_size
                        )
                        best_new = min(best_new, t)
                    elif old is not None:
                        t = _train_probe(old, sc, formulation, updates, threads, sample_size)[1]
                        best_old = min(best_old, t)
            name = Path(sc).stem
            if old is None:
                lines.append(f"| {name} | {episodes / best_new:,.0f} | {best_new:.2f} |")
            else:
                lines.append(f"| {name} | {episodes / best_old:,.0f} | {episodes / best_new:,.0f} "
                             f"| {best_old / best_new:.2f}x |")  # fmt: skip
    unit = "CPU" if clock == "cpu_s" else "wall"
    return (
        "\n".join(lines) + f"\n({unit} seconds per update, {threads} thread(s), best of {rounds})"
    )


def _ms(t: float) -> str:
    return f"{t * 1e3:.3g} ms" if t < 1 else f"{t:.2f} s"


def _print(r: BenchResult) -> None:
    print(
        f"{r.name:<38} {r.rate:>12,.0f} steps/s  ({r.steps:,} steps in {r.seconds:.3f} s)",
        flush=True,
    )


def cmd_bench(args: argparse.Namespace) -> int:
    if args.envs:
        print(f"agent-steps/s, random legal actions, n = {args.targets}, m = {args.arms}, 1 thread")
        print(bench_envs(args.targets, args.arms, args.batch, args.seconds, args.rounds))
        return 0
    if args.policy:
        from marl_harvest.solvers.policy_solver import PolicySolver, check_arm_count

        check_arm_count(PolicySolver(args.policy).policy, args.policy, args.arms, "--arms")
        print(f"greedy inference per instance, m = {args.arms}, {args.count} instances, 1 thread")
        ns = args.solvers or (10, 20, 50, 100)
        print(bench_policy(args.policy, ns, m=args.arms, count=args.count))
        return 0
    if args.training:
        print(f"training throughput, default config, {args.threads} thread(s)")
        scenarios = tuple(args.scenarios.split(",")) if args.scenarios else None
        kw = {"scenarios": scenarios} if scenarios else {}
        print(bench_training(formulation=args.training, against=args.against,
                             rounds=args.rounds, threads=args.threads, **kw))  # fmt: skip
        return 0
    if args.solvers:
        ns = args.solvers
        print(f"solve time per instance, m = {args.arms}, {args.count} instances per n, 1 thread")
        print(bench_solvers(ns, m=args.arms, count=args.count, time_limit=args.time_limit))
        return 0
    main(batch=args.batch, n=args.targets, m=args.arms, episodes=args.episodes)
    return 0


def add_commands(sub: Any) -> None:
    b = sub.add_parser("bench", help="print simulator and AEC environment throughput")
    b.add_argument("--batch", type=instance_count, default=1024)
    b.add_argument("--targets", type=target_count, default=20)
    b.add_argument("--arms", type=arm_count, default=2)
    b.add_argument("--episodes", type=positive_int, default=30, help="AEC episodes per repeat")
    b.add_argument(
        "--solvers", type=target_counts, metavar="N,N,...", help="instead: solve times at these n"
    )
    b.add_argument("--count", type=instance_count, default=10, help="instances per n for --solvers")
    b.add_argument("--time-limit", type=time_limit, help="for --solvers: ortools/exact limit")
    b.add_argument("--policy", help="instead: greedy inference time of this policy file")
    b.add_argument("--training", choices=["multi", "single"], help="instead: training speed")
    b.add_argument("--against", metavar="REV", help="for --training: also this git revision")
    b.add_argument("--scenarios", metavar="TOML,...", help="for --training: these scenarios")
    b.add_argument("--threads", type=positive_int, default=1, help="for --training: torch threads")
    b.add_argument("--envs", action="store_true", help="instead: every env API's steps/s")
    b.add_argument("--seconds", type=time_limit, default=1.0, help="for --envs: per env and round")
    b.add_argument("--rounds", type=positive_int, default=3,
                   help="for --envs and --training: rounds (best kept)")  # fmt: skip
    b.set_defaults(func=cmd_bench)
