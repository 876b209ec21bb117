"""The thesis's network (policies/thesis.py): any size, order invariant, learns under A2C, valid
plans, its weight count, files, the fast path, and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.policies import HarvestPolicy, PolicyConfig, load_policy, save_policy
from marl_harvest.policies.decoding import plan_greedy, rollout, solve_batched
from marl_harvest.policies.thesis import THESIS_WEIGHTS, weight_counts
from marl_harvest.problem import Instance, validate, write_instances
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers import get_solver
from marl_harvest.train import PolicyLoss, TrainConfig, _epoch_draw, train

GRU = {"formulation": "single", "encoder": "nazari", "decoder": "gru"}


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def gru_policy(width: int = 32, seed: int = 0) -> HarvestPolicy:
    torch.manual_seed(seed)
    return HarvestPolicy(PolicyConfig(embed_dim=width, hidden_dim=width, n_heads=4, **GRU)).eval()


def _routes(plan) -> list[list[int]]:
    return [[p.target for p in r] for r in plan.routes]


@pytest.mark.parametrize(("n", "m"), [(5, 1), (5, 4), (12, 2), (20, 3), (30, 2), (30, 4)])
def test_runs_on_any_size_with_legal_actions_and_valid_plans(n, m):
    policy = gru_policy()
    insts = Scenario(arms=m, targets=n).generate(6, seed=n + m)
    sim = HarvestSim.from_instances(insts)
    gen = torch.Generator().manual_seed(1)
    traj = rollout(policy, sim, greedy=False, generator=gen, record=True)
    chosen = traj.mask.gather(2, traj.action[..., None]).squeeze(2)
    assert bool(chosen[traj.valid].all())
    assert traj.hidden.shape == (*traj.valid.shape, 32) and traj.prev.shape == traj.valid.shape
    plans = sim.plans()
    assert all(validate(i, p) == [] for i, p in zip(insts, plans, strict=True))
    assert all(sorted(t for r in _routes(p) for t in r) == list(range(n)) for p in plans)


def test_invariant_to_the_order_of_the_targets():
    policy = gru_policy(64)
    insts = Scenario(arms=2, targets=15).generate(8, seed=4)
    rng = np.random.default_rng(0)
    perm = [
        Instance(
            i.homes, i.targets[rng.permutation(len(i.targets))], i.velocity, i.grasp_time, i.margin
        )  # fmt: skip
        for i in insts
    ]
    a = rollout(policy, HarvestSim.from_instances(insts))
    b = rollout(policy, HarvestSim.from_instances(perm))
    torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


def test_weight_count_beside_the_thesis():
    policy = HarvestPolicy(PolicyConfig(**GRU))  # Table 4: embedding and hidden size 128
    counts = weight_counts(policy)
    print("weights:", counts, "thesis:", THESIS_WEIGHTS)
    assert counts == {"total": 232_833, "actor": 182_528, "critic": 50_305,
                      "thesis_core": THESIS_WEIGHTS}  # fmt: skip
    assert counts["total"] == sum(p.numel() for p in policy.parameters())


def test_fast_path_and_batched_decoding_give_the_rollout_plan():
    policy = gru_policy(64, seed=3)
    insts = Scenario(arms=3, targets=11).generate(4, seed=9)
    sim = HarvestSim.from_instances(insts)
    ms = rollout(policy, sim)
    batched = solve_batched(policy, insts)
    for k, inst in enumerate(insts):
        one = plan_greedy(policy, inst)
        assert _routes(one) == _routes(sim.plans()[k]) == _routes(batched[k])
        assert one.makespan == pytest.approx(float(ms[k]), rel=1e-12)


def test_saves_loads_and_plans_identically(tmp_path):
    policy = gru_policy(32, seed=5)
    path = tmp_path / "gru.pt"
    save_policy(path, policy)
    back = load_policy(path)
    assert back.cfg.decoder == "gru"
    insts = Scenario(arms=2, targets=10).generate(5, seed=6)
    assert torch.equal(rollout(policy, HarvestSim.from_instances(insts)),
                       rollout(back, HarvestSim.from_instances(insts)))  # fmt: skip
    solver = get_solver(f"policy:{path}")
    for inst in insts:
        assert _routes(solver.solve([inst])[0]) == _routes(plan_greedy(policy, inst))
    with pytest.raises(HarvestError, match=r"\+search needs a pointer-decoder policy"):
        get_solver(f"policy:{path}+search")


def test_old_policy_files_without_the_decoder_key_load_as_pointer(tmp_path):
    torch.manual_seed(0)
    policy = HarvestPolicy(PolicyConfig(formulation="single", embed_dim=32, hidden_dim=32,
                                        n_heads=4, n_layers=1))  # fmt: skip
    save_policy(tmp_path / "p.pt", policy)
    blob = torch.load(tmp_path / "p.pt", weights_only=True)
    del blob["config"]["decoder"]
    torch.save(blob, tmp_path / "old.pt")
    assert load_policy(tmp_path / "old.pt").cfg.decoder == "pointer"
    blob["config"]["decoder"] = "lstm"
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(HarvestError, match="decoder must be 'pointer' or 'gru'"):
        load_policy(tmp_path / "bad.pt")


@pytest.mark.parametrize(
    ("argv", "msg"),
    [(["--decoder", "gru"], "--formulation single"),
     (["--decoder", "gru", "--formulation", "single"], "--encoder nazari"),
     (["--decoder", "gru", "--formulation", "single", "--encoder", "nazari", "--hidden-dim",
       "64"], "--hidden-dim must equal --embed-dim"),
     (["--decoder", "rnn"], "--decoder: must be one of")],
)  # fmt: skip
def test_bad_decoder_flags_are_one_line_errors(argv, msg, capsys, tmp_path):
    assert main(["train", *argv, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1


def test_re_evaluation_from_the_stored_carry_gives_the_rollout_log_probs():
    policy = gru_policy(32, seed=1).train()
    insts = Scenario(arms=2, targets=9).generate(6, seed=2)
    sim = HarvestSim.from_instances(insts, dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    traj = rollout(policy, sim, greedy=False, generator=gen, record=True)
    tt, bb = traj.valid.nonzero(as_tuple=True)
    logp, _, value = PolicyLoss(policy)(
        traj.xyz, bb, traj.inputs[tt, bb], traj.state[tt, bb], traj.mask[tt, bb],
        traj.action[tt, bb], 9, 2, True, hidden=traj.hidden[tt, bb], prev=traj.prev[tt, bb],
    )  # fmt: skip
    torch.testing.assert_close(logp, traj.logp[tt, bb], rtol=1e-5, atol=1e-5)
    logp.sum().backward()  # gradients reach the GRU and the decoder's input embedding
    assert policy.thesis.gru.weight_ih.grad.abs().sum() > 0
    assert policy.thesis.dec_embed.weight.grad.abs().sum() > 0
    assert value.shape == logp.shape


def test_epoch_draws_go_through_the_pool_once_per_epoch():
    draws = _epoch_draw(10, 0, 0, 0, 30)
    for e in range(3):
        assert sorted(draws[10 * e : 10 * e + 10]) == list(range(10))
    assert draws[:10] != draws[10:20]
    assert _epoch_draw(10, 0, 0, 7, 6) == draws[7:13]  # stateless: a resume continues exactly


@pytest.mark.slow
def test_a_short_a2c_run_with_the_thesis_settings_improves_on_its_start(tmp_path):
    scen = Scenario(arms=2, targets=6)
    write_instances(tmp_path / "pool.json", scen.generate(64, seed=19))
    cfg = TrainConfig(instances=str(tmp_path / "pool.json"), pool_epochs=True, updates=40,
                      sample_size=64, pomo=1, augment=False, batch_size=64, algo="a2c",
                      baseline="critic", norm_adv=False, lr=1e-3, val_every=40, val_size=32,
                      embed_dim=32, hidden_dim=32, threads=1, out=str(tmp_path / "run"),
                      **GRU)  # fmt: skip
    torch.manual_seed(cfg.seed)  # the run's initial weights
    start = HarvestPolicy(PolicyConfig(n_arms=2, embed_dim=32, hidden_dim=32, **GRU)).eval()
    val = scen.generate(64, seed=19)[:32]  # the pool's first instances: the validation set
    before = float(rollout(start, HarvestSim.from_instances(val)).mean())
    summary = train(cfg)
    print(f"greedy validation makespan: start {before:.4f}, after 40 updates "
          f"{summary['best_val_makespan']:.4f}")  # fmt: skip
    assert summary["best_val_makespan"] < before - 0.05


@pytest.fixture(scope="module")
def thesis_policies(tmp_path_factory):
    """A folder with tiny gru policies under the thesis rows' names (a few A2C updates)."""
    folder = tmp_path_factory.mktemp("policies")
    for name, m, n in (("cube10_1arm_thesis", 1, 10), ("cube10_2arm_thesis", 2, 10),
                       ("cube20_2arm_thesis", 2, 20)):  # fmt: skip
        scen = Scenario(arms=m, targets=n)
        write_instances(folder / f"{name}.json.pool", scen.generate(16, seed=1))
        cfg = TrainConfig(instances=str(folder / f"{name}.json.pool"), updates=2, sample_size=16,
                          pomo=1, augment=False, batch_size=16, algo="a2c", baseline="critic",
                          norm_adv=False, val_every=1, val_size=4, embed_dim=16, hidden_dim=16,
                          threads=1, out=str(folder / f"run_{name}"), **GRU)  # fmt: skip
        train(cfg)
        (folder / f"{name}.pt").write_bytes((folder / f"run_{name}" / "best.pt").read_bytes())
    return folder


