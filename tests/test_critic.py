"""The centralised pointer-network critic: any n and m, permutation-invariant in the targets,
value normalisation, explained variance, and short centralised runs that learn."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from marl_harvest.policies import HarvestPolicy, PolicyConfig, load_policy, save_policy
from marl_harvest.policies.decoding import rollout
from marl_harvest.policies.model import ValueNorm
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.sim import features as feat
from marl_harvest.train import ARCHITECTURE, TrainConfig, explained_variance, train

TINY = {"embed_dim": 32, "hidden_dim": 32, "n_layers": 1, "n_heads": 4}


def _policy(critic: str, m: int = 2) -> HarvestPolicy:
    torch.manual_seed(0)
    return HarvestPolicy(PolicyConfig(n_arms=m, critic=critic, **TINY)).eval()


def _states(n: int, m: int, seed: int = 0) -> tuple[torch.Tensor, HarvestSim]:
    """States met along a greedy rollout of a fresh policy (mid-episode, not only the start)."""
    sim = HarvestSim.from_instances(Scenario(targets=n, arms=m).generate(3, seed))
    traj = rollout(_policy("pointer", m), sim, record=True)
    return traj.state[traj.valid], sim


@pytest.mark.slow
@pytest.mark.parametrize("critic", ["pointer", "pointer_shared"])
@pytest.mark.parametrize(("n", "m"), [(1, 1), (5, 2), (12, 3), (30, 4), (7, 6)])
def test_the_critic_runs_on_any_n_and_m(critic, n, m):
    states, _ = _states(n, m)
    v = _policy(critic, m).value(states, n, m)
    assert v.shape == (len(states),) and bool(torch.isfinite(v).all())
    assert len(set(np.round(v.detach().numpy(), 6))) > 1  # it reads the state


@pytest.mark.parametrize("critic", ["pointer", "pointer_shared"])
def test_the_critic_attends_over_the_targets_in_any_order(critic):
    n, m = 9, 2
    states, _ = _states(n, m)
    pol = _policy(critic, m)
    at = feat.state_slices(n, m)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(3))
    shuffled = states.clone()
    tgt = states[:, at["targets"]].view(-1, n, feat.TARGET_FEATURES)
    shuffled[:, at["targets"]] = tgt[:, perm].reshape(len(states), -1)
    with torch.no_grad():
        a, b = pol.value(states, n, m), pol.value(shuffled, n, m)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    # ... and the value depends on which targets are left, not only on their number.
    moved = states.clone()
    moved[:, at["targets"]] = tgt.roll(1, dims=2).reshape(len(states), -1)  # other coordinates
    with torch.no_grad():
        assert not torch.allclose(pol.value(moved, n, m), a, atol=1e-4)


def test_the_value_norm_learns_the_scale_and_maps_back():
    norm = ValueNorm(beta=0.9)
    x = torch.tensor([-10.0, -12.0, -8.0, -11.0])
    assert torch.equal(norm.normalize(x), x)  # (0, 1) before any update
    for _ in range(200):
        norm.update(x)
    mean, std = norm.stats()
    assert math.isclose(float(mean), float(x.mean()), rel_tol=1e-4)
    assert math.isclose(float(std), float(x.std(unbiased=False)), rel_tol=1e-3)
    torch.testing.assert_close(norm.denormalize(norm.normalize(x)), x)


def test_explained_variance_is_one_for_a_perfect_critic_and_zero_for_the_mean():
    r = torch.tensor([[1.0, 2.0], [3.0, 5.0]])
    valid = torch.tensor([[True, True], [True, False]])
    assert explained_variance(r, r, valid) == 1.0
    mean = torch.full_like(r, float(r[valid].mean()))
    assert abs(explained_variance(mean, r, valid)) < 1e-12


def test_the_critic_and_its_statistics_are_kept_in_the_policy_file(tmp_path):
    pol = _policy("pointer")
    pol.value_norm.update(torch.tensor([-7.0, -9.0]))
    save_policy(tmp_path / "p.pt", pol)
    back = load_policy(tmp_path / "p.pt")
    assert back.cfg.critic == "pointer"
    for k, v in pol.state_dict().items():
        assert torch.equal(v, back.state_dict()[k]), k
    assert float(back.value_norm.stats()[0]) == pytest.approx(-8.0)


def _cfg(tmp_path, name, **kw) -> TrainConfig:
    base = {"scenario": "", "updates": 12, "sample_size": 128, "pomo": 8, "val_every": 12,
            "val_size": 16, "threads": 1, "seed": 1, "lr": 3e-3, **TINY}  # fmt: skip
    base.pop("n_heads")
    return TrainConfig(**(base | kw | {"out": str(tmp_path / name)}))


def _start_makespan(cfg: TrainConfig) -> float:
    """The greedy validation makespan of the weights a run starts from (built as train does)."""
    torch.manual_seed(cfg.seed)
    arch = {k: getattr(cfg, k) for k in ARCHITECTURE}
    pol = HarvestPolicy(PolicyConfig(n_arms=2, **arch)).eval()
    val = Scenario().generate(cfg.val_size, cfg.val_seed)
    return float(rollout(pol, HarvestSim.from_instances(val, dtype=torch.float32)).mean())


@pytest.mark.parametrize(
    "kw",
    [{"algo": "a2c", "baseline": "critic", "batch_size": 64},
     {"algo": "ppo", "baseline": "critic", "batch_size": 64, "ppo_steps": 2}],
    ids=["a2c", "ppo"],
)  # fmt: skip
@pytest.mark.slow
def test_a_short_centralised_run_improves_on_its_start(tmp_path, kw):
    cfg = _cfg(tmp_path, kw["algo"], **kw)
    start = _start_makespan(cfg)
    summary = train(cfg)
    assert summary["best_val_makespan"] < start - 0.05, (start, summary["best_val_makespan"])
    rows = (tmp_path / kw["algo"] / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    last = dict(zip(header, rows[-1].split(","), strict=True))
    assert last["value_loss"] != "" and math.isfinite(float(last["critic_ev"]))


@pytest.mark.slow
def test_resume_is_exact_with_the_critic_and_its_normaliser(tmp_path):
    kw = {"algo": "a2c", "baseline": "shared+critic", "updates": 4, "val_every": 2,
          "sample_size": 32, "pomo": 4, "batch_size": 16, "schedule": "constant"}  # fmt: skip
    train(_cfg(tmp_path, "a", **kw))
    train(_cfg(tmp_path, "b", **(kw | {"updates": 2})))
    train(_cfg(tmp_path, "b", **kw, resume=str(tmp_path / "b")))
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert float(a["critic.norm.debias"]) > 0  # the statistics were updated ...
    for k in a:
        assert torch.equal(a[k], b[k]), k  # ... and resumed exactly, with every weight


def test_init_from_a_file_with_another_critic_keeps_the_actors(tmp_path, capsys):
    torch.manual_seed(0)
    src = HarvestPolicy(PolicyConfig(critic="pooled", embed_dim=32, hidden_dim=32, n_layers=1))
    save_policy(tmp_path / "old.pt", src)
    cfg = _cfg(tmp_path, "ft", updates=1, lr=0.0, critic="pointer", init=str(tmp_path / "old.pt"))
    train(cfg)
    assert "the critic starts fresh" in capsys.readouterr().err
    tuned = torch.load(tmp_path / "ft" / "last.pt", weights_only=True)["model"]
    for k, v in src.state_dict().items():
        if not k.startswith("critic."):
            assert torch.equal(v, tuned[k]), k
    assert any(k.startswith("critic.glimpses") for k in tuned)
