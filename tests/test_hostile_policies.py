"""Hostile policy files, training checkpoints, torchrun variables and stopped training runs.

Rows as in tests/test_hostile.py: each command exits 2 with one error line naming the file and
the key (or the variable), no traceback, and leaves the working folder exactly as it was. Then
the decoders: whatever the weights, no path that picks from logits emits an action its mask
forbids (the plans stay valid, or the pick is refused in one line). Last, a real training
process stopped by SIGTERM or SIGINT checkpoints, writes its summary, and can be resumed and
published.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from test_hostile import INST, instances, policy, run_cli, set_key, snapshot, solve

from marl_harvest.backends.analytic import Episode
from marl_harvest.backends.control import run_episode
from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.policies.decoding import GreedyOne, check_picks, rollout, solve_batched
from marl_harvest.policies.model import HarvestPolicy, PolicyConfig, load_policy
from marl_harvest.problem import read_instances, validate
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers import get_solver
from marl_harvest.train import TrainConfig, train

REPO = Path(__file__).resolve().parents[1]
W = "encoder.embed.weight"  # a weight every tiny policy has, (8, 3)
#: A tiny run's flags; the resumed rows repeat them (the architecture must match).
TINY = {"updates": 2, "sample_size": 8, "pomo": 2, "val_every": 1, "val_size": 2,
        "embed_dim": 8, "hidden_dim": 8, "n_layers": 1, "threads": 1, "augment": False}  # fmt: skip


def tiny_flags(**kw) -> list[str]:
    out = []
    for k, v in (TINY | kw).items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            out.append(flag if v else "--no-" + k.replace("_", "-"))
        else:
            out += [flag, str(v)]
    return out


# --------------------------------------------------------------------------- policy files


def weight(value: Callable[[torch.Tensor], object], key: str = W) -> Callable[[dict], None]:
    """An edit of a policy blob's weight ``key``: ``value(old)`` in its place."""

    def edit(blob: dict) -> None:
        blob["state_dict"][key] = value(blob["state_dict"][key])

    return edit


def config(key: str, value: object) -> Callable[[dict], None]:
    return lambda blob: set_key(blob["config"], key, value)


def quantized(w: torch.Tensor) -> torch.Tensor:
    import warnings

    with warnings.catch_warnings():  # quantized tensors are deprecated (still loadable)
        warnings.simplefilter("ignore")
        return torch.quantize_per_tensor(w, 0.1, 0, torch.qint8)


def on_solve(edit: Callable[[dict], None], **cfg) -> Callable[[Path, Path], list[str]]:
    return lambda t, run: solve(instances(t), "policy:" + policy(t, edit, **cfg))


# --------------------------------------------------------------------------- checkpoints


def checkpoint(edit: Callable[[dict], None]) -> Callable[[Path, Path], list[str]]:
    """``train --resume`` of a copy of the tiny run whose last.pt ``edit`` changed."""

    def argv(t: Path, run: Path) -> list[str]:
        dest = t / "run"
        shutil.copytree(run, dest)
        ck = torch.load(dest / "last.pt", weights_only=True)
        edit(ck)
        torch.save(ck, dest / "last.pt")
        return ["train", "--resume", "run", "--out", "run", *tiny_flags(updates=4)]

    return argv


def ck_key(key: str, value: object) -> Callable[[dict], None]:
    return lambda ck: set_key(ck, key, value)


def ck_model(value: Callable[[torch.Tensor], object], key: str = W) -> Callable[[dict], None]:
    def edit(ck: dict) -> None:
        ck["model"][key] = value(ck["model"][key])

    return edit


def ck_adam(key: str, value: Callable[[torch.Tensor], object]) -> Callable[[dict], None]:
    """Parameter 0's Adam state ``key`` replaced by ``value(old)``."""

    def edit(ck: dict) -> None:
        st = ck["optimizer"]["state"][0]
        st[key] = value(st[key])

    return edit


