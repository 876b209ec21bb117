"""Policies: legal by construction, overfit a fixed instance, files, resume, DDP, env execution."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import SCENARIOS_DIR, VECTORS

from marl_harvest import harvest_v0
from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.policies import HarvestPolicy, PolicyConfig, load_policy, save_policy
from marl_harvest.policies.agent import PolicyAgent
from marl_harvest.policies.decoding import GreedyOne, rollout, solve, solve_batched, transform
from marl_harvest.policies.model import RowGroups, rail_context
from marl_harvest.problem import read_instances, validate, write_instances
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers import get_solver
from marl_harvest.train import TrainConfig, train

TINY = {"embed_dim": 32, "hidden_dim": 32, "n_layers": 1, "n_heads": 4}
VARIANTS = [
    {"formulation": "multi"},
    {"formulation": "multi", "share_decoders": True},
    {"formulation": "multi", "encoder": "nazari"},
    {"formulation": "multi", "share_decoders": True, "arm_context": "relative"},
    {"formulation": "single"},
]


def tiny_policy(m: int = 2, **kw) -> HarvestPolicy:
    torch.manual_seed(0)
    return HarvestPolicy(PolicyConfig(n_arms=m, **TINY, **kw))


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: "-".join(map(str, v.values())))
@pytest.mark.parametrize("m", [1, 2, 3])
def test_sampled_actions_are_always_legal_and_plans_valid(variant, m):
    policy = tiny_policy(m, **variant)
    insts = Scenario(arms=m, targets=7).generate(16, seed=m)
    sim = HarvestSim.from_instances(insts)  # float64: float32 times are too coarse for plans
    traj = rollout(
        policy, sim, greedy=False, generator=torch.Generator().manual_seed(1), record=True
    )
    chosen = traj.mask.gather(2, traj.action[..., None]).squeeze(2)
    assert bool(chosen[traj.valid].all())  # never an illegal action, in many random states
    assert torch.allclose(-(traj.reward * traj.valid).sum(0), traj.makespan, atol=1e-4)
    assert all(validate(i, p) == [] for i, p in zip(insts, sim.plans(), strict=True))


def test_best_of_samples_with_augmentation_is_valid_and_no_worse_than_greedy():
    policy = tiny_policy()
    insts = Scenario().generate(6, seed=0)
    greedy = solve(policy, insts)
    best = solve(policy, insts, samples=8, augment=True)
    for i, g, b in zip(insts, greedy, best, strict=True):
        assert validate(i, b) == [] and b.makespan <= g.makespan + 1e-9


def test_symmetries_preserve_the_optimum():
    from marl_harvest.solvers.exact import ExactSolver

    inst = read_instances(VECTORS / "n6_m2_instances.json")[0]
    opts = [ExactSolver().solve([transform(inst, k)])[0].makespan for k in range(8)]
    np.testing.assert_allclose(opts, opts[0], rtol=1e-12)


def test_save_and_load_round_trip(tmp_path):
    policy = tiny_policy(formulation="multi", share_decoders=True)
    save_policy(tmp_path / "p.pt", policy, {"note": "x"})
    blob = torch.load(tmp_path / "p.pt", weights_only=True)
    assert blob["config"]["share_decoders"] is True and blob["extra"] == {"note": "x"}
    back = load_policy(tmp_path / "p.pt")
    insts = Scenario().generate(4, seed=2)
    a = rollout(policy.eval(), HarvestSim.from_instances(insts))
    b = rollout(back, HarvestSim.from_instances(insts))
    assert torch.equal(a, b)


@pytest.mark.slow
def test_overfits_one_fixed_instance_to_the_exact_optimum(tmp_path):
    from marl_harvest.solvers.exact import ExactSolver

    inst = read_instances(VECTORS / "n6_m2_instances.json")[3]
    write_instances(tmp_path / "one.json", [inst])
    opt = ExactSolver().solve([inst])[0].makespan
    # Without diverse starts and a strong entropy bonus, REINFORCE settles in a local optimum
    # (5.247 here); with them it reaches the proven optimum, though not from every seed (some
    # settle at 4.969 or 5.275 within the budget, and float rounding decides which): the first
    # seed of three that reaches it ends the test.
    found = []
    for seed in (2, 0, 1):  # 2 reaches it first with this code (update 335)
        cfg = TrainConfig(instances=str(tmp_path / "one.json"), updates=400, sample_size=64,
                          pomo=64, augment=False, pomo_starts=True, ent_coef=0.5, val_every=5,
                          out=str(tmp_path / f"run{seed}"), embed_dim=64, hidden_dim=64,
                          n_layers=2, lr=1e-3, threads=1, seed=seed)  # fmt: skip
        found.append(train(cfg)["best_val_makespan"])
        if found[-1] == pytest.approx(opt, rel=1e-5):
            break
    assert found[-1] == pytest.approx(opt, rel=1e-5), (opt, found)


def _small(tmp_path, name, **kw) -> TrainConfig:
    base = {"updates": 4, "sample_size": 32, "pomo": 4, "val_every": 2, "val_size": 8,
            "embed_dim": 32, "hidden_dim": 32, "n_layers": 1, "threads": 1}  # fmt: skip
    base["out"] = str(tmp_path / name)
    return TrainConfig(**(base | kw))


@pytest.mark.parametrize(
    "kw",
    [{}, {"algo": "ppo", "baseline": "critic", "ppo_steps": 3, "batch_size": 8},
     {"algo": "a2c", "baseline": "critic", "formulation": "single"},
     {"algo": "improve", "improve_evals": 20, "improve_pomo": 0.5, "improve_pool": 16}],
    ids=["reinforce-shared", "ppo-critic", "a2c-single", "improve-buffer"],
)  # fmt: skip
@pytest.mark.slow
def test_resume_continues_exactly(tmp_path, kw):
    straight = train(_small(tmp_path, "a", **kw))
    half = _small(tmp_path, "b", **kw)
    half.updates = 2
    train(half)
    resumed = train(_small(tmp_path, "b", resume=str(tmp_path / "b"), **kw))
    assert resumed["updates"] == straight["updates"] == 4
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    if kw.get("algo") == "improve":  # the buffer of best plans resumes too
        assert len(a["improve_buffer"][0]["keys"]) > 0
        for k, v in a["improve_buffer"][0].items():
            assert torch.equal(v, b["improve_buffer"][0][k]), k
        assert all(r["imitated"] == 1.0 for r in a["metrics"])
    strip = [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in a["metrics"]]
    assert strip == [
        {k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in b["metrics"]
    ]
    header = (tmp_path / "b" / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("update,episodes,wall_s,train_makespan,val_makespan")


@pytest.mark.slow
def test_ddp_two_cpu_processes_keep_replicas_identical(tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone",
           "-m", "marl_harvest.train", "--updates", "2", "--sample-size", "16", "--pomo", "4",
           "--val-every", "2", "--val-size", "4", "--embed-dim", "32", "--hidden-dim", "32",
           "--n-layers", "1", "--threads", "1", "--out", str(out)]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    errors = []
    for _ in range(2):  # one retry: torchrun's rendezvous can fail to start on a loaded machine
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, check=False)
        if r.returncode == 0:
            break
        errors.append(r.stderr[-1500:])
    assert r.returncode == 0, "\n---\n".join(errors)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["replicas_identical"] is True


def test_policy_acting_in_the_pettingzoo_env_gives_the_batched_plan():
    policy = tiny_policy().eval()
    insts = Scenario().generate(3, seed=4)
    batched = solve(policy, insts)
    env = harvest_v0.env(scenario=SCENARIOS_DIR / "cube10_2arm.toml", info_plan=True)
    agents = {a: PolicyAgent(policy, n_targets=10) for a in env.possible_agents}
    for inst, want in zip(insts, batched, strict=True):
        env.reset(options={"instance": inst})
        for agent in env.agent_iter():
            obs, _, term, trunc, info = env.last()
            env.step(None if term or trunc else agents[agent].act(obs))
        assert info["plan"].routes == want.routes


def test_solve_with_a_policy_file(tmp_path, capsys):
    path = tmp_path / "p.pt"
    save_policy(path, tiny_policy())
    inst = VECTORS / "n8_m2_instances.json"
    out = tmp_path / "plans.json"
    argv = ["solve", "--instances", str(inst), "--method", f"policy:{path}", "--out", str(out)]
    assert main([*argv, "--samples", "4", "--augment"]) == 0
    assert "20/20 valid" in capsys.readouterr().out
    assert main(["solve", "--instances", str(inst), "--method", "policy:nope.pt",
                 "--out", str(out)]) == 2  # fmt: skip


@pytest.mark.slow
def test_train_command_and_training_plot(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--updates", "2", "--sample-size", "16", "--pomo", "4", "--val-every", "1",
            "--val-size", "4", "--embed-dim", "32", "--hidden-dim", "32", "--n-layers", "1",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "best validation makespan" in capsys.readouterr().out
    assert {"best.pt", "last.pt", "metrics.csv", "summary.json"} <= {p.name for p in out.iterdir()}
    png = tmp_path / "curve.png"
    assert main(["plot-training", str(out), "--reference", "nn=8.0", "--out", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["plot-training", str(tmp_path), "--out", str(png)]) == 2  # not a run folder
    for x in ("cpu", "updates"):  # the run's CPU time and updates as the x axis
        cpu_png = tmp_path / f"{x}.png"
        assert main(["plot-training", str(out), "--x", x, "--out", str(cpu_png)]) == 0
        assert cpu_png.read_bytes()[:4] == b"\x89PNG"
    rows = (out / "metrics.csv").read_text().splitlines()
    old = tmp_path / "old"
    old.mkdir()
    header = rows[0].split(",")
    keep = [i for i, h in enumerate(header) if h != "cpu_s"]
    (old / "metrics.csv").write_text(
        "\n".join(",".join(r.split(",")[i] for i in keep) for r in rows) + "\n"
    )
    assert main(["plot-training", str(old), "--x", "cpu", "--out", str(png)]) == 2
    assert "no 'cpu_s' column" in capsys.readouterr().err
    assert main(["plot-training", str(out), str(out), "--labels", "one", "--out", str(png)]) == 2
    assert main(["train", "--algo", "magic", "--out", str(out)]) == 2


@pytest.mark.slow
def test_publish_writes_policy_and_model_card(tmp_path):
    run = tmp_path / "run"
    train(_small(tmp_path, "run"))
    assert main(["publish", str(run), "--name", "tiny", "--out-dir", str(tmp_path / "pol"),
                 "--count", "5"]) == 0  # fmt: skip
    card = json.loads((tmp_path / "pol" / "tiny.json").read_text())
    assert card["training_command"].startswith("marl-harvest train --updates 4 --sample-size 32")
    assert card["test_set"]["policy_greedy"]["all_valid"] is True
    assert "nearest neighbour" in (tmp_path / "pol" / "tiny.md").read_text()
    torch.load(tmp_path / "pol" / "tiny.pt", weights_only=True)
    assert main(["publish", str(tmp_path), "--name", "x"]) == 2
    assert main(["publish", str(run), "--name", "noted", "--out-dir", str(tmp_path / "pol"),
                 "--count", "2", "--note", "resumed once"]) == 0  # fmt: skip
    assert "- **Note**: resumed once\n" in (tmp_path / "pol" / "noted.md").read_text()
    assert json.loads((tmp_path / "pol" / "noted.json").read_text())["note"] == "resumed once"
    assert main(["publish", str(run), "--name", "y", "--note", "two\nlines"]) == 2


@pytest.mark.slow
def test_init_fine_tunes_from_a_policy_file_and_refuses_another_architecture(tmp_path):
    first = _small(tmp_path, "a", updates=2)
    train(first)
    src = tmp_path / "a" / "policy.pt"
    save_policy(src, load_policy(tmp_path / "a" / "best.pt"))
    tuned = _small(tmp_path, "b", updates=1, lr=0.0, init=str(src))
    train(tuned)
    a = load_policy(src)
    b = load_policy(src)
    b.load_state_dict(torch.load(tmp_path / "b" / "last.pt", weights_only=False)["model"])
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k  # lr 0: still the weights it started from
    with pytest.raises(HarvestError, match="architecture differs"):
        train(_small(tmp_path, "c", updates=1, init=str(src), embed_dim=16))


# ---------------------------------------------------------------- the batch-of-one fast path

POLICIES = Path(__file__).resolve().parents[1] / "policies"


@pytest.mark.parametrize("variant", VARIANTS[:4], ids=lambda v: "-".join(map(str, v.values())))
def test_fast_path_logits_are_the_batched_logits_to_the_bit(variant):
    policy = tiny_policy(3, **variant).eval()
    fast = GreedyOne(policy)
    inst = Scenario(arms=3, targets=9).generate(1, seed=3)[0]
    sim = HarvestSim.from_instances([inst], backend="numpy")
    with torch.inference_mode():
        enc = policy.encode(torch.as_tensor(inst.targets, dtype=torch.float32)[None])
    rng = np.random.default_rng(0)
    while not sim.done[0]:  # random legal play visits many arms, waits and claimed targets
        obs = sim.observations()[0, int(sim.actor[0])].astype(np.float32)
        mask = sim.action_mask()[0]
        with torch.inference_mode():
            want = policy.actor_logits(
                enc, torch.from_numpy(obs)[None], torch.from_numpy(mask)[None]
            )
        got = np.where(mask, fast.logits(obs, mask), -np.inf)
        np.testing.assert_array_equal(got, want[0].numpy())
        sim.step(np.array([rng.choice(np.flatnonzero(mask))]))


@pytest.mark.parametrize("name", ["cube20_2arm_multi", "cube10_3arm_multi", "cube10_2arm_single"])
def test_one_instance_planning_gives_the_batched_plans(name):
    # Per-arm decoders, a shared decoder, the single formulation. The fast path decodes on the
    # numpy simulator, the batched one on torch's, whose sqrt can differ in the last bit: the
    # routes are the same, the start times equal to 1e-12.
    path = POLICIES / f"{name}.pt"
    policy = load_policy(path)
    insts = Scenario(arms=policy.cfg.n_arms, targets=12).generate(4, seed=11)
    with torch.inference_mode():
        batched = solve_batched(policy, insts)
    solver = get_solver(f"policy:{path}")
    for inst, want in zip(insts, batched, strict=True):
        got = solver.solve([inst])[0]
        assert [[p.target for p in r] for r in got.routes] == [
            [p.target for p in r] for r in want.routes
        ]
        starts = [p.start for r in got.routes for p in r], [p.start for r in want.routes for p in r]
        np.testing.assert_allclose(*starts, rtol=1e-12, atol=1e-12)
        assert got.makespan == pytest.approx(want.makespan, rel=1e-12)
        assert validate(inst, got) == [] and got.solve_time_s > 0
    assert [p.routes for p in solve(policy, insts[:1])] == [batched[0].routes]


# ---------------------------------------------------------------- training's re-evaluation


@pytest.mark.parametrize("variant", VARIANTS[:4], ids=lambda v: "-".join(map(str, v.values())))
def test_logits_of_many_states_per_instance_equal_those_of_gathered_copies(variant):
    # Training re-evaluates every state of a batch against its instance's encoding through
    # RowGroups (one batched product per instance); the same states with a copy of their
    # instance's encoding each (row i is instance i) must give the same logits.
    policy = tiny_policy(3, **variant).eval()
    insts = Scenario(arms=3, targets=8).generate(5, seed=4)
    sim = HarvestSim.from_instances(insts, dtype=torch.float32)
    tr = rollout(policy, sim, greedy=False, generator=torch.Generator().manual_seed(1), record=True)
    t, b = tr.valid.nonzero().unbind(1)
    with torch.no_grad():
        enc = policy.encode(tr.xyz)
        grouped = policy.actor_logits(enc, tr.inputs[t, b], tr.mask[t, b], row=b)
        gathered = policy.actor_logits(enc.rows(b), tr.inputs[t, b], tr.mask[t, b])
        # and the rollout's own log-probabilities (one state per instance per step)
        logp = grouped.log_softmax(1).gather(1, tr.action[t, b][:, None])[:, 0]
    assert len(set(b.tolist())) == 5 and len(b) > 5 * 8
    legal = tr.mask[t, b]
    torch.testing.assert_close(grouped[legal], gathered[legal], rtol=1e-5, atol=1e-5)
    assert torch.equal(torch.isinf(grouped), ~legal)
    torch.testing.assert_close(logp, tr.logp[t, b], rtol=1e-4, atol=1e-4)


def test_row_groups_lay_rows_out_per_instance():
    row = torch.tensor([2, 0, 2, 2, 1, 0])
    g = RowGroups(row, 4)  # instance 3 has no rows
    assert g.width == 3 and g.pos.tolist() == [0, 0, 1, 2, 0, 1]
    x = torch.arange(6.0)[:, None]
    padded = g.pad(x)
    assert padded.shape == (4, 3, 1) and padded[3].abs().sum() == 0
    assert padded[2, :, 0].tolist() == [0.0, 2.0, 3.0]
    assert torch.equal(g.take(padded), x)


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5, 6, 9])
def test_a_relative_context_decoder_serves_any_arm_count(m):
    policy = tiny_policy(2, share_decoders=True, arm_context="relative").eval()
    assert policy.decoders[0].arm_id is None  # no arm-id table: nothing limits m
    insts = Scenario(arms=m, targets=7 + m).generate(3, seed=m)
    plans = solve(policy, insts)  # batched
    assert all(validate(i, p) == [] for i, p in zip(insts, plans, strict=True))
    # one instance: the batch-of-one fast path, beyond the arm-id table's 8 arms too
    one = solve(policy, insts[:1])[0]  # (start times may differ in the last bit: numpy's sqrt)
    assert [[p.target for p in r] for r in one.routes] == [
        [p.target for p in r] for r in plans[0].routes
    ]


def test_the_rail_context_describes_the_free_band_between_neighbours():
    # Three arms at heights 0.2, 0.5, 0.8; the middle one busy over [0.4, 0.6].
    arms = torch.tensor([[[0.5, 0.0, 0.2, 0.2, 0.2, 0.0],
                          [0.5, 0.0, 0.5, 0.4, 0.6, 1.0],
                          [0.5, 0.0, 0.8, 0.8, 0.8, 0.0]]])  # fmt: skip
    # Four targets at z 0.1, 0.3, 0.45, 0.9; the one at 0.3 already picked.
    targets = torch.zeros(1, 4, 6)
    targets[0, :, 2] = torch.tensor([0.1, 0.3, 0.45, 0.9])
    targets[0, :, 3] = torch.tensor([1.0, 0.0, 1.0, 1.0])
    bottom, middle, top = (rail_context(arms, targets, torch.tensor([k]))[0] for k in range(3))
    # The bottom arm: from the targets' floor (0.1, included) to the middle arm's zone (0.4).
    torch.testing.assert_close(bottom, torch.tensor([0.5 / 3, 0.1 - 0.2, 0.4 - 0.2, 1 / 3]))
    # The middle arm: between 0.2 and 0.8; free targets inside: 0.45 of 3 free.
    torch.testing.assert_close(middle, torch.tensor([1.5 / 3, 0.2 - 0.5, 0.8 - 0.5, 1 / 3]))
    # The top arm: from 0.6 (excluded) to the targets' ceiling 0.9 (included).
    torch.testing.assert_close(top, torch.tensor([2.5 / 3, 0.6 - 0.8, 0.9 - 0.8, 1 / 3]))


def test_relative_context_needs_a_shared_decoder():
    with pytest.raises(ValueError, match="needs share_decoders"):
        PolicyConfig(arm_context="relative")
    with pytest.raises(ValueError, match="arm_context must be one of"):
        PolicyConfig(arm_context="absolute", share_decoders=True)