def _experiment(name: str, out, policies, *extra: str) -> tuple[dict, str]:
    import json

    argv = ["experiment", name, "--quick", "--out-dir", str(out), "--policies-dir", str(policies)]
    assert main([*argv, *extra]) == 0
    return json.loads((out / f"{name}.json").read_text()), (out / f"{name}.md").read_text()


@pytest.mark.slow
def test_generalisation_has_thesis_rows_where_the_files_are(thesis_policies, tmp_path):
    data, md = _experiment("generalisation", tmp_path, thesis_policies, "--count", "1")
    for k in ("cube10_2arm_thesis", "cube20_2arm_thesis"):
        assert set(data["results"][k]) == {"5", "10"} and f"| {k}" in md
        assert all(r["invalid"] == 0 for r in data["results"][k].values())
    assert any("GRU decoder" in note for note in data["notes"])
    empty = tmp_path / "none"
    empty.mkdir()
    data, md = _experiment("generalisation", tmp_path / "b", empty, "--count", "1")
    assert not any("thesis" in k for k in data["results"]) and "GRU decoder" not in md


@pytest.mark.slow
def test_inference_time_times_the_thesis_network(thesis_policies, tmp_path):
    data, md = _experiment("inference_time", tmp_path, thesis_policies, "--count", "2")
    assert data["thesis_policy"]["decoder"] == "gru"
    per = data["results"]["thesis network greedy, one at a time"]
    assert set(per) == {"5", "20"} and all(r["mean_s"] > 0 for r in per.values())
    assert "thesis network greedy, batched" in md
    assert not any(k.startswith("policy ") for k in data["results"])  # no multi policy here


@pytest.mark.slow
def test_arm_improvement_has_a_thesis_row_with_both_files(thesis_policies, tmp_path):
    data, md = _experiment("arm_improvement", tmp_path, thesis_policies, "--count", "2")
    assert data["invalid_plans"]["thesis"] == 0
    imp = np.array(data["results"]["thesis"]["improvement"], dtype=float)
    assert imp.shape == (2, 2) and np.all(np.isfinite(imp))
    assert data["point_v1_g1"]["thesis"]["thesis_table5"] == [14.16, 8.03]
    assert "| **thesis** |" in md