def ck_group(key: str, value: object) -> Callable[[dict], None]:
    return lambda ck: set_key(ck["optimizer"]["param_groups"][0], key, value)


def ck_rng(key: str, value: object) -> Callable[[dict], None]:
    def edit(ck: dict) -> None:
        ck["data_rng"][0]["state"][key] = value

    return edit


def ck_metric(key: str, value: object) -> Callable[[dict], None]:
    return lambda ck: set_key(ck["metrics"][-1], key, value)


def on_init(edit: Callable[[dict], None] | None) -> Callable[[Path, Path], list[str]]:
    """``train --init`` of a policy file of the tiny run's architecture changed by ``edit``."""
    return lambda t, run: ["train", "--init", policy(t, edit, n_heads=8), "--out", "r",
                           *tiny_flags()]  # fmt: skip


def train_argv(t: Path, run: Path) -> list[str]:
    return ["train", "--out", "r", *tiny_flags()]


# --------------------------------------------------------------------------- the table


@dataclass
class Row:
    id: str
    argv: Callable[[Path, Path], list[str]]  # (working folder, the tiny run's folder)
    says: str
    env: dict[str, str | None] = field(default_factory=dict)  # None: unset
    subprocess: bool = False


ROWS = [
    # Policy files: the tensors' kinds.
    Row(
        "policy: meta-device weight",
        on_solve(weight(lambda w: torch.empty(8, 3, device="meta"))),
        "weight 'encoder.embed.weight': a tensor on the meta device",
    ),
    Row(
        "policy: sparse weight",
        on_solve(weight(lambda w: w.to_sparse())),
        "weight 'encoder.embed.weight': a sparse tensor",
    ),
    Row(
        "policy: integer weight",
        on_solve(weight(lambda w: w.to(torch.int64))),
        "weight 'encoder.embed.weight': dtype int64, expected float32",
    ),
    Row(
        "policy: complex weight",
        on_solve(weight(lambda w: w.to(torch.complex64))),
        "dtype complex64, expected float32",
    ),
    Row("policy: bool weight", on_solve(weight(lambda w: w > 0)), "dtype bool, expected float32"),
    Row(
        "policy: quantized weight",
        on_solve(weight(quantized)),
        "weight 'encoder.embed.weight': a quantized tensor",
    ),
    Row(
        "policy: a list for a weight",
        on_solve(weight(lambda w: w.tolist())),
        "weight 'encoder.embed.weight': expected a tensor, got list",
    ),
    Row(
        "policy: float64 beyond float32",
        on_solve(weight(lambda w: w.double() * 1e300)),
        "weight 'encoder.embed.weight' holds NaN or infinity (as torch.float32)",
    ),
    Row(
        "policy: infinite buffer",
        on_solve(
            weight(lambda w: torch.tensor(math.inf, dtype=torch.float64), "critic.norm.mean"),
            critic="pointer",
        ),
        "weight 'critic.norm.mean' holds NaN or infinity",
    ),
    # Policy files: the config's types and ranges, checked before anything is built.
    Row(
        "policy: a tensor for an int",
        on_solve(config("embed_dim", torch.tensor(8))),
        "config key 'embed_dim': expected int",
    ),
    Row(
        "policy: a float for an int",
        on_solve(config("n_layers", 1.0)),
        "config key 'n_layers': expected int",
    ),
    Row(
        "policy: a bool for an int",
        on_solve(config("n_heads", True)),
        "config key 'n_heads': expected int",
    ),
    Row(
        "policy: embed_dim 2**62",
        on_solve(config("embed_dim", 2**62)),
        "config key 'embed_dim': must be an integer in 1..256",
    ),
    Row(
        "policy: hidden_dim 10**9",
        on_solve(config("hidden_dim", 10**9)),
        "config key 'hidden_dim': must be an integer in 1..512",
    ),
    Row(
        "policy: a million layers",
        on_solve(config("n_layers", 10**6)),
        "config key 'n_layers': must be an integer in 0..6",
    ),
    Row("policy: 0 heads", on_solve(config("n_heads", 0)), "config key 'n_heads'"),
    Row(
        "policy: 2**40 per-arm decoders",
        on_solve(config("n_arms", 2**40)),
        "config key 'n_arms': must be an integer in 1..64",
    ),
    Row(
        "policy: an arm-id table of 10**9",
        on_solve(config("max_arms", 10**9)),
        "config key 'max_arms': must be an integer in 1..64",
    ),
    Row(
        "policy: tanh_clip 1e308",
        on_solve(config("tanh_clip", 1e308)),
        "config key 'tanh_clip': must be a finite number in (0, 100]",
    ),
    Row("policy: tanh_clip 0", on_solve(config("tanh_clip", 0.0)), "config key 'tanh_clip'"),
    Row("policy: tanh_clip nan", on_solve(config("tanh_clip", math.nan)), "config key 'tanh_clip'"),
    Row(
        "policy: tanh_clip a tensor",
        on_solve(config("tanh_clip", torch.tensor(10.0))),
        "config key 'tanh_clip': expected float",
    ),
    Row(
        "policy: layout a tensor",
        on_solve(lambda b: set_key(b, "observation_layout", torch.tensor([1, 2]))),
        "key 'observation_layout': expected an int",
    ),
    Row(
        "policy: tanh_clip 1e308 via +search",
        lambda t, run: solve(
            instances(t),
            "policy:" + policy(t, config("tanh_clip", 1e308)) + "+search",
            "--budget-evals",
            "50",
        ),
        "config key 'tanh_clip'",
    ),
    Row(
        "policy: meta weight via run",
        lambda t, run: [
            "run",
            "--policy",
            policy(t, weight(lambda w: torch.empty(8, 3, device="meta"))),
            "--backend",
            "analytic",
            "--out-dir",
            "o",
        ],
        "a tensor on the meta device",
    ),
    # --init: the same policy checks.
    Row("init: sparse weight", on_init(weight(lambda w: w.to_sparse())), "a sparse tensor"),
    Row("init: tanh_clip 1e308", on_init(config("tanh_clip", 1e308)), "config key 'tanh_clip'"),
    # Training checkpoints: the counters.
    Row(
        "resume: update -1000",
        checkpoint(ck_key("update", -1000)),
        "key 'update': must be in 0..1000000000, got -1000",
    ),
    Row(
        "resume: update a tensor",
        checkpoint(ck_key("update", torch.tensor(2))),
        "key 'update' missing or not a int",
    ),
    Row(
        "resume: update a float",
        checkpoint(ck_key("update", 2.0)),
        "key 'update' missing or not a int",
    ),
    Row(
        "resume: update past its metrics",
        checkpoint(ck_key("update", 7)),
        "key 'metrics': 2 rows for update 7",
    ),
    Row("resume: best_val nan", checkpoint(ck_key("best_val", math.nan)), "key 'best_val'"),
    Row("resume: best_val negative", checkpoint(ck_key("best_val", -1.0)), "key 'best_val'"),
    Row(
        "resume: metrics row misnumbered",
        checkpoint(ck_metric("update", 5)),
        "key 'metrics': row 1: 'update' must be 2",
    ),
    Row(
        "resume: wall time a string",
        checkpoint(ck_metric("wall_s", "soon")),
        "key 'metrics': row 1: 'wall_s' must be a finite number",
    ),
    Row("resume: wall time nan", checkpoint(ck_metric("wall_s", math.nan)), "'wall_s'"),
    Row(
        "resume: a tensor in the metrics",
        checkpoint(ck_metric("loss", torch.zeros(3))),
        "key 'metrics': row 1: values must be numbers",
    ),
    Row(
        "resume: architecture value a tensor",
        checkpoint(lambda ck: set_key(ck["config"], "embed_dim", torch.tensor([8, 8]))),
        "key 'config': 'embed_dim' is not a int",
    ),
    # Training checkpoints: the weights.
    Row(
        "resume: NaN weight",
        checkpoint(ck_model(lambda w: w * math.nan)),
        "key 'model': weight 'encoder.embed.weight' holds NaN",
    ),
    Row(
        "resume: meta weight",
        checkpoint(ck_model(lambda w: torch.empty(8, 3, device="meta"))),
        "key 'model': weight 'encoder.embed.weight': a tensor on the meta device",
    ),
    Row(
        "resume: sparse weight",
        checkpoint(ck_model(lambda w: w.to_sparse())),
        "key 'model': weight 'encoder.embed.weight': a sparse tensor",
    ),
    Row(
        "resume: integer weight",
        checkpoint(ck_model(lambda w: w.long())),
        "key 'model': weight 'encoder.embed.weight': dtype int64",
    ),
    Row(
        "resume: weight of another shape",
        checkpoint(ck_model(lambda w: w[:4])),
        "key 'model': weight 'encoder.embed.weight' has shape [4, 3]",
    ),
    Row("resume: weight missing", checkpoint(lambda ck: ck["model"].pop(W)), f"missing {W!r}"),
    # Training checkpoints: the optimizer.
    Row(
        "resume: NaN moment",
        checkpoint(ck_adam("exp_avg", lambda v: v * math.nan)),
        "key 'optimizer': state of 'encoder.embed.weight': 'exp_avg' holds NaN",
    ),
    Row(
        "resume: negative second moment",
        checkpoint(ck_adam("exp_avg_sq", lambda v: v - 1)),
        "'exp_avg_sq' holds negative values",
    ),
    Row(
        "resume: moment of another shape",
        checkpoint(ck_adam("exp_avg", lambda v: v[:1])),
        "'exp_avg' has shape [1, 3]",
    ),
    Row(
        "resume: sparse moment",
        checkpoint(ck_adam("exp_avg", lambda v: v.to_sparse())),
        "'exp_avg': expected a dense float CPU tensor",
    ),
    Row(
        "resume: step -5",
        checkpoint(ck_adam("step", lambda v: v * 0 - 5)),
        "'step' must be a whole number >= 0",
    ),
    Row(
        "resume: step infinite",
        checkpoint(ck_adam("step", lambda v: v * math.inf)),
        "'step' holds NaN or infinity",
    ),
    Row(
        "resume: learning rate nan",
        checkpoint(ck_group("lr", math.nan)),
        "key 'optimizer': param group 0: 'lr'",
    ),
    Row("resume: betas of one", checkpoint(ck_group("betas", (0.9,))), "param group 0: 'betas'"),
    Row(
        "resume: parameters renumbered",
        checkpoint(ck_group("params", [0, 0, 1])),
        "param group 0: not this policy's parameters",
    ),
    Row(
        "resume: state of no parameter",
        checkpoint(lambda ck: set_key(ck["optimizer"]["state"], 10**6, {})),
        "key 'optimizer': state '1000000': not a parameter's state",
    ),
    # Training checkpoints: the random generators.
    Row(
        "resume: rng state negative",
        checkpoint(ck_rng("inc", -1)),
        "key 'data_rng': rank 0: its numbers must be integers in range",
    ),
    Row(
        "resume: rng state a tensor",
        checkpoint(ck_rng("state", torch.tensor(3))),
        "key 'data_rng': rank 0",
    ),
    Row(
        "resume: rng of another kind",
        checkpoint(lambda ck: set_key(ck["data_rng"][0], "bit_generator", "MT19937")),
        "key 'data_rng': rank 0: not a PCG64 generator state",
    ),
    Row(
        "resume: torch generator bytes garbled",
        checkpoint(
            lambda ck: ck["sample_gen"].__setitem__(0, torch.zeros(5056, dtype=torch.uint8))
        ),
        "key 'sample_gen': rank 0: Invalid mt19937 state",
    ),
    Row(
        "resume: torch generator state floats",
        checkpoint(lambda ck: ck["sample_gen"].__setitem__(0, torch.zeros(5056))),
        "key 'sample_gen': rank 0: expected a torch generator state",
    ),
    # torchrun's variables.
    Row(
        "WORLD_SIZE=abc",
        train_argv,
        "environment variable WORLD_SIZE: expected an integer in 1..1024, got 'abc'",
        env={"WORLD_SIZE": "abc"},
    ),
    Row(
        "WORLD_SIZE=abc: the training module",
        lambda t, run: [],
        "WORLD_SIZE",
        env={"WORLD_SIZE": "abc"},
        subprocess=True,
    ),
    Row(
        "WORLD_SIZE=0",
        train_argv,
        "WORLD_SIZE: expected an integer in 1..1024, got '0'",
        env={"WORLD_SIZE": "0"},
    ),
    Row("WORLD_SIZE=1e3", train_argv, "WORLD_SIZE", env={"WORLD_SIZE": "1e3"}),
    Row("WORLD_SIZE=10**40", train_argv, "WORLD_SIZE", env={"WORLD_SIZE": "9" * 40}),
    Row(
        "RANK=garbage",
        train_argv,
        "environment variable RANK: expected an integer in 0..0",
        env={"RANK": "x"},
    ),
    Row(
        "RANK past WORLD_SIZE",
        train_argv,
        "RANK: expected an integer in 0..1, got '2'",
        env={"WORLD_SIZE": "2", "RANK": "2"},
    ),
    Row("LOCAL_RANK=-1", train_argv, "environment variable LOCAL_RANK", env={"LOCAL_RANK": "-1"}),
    Row(
        "WORLD_SIZE=2 without torchrun",
        train_argv,
        "WORLD_SIZE=2: cannot join the process group",
        env={"WORLD_SIZE": "2", "RANK": "0", "MASTER_ADDR": None, "MASTER_PORT": None},
    ),
]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A finished 2-update run (last.pt, best.pt, metrics.csv, summary.json) to copy."""
    run = tmp_path_factory.mktemp("tiny") / "run"
    train(TrainConfig(**TINY, out=str(run)))
    return run


@pytest.mark.slow
@pytest.mark.parametrize("row", ROWS, ids=[r.id for r in ROWS])
def test_bad_file_or_variable_is_one_line_exit_2_and_writes_nothing(
    row, tiny_run, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    for k, v in row.env.items():
        if v is None:
            monkeypatch.delenv(k, raising=False)
        else:
            monkeypatch.setenv(k, v)
    argv = row.argv(tmp_path, tiny_run)
    before = snapshot(tmp_path)
    if row.subprocess:  # the module torchrun starts
        r = subprocess.run([sys.executable, "-m", "marl_harvest.train", *tiny_flags(), "--out",
                            "r"], cwd=tmp_path, capture_output=True, text=True,
                           env=os.environ | {"PYTHONPATH": str(REPO)}, timeout=300)  # fmt: skip
        code, err = r.returncode, r.stderr
    else:
        code, err = run_cli(argv, tmp_path, capsys, False)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert "error:" in lines[-1] and row.says in lines[-1], err
    assert snapshot(tmp_path) == before


def test_rows_are_distinct():
    assert len({r.id for r in ROWS}) == len(ROWS)


@pytest.mark.slow
def test_the_untouched_files_still_load_and_resume(tiny_run, tmp_path, monkeypatch, capsys):
    """The same files without the edits work, so the rows above test the change."""
    monkeypatch.chdir(tmp_path)
    assert main(solve(instances(tmp_path), "policy:" + policy(tmp_path, critic="pointer"))) == 0
    for shipped in sorted((REPO / "policies").glob("*.pt")):
        load_policy(shipped)
    assert main(checkpoint(lambda ck: None)(tmp_path, tiny_run)) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["updates"] == 4
    half = policy(tmp_path, weight(lambda w: w.half()))  # another float dtype: cast as it loads
    assert load_policy(half).encoder.embed.weight.dtype == torch.float32
    assert main(on_init(None)(tmp_path, tiny_run)) == 0


def test_the_size_limits_hold_for_training_and_the_api():
    with pytest.raises(HarvestError, match="--embed-dim: must be an integer in 1..256"):
        TrainConfig(embed_dim=2**62)
    with pytest.raises(HarvestError, match="--n-layers: must be an integer in 0..6"):
        TrainConfig(n_layers=10**6)
    with pytest.raises(ValueError, match="tanh_clip: must be a finite number in"):
        PolicyConfig(tanh_clip=1e308)
    with pytest.raises(ValueError, match="embed_dim: must be an integer"):
        PolicyConfig(embed_dim=torch.tensor(8))


# --------------------------------------------------------------------------- the decoders


def overflowing(tmp: Path, **cfg) -> str:
    """A policy file whose weights are finite but overflow float32 in the forward pass, so its
    logits are NaN: every decoder must still pick legal actions (argmax and sampling)."""

    def huge(blob: dict) -> None:
        for k, v in blob["state_dict"].items():
            if v.dtype == torch.float32:
                blob["state_dict"][k] = v * 1e30

    return policy(tmp, huge, **cfg)


@pytest.mark.parametrize(
    "cfg",
    [{}, {"formulation": "single"},
     {"formulation": "single", "decoder": "gru", "encoder": "nazari"}],
    ids=["multi", "single", "thesis"],
)  # fmt: skip
@pytest.mark.slow
def test_overflowing_logits_still_give_legal_picks_on_every_path(cfg, tmp_path):
    path = overflowing(tmp_path, **cfg)
    insts = read_instances(INST)[:6]
    pol = load_policy(path)
    methods = ["", "+s4", "+s2+aug"] + (["+search"] if "decoder" not in cfg else [])
    for suffix in methods:
        solver = get_solver(f"policy:{path}{suffix}", budget_evals=60)  # (+search's budget)
        for group in (insts[:1], insts):  # the batch-of-one fast path, and a batch
            for inst, plan in zip(group, solver.solve(group), strict=True):
                assert validate(inst, plan) == [], suffix
    with torch.inference_mode():
        plans = solve_batched(pol, insts, samples=3, augment=True, seed=1)
    assert all(validate(i, p) == [] for i, p in zip(insts, plans, strict=True))
    sim = HarvestSim.from_instances(insts)  # the trainer's sampled rollout, recorded
    traj = rollout(pol, sim, greedy=False, generator=torch.Generator().manual_seed(0), record=True)
    assert bool(traj.mask.gather(2, traj.action[..., None]).all())


def test_an_overflowing_agent_acts_legally_in_the_env(tmp_path):
    from marl_harvest import harvest_v0
    from marl_harvest.policies.agent import PolicyAgent

    pol = load_policy(overflowing(tmp_path))
    env = harvest_v0.env(scenario=REPO / "scenarios" / "cube10_2arm.toml", info_plan=True)
    agents = {a: PolicyAgent(pol, n_targets=10) for a in env.possible_agents}
    for inst in Scenario().generate(2, seed=4):
        env.reset(options={"instance": inst})
        for agent in env.agent_iter():
            obs, _, term, trunc, info = env.last()
            env.step(None if term or trunc else agents[agent].act(obs))
        assert validate(inst, info["plan"]) == []


def test_a_pick_the_mask_forbids_is_refused_in_one_line():
    """The checks themselves: a row with no legal action has no legal pick."""
    mask = torch.tensor([[True, False, True], [False, False, False]])
    check_picks(mask[:1], torch.tensor([2]), torch.tensor([0]), 0, 2)  # legal: no error
    with pytest.raises(HarvestError, match=r"row 1, decision 7: arm 1 picked target 0, which"):
        check_picks(mask, torch.tensor([0, 0]), torch.tensor([0, 1]), 7, 2)
    with pytest.raises(HarvestError, match=r"arm 0 picked WAIT"):
        check_picks(mask, torch.tensor([1, 2]), torch.tensor([0, 1]), 0, 1)
    pair = torch.zeros(1, 2 * 3 + 1, dtype=torch.bool)  # single policy, m = 2, n = 3
    with pytest.raises(HarvestError, match=r"arm 1 picked target 2"):
        check_picks(pair, torch.tensor([5]), torch.tensor([0]), 0, 3, 2)
    with pytest.raises(HarvestError, match=r"the single policy picked WAIT"):
        check_picks(pair, torch.tensor([6]), torch.tensor([0]), 0, 3, 2)
    # The batch-of-one decoder: an observation whose mask forbids everything.
    pol = HarvestPolicy(PolicyConfig(embed_dim=8, hidden_dim=8, n_layers=1, n_heads=2)).eval()
    sim = HarvestSim.from_instances(Scenario().generate(1, 0), backend="numpy")
    obs = sim.observations()[0, 0].astype(np.float32)
    with pytest.raises(HarvestError, match=r"decision 3: arm 0 picked target 0, which its mask"):
        GreedyOne(pol).act(obs, np.zeros(11, dtype=bool), 3)


def test_a_controller_s_illegal_pick_is_refused_before_it_is_played():
    class Stubborn:
        def act(self, ep):
            return 99

    ep = Episode(Scenario())
    ep.reset(seed=0)
    with pytest.raises(HarvestError, match="Stubborn, decision 0: arm 0 picked action 99"):
        run_episode(ep, Stubborn())


# --------------------------------------------------------------------------- signals


def _stop_a_run(tmp: Path, sig: int) -> tuple[int, str, Path]:
    """Start a long tiny ``marl-harvest train`` process, send ``sig`` once its first
    checkpoint is written, and return its exit status, stderr and run folder. SIGINT is sent
    to a process that started with SIGINT ignored, as a shell starts a background job."""
    run = tmp / "run"
    argv = [sys.executable, "-m", "marl_harvest.cli", "train", "--out", str(run),
            *tiny_flags(updates=100_000, time_limit_min=10)]  # fmt: skip

    def background() -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    proc = subprocess.Popen(argv, cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=os.environ | {"PYTHONPATH": str(REPO)},
                            preexec_fn=background if sig == signal.SIGINT else None)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not (run / "last.pt").exists() and proc.poll() is None:
            assert time.monotonic() < deadline, "no checkpoint within 240 s"
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()[1]
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err, run


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_checkpoints_and_the_run_resumes_and_publishes(sig, tmp_path, capsys):
    code, err, run = _stop_a_run(tmp_path, sig)
    assert code == 128 + sig, err  # 143, 130: the status the signal's own default would give
    assert "Traceback" not in err, err
    name = signal.Signals(sig).name
    assert f"train: stopped by {name} after update" in err, err
    summary = json.loads((run / "summary.json").read_text())
    ck = torch.load(run / "last.pt", weights_only=True)
    assert summary["stopped_by"] == name and summary["updates"] == ck["update"] >= 1
    assert len(ck["metrics"]) == ck["update"] and ck["metrics"][-1]["val_makespan"] != ""
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]  # nothing half-written
    out = tmp_path / "pol"
    assert main(["publish", str(run), "--name", "stopped", "--out-dir", str(out),
                 "--count", "2"]) == 0  # fmt: skip
    assert (out / "stopped.pt").is_file() and (out / "stopped.md").is_file()
    more = ck["update"] + 1
    assert main(["train", "--resume", str(run), "--out", str(run), *tiny_flags(updates=more)]) == 0
    assert json.loads((run / "summary.json").read_text())["updates"] == more
    assert "stopped_by" not in json.loads((run / "summary.json").read_text())
    capsys.readouterr()
