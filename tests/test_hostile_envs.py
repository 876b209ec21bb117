"""Hostile input to every environment API: each bad action, constructor argument, seed or
``reset(options=...)`` raises HarvestError (a ValueError) on one line, naming what is wrong
(for an action: the arm, or the sub-env, and the action), and changes nothing.

Every env is one row of :data:`ENVS`: how to build it, reset it, send it one action of the
agent to act, and fingerprint its state; every bad input is one row of the tables below, so
each env meets each bad value. The same checks serve them all
(:mod:`marl_harvest.envs.base`), so the envs agree on what they refuse.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from marl_harvest import harvest_v0
from marl_harvest.envs.single_policy import HarvestSingleEnv
from marl_harvest.envs.torchrl_env import GROUP, HarvestTorchRLEnv
from marl_harvest.envs.vector import HarvestVectorEnv
from marl_harvest.errors import HarvestError
from marl_harvest.scenario import Scenario

SC = Scenario(name="h6", arms=2, targets=6)
OTHER = Scenario(name="o", arms=3, targets=6).generate(1, 0)[0]  # the wrong shape
B = 3


@dataclass(frozen=True)
class Env:
    name: str
    make: Callable[..., Any]
    #: an action of the agent to act, as the env takes it, with ``bad`` in its place
    send: Callable[[Any, Any], Any]
    state: Callable[[Any], Any]  # a fingerprint of everything a refused call must not change
    who: str  # what the error names for a bad action
    n_actions: Callable[[Any], int]
    args: tuple[str, ...]  # the constructor arguments it takes
    reset: Callable[..., Any] = lambda env, **kw: env.reset(**kw)
    options_key: str = "instance"


def _aec_state(env: Any) -> Any:
    agent = env.agent_selection
    return (
        env.state().tobytes(),
        agent,
        env.num_steps,
        env.observe(agent)["action_mask"].tobytes(),
    )


def _par_send(env: Any, bad: Any) -> Any:
    actor = env.unwrapped._episode.actor
    n = env.unwrapped._n
    return env.step({a: bad if k == actor else n for k, a in enumerate(env.agents)})


def _par_state(env: Any) -> Any:
    return (env.state().tobytes(), env.num_steps, tuple(env.agents))


def _gym_state(env: Any) -> Any:
    u = env.unwrapped
    return (u.state().tobytes(), u.num_steps, u.action_masks().tobytes())


def _vec_send(env: Any, bad: Any) -> Any:
    """A list of actions, WAIT but ``bad`` for sub-env 0 (as a user might build it)."""
    return env.step([bad] + [env.wait_action] * (B - 1))


def _vec_state(env: Any) -> Any:
    return (np.asarray(env.sim.state()).tobytes(), env._steps.tobytes(), env._autoreset.tobytes())


def _trl_send(env: Any, bad: Any) -> Any:
    """The action tensor with ``bad`` for the actor of sub-env 0 (its dtype, the batch's)."""
    try:
        one = torch.as_tensor(bad)
    except (TypeError, ValueError, RuntimeError, OverflowError):
        pytest.skip("not a value a tensor holds")
    if one.ndim != 0:
        pytest.skip("not one value")
    a = torch.full((B, SC.arms), SC.targets, dtype=one.dtype)
    a[0, int(env.sim.actor[0])] = one
    td = env._last
    td[GROUP, "action"] = a
    return env.step(td)


def _trl_reset(env: Any, seed: Any = None, options: Any = None) -> Any:
    if options is not None:
        raise HarvestError("TorchRL envs take no options")  # (no such argument: not a row)
    if seed is not None:
        env.set_seed(seed)
    env._last = env.reset()
    return env._last


def _trl_state(env: Any) -> Any:
    sim = env.sim
    return (sim.state().numpy().tobytes(), sim.actor.numpy().tobytes(), int(sim.t))


ENVS = [
    Env("aec", lambda **kw: harvest_v0.env(scenario=SC, **kw), lambda e, a: e.step(a),
        _aec_state, "arm 0 (arm_0)", lambda e: SC.targets + 1,
        ("max_cycles", "render_mode", "backend", "physics", "info_plan", "safety_mask")),
    Env("parallel", lambda **kw: harvest_v0.parallel_env(scenario=SC, **kw), _par_send,
        _par_state, "arm 0 (arm_0)", lambda e: SC.targets + 1,
        ("max_cycles", "render_mode", "backend", "physics", "info_plan", "safety_mask")),
    Env("gymnasium", lambda **kw: HarvestSingleEnv(scenario=SC, **kw), lambda e, a: e.step(a),
        _gym_state, "single policy", lambda e: SC.arms * SC.targets + 1,
        ("max_cycles", "render_mode", "backend", "physics", "illegal_action")),
    Env("gym.make", lambda **kw: gym.make("marl_harvest/Harvest-v0", scenario=SC, **kw),
        lambda e, a: e.step(a), _gym_state, "single policy", lambda e: SC.arms * SC.targets + 1,
        # (render_mode: gym.make handles it itself, before the env sees it)
        ("max_cycles", "backend", "physics", "illegal_action")),
    Env("vector", lambda **kw: HarvestVectorEnv(SC, **{"num_envs": B, **kw}), _vec_send,
        _vec_state, "sub-env 0", lambda e: SC.arms * SC.targets + 1,
        ("max_cycles", "num_envs", "sim_backend"), options_key="instances"),
    Env("torchrl", lambda **kw: HarvestTorchRLEnv(SC, **{"batch_size": B, "check_actions": True,
        **kw}), _trl_send, _trl_state, "sub-env 0: arm 0", lambda e: SC.targets + 1,
        ("batch_size", "device", "check_actions", "seed", "instances"), reset=_trl_reset),
]  # fmt: skip
IDS = [e.name for e in ENVS]


def _one_line(e: pytest.ExceptionInfo) -> str:
    text = str(e.value)
    assert isinstance(e.value, HarvestError) and "\n" not in text and text, text
    return text


# --------------------------------------------------------------------------- actions

#: (action, how the error shows it); every env refuses each, whatever its API.
BAD_ACTIONS = [
    ("3", "'3'"),
    (True, "True"),
    (np.bool_(True), "True"),
    (1.9, "1.9"),
    (2.0, "2.0"),
    (np.float64(1.0), "1.0"),
    (math.nan, "NaN"),
    (math.inf, "inf"),
    (None, "None"),
    ([1], "[1]"),
    (np.array([1]), "[1]"),
    ("WAIT", "'WAIT'"),
    (-1, "-1"),
    (10**30, str(10**30)),
    (np.int64(-5), "-5"),
]


def _fresh(env_row: Env, **kw: Any) -> Any:
    env = env_row.make(**kw)
    env_row.reset(env, seed=0)
    return env


@pytest.mark.parametrize("action,shown", BAD_ACTIONS, ids=[repr(a) for a, _ in BAD_ACTIONS])
@pytest.mark.parametrize("row", ENVS, ids=IDS)
def test_every_env_refuses_a_bad_action_and_changes_nothing(row, action, shown):
    env = _fresh(row)
    before = row.state(env)
    with pytest.raises(HarvestError) as e:
        row.send(env, action)
    text = _one_line(e)
    assert row.who in text or "actions must be integers" in text, text
    assert "action" in text, text
    assert shown in text or "actions must be integers" in text, text  # the value as sent
    assert row.state(env) == before


@pytest.mark.parametrize("row", ENVS, ids=IDS)
def test_every_env_takes_numpy_integers_and_0_d_arrays(row):
    """The other side of the rows above: integer kinds that are actions."""
    if row.name in ("vector", "torchrl"):
        pytest.skip("batched: the dtype of the whole batch (integers) is what counts")
    for kind in (int, np.int64, np.int32, np.uint8, np.asarray):
        env = _fresh(row)
        mask = (
            env.observe(env.agent_selection)["action_mask"]
            if row.name == "aec"
            else env.unwrapped.action_masks()
            if row.name in ("gymnasium", "gym.make")
            else None
        )
        if mask is None:  # parallel: the actor's first legal target
            u = env.unwrapped
            legal = int(np.flatnonzero(u._mask(u._episode.actor))[0])
        else:
            legal = int(np.flatnonzero(mask)[0])
        row.send(env, kind(legal))


def test_the_batched_envs_refuse_bad_batches():
    vec = _fresh(ENVS[4])
    before = _vec_state(vec)
    for bad in (np.zeros(B, dtype=float), np.zeros(B, dtype=bool), np.zeros(B + 1, dtype=int),
                np.array(["a"] * B), np.full(B, SC.arms * SC.targets + 1)):  # fmt: skip
        with pytest.raises(HarvestError) as e:
            vec.step(bad)
        _one_line(e)
        assert _vec_state(vec) == before
    trl = _fresh(ENVS[5])
    before = _trl_state(trl)
    # (a tensor of another shape: the tensordict refuses it itself)
    for bad in (torch.zeros(B, SC.arms), torch.zeros(B, SC.arms, dtype=torch.bool),
                torch.zeros(B, SC.arms, dtype=torch.complex64)):  # fmt: skip
        td = trl._last
        td[GROUP, "action"] = bad
        with pytest.raises(HarvestError) as e:
            trl.step(td)
        assert "actions must be integers" in _one_line(e)
        assert _trl_state(trl) == before
    bad_reset = trl._last.clone()
    bad_reset["_reset"] = torch.ones(B, 1, dtype=torch.float32)  # (another shape: tensordict's)
    with pytest.raises(HarvestError, match="_reset must be"):
        trl.reset(bad_reset)


# --------------------------------------------------------------------------- constructors

#: (argument, bad value, what the error names); a row applies to every env taking the argument.
BAD_ARGS = [
    ("max_cycles", -3, "max_cycles"),
    ("max_cycles", 0, "max_cycles"),
    ("max_cycles", 2.5, "max_cycles"),
    ("max_cycles", True, "max_cycles"),
    ("max_cycles", "4", "max_cycles"),
    ("max_cycles", np.float64(3.0), "max_cycles"),
    ("render_mode", "human", "render_mode"),
    ("render_mode", 3, "render_mode"),
    ("backend", "ode", "backend"),
    ("backend", 3, "backend"),
    ("physics", "strong", "physics"),
    ("info_plan", "yes", "info_plan"),
    ("safety_mask", 1, "safety_mask"),
    ("illegal_action", "ignore", "illegal_action"),
    ("illegal_action", None, "illegal_action"),
    ("num_envs", 0, "batch size"),
    ("num_envs", 2.5, "batch size"),
    ("num_envs", True, "batch size"),
    ("num_envs", "3", "batch size"),
    ("num_envs", 10**9, "batch size"),
    ("batch_size", -1, "batch size"),
    ("batch_size", "3", "batch size"),
    ("sim_backend", "tensorflow", "backend"),
    ("device", "nope", "device"),
    ("device", "cuda:7", "device"),
    ("check_actions", "yes", "check_actions"),
    ("seed", -1, "seed"),
    ("seed", 2**31, "seed"),
    ("seed", 1.5, "seed"),
    ("instances", 5, "instances"),
    ("instances", "abc", "instances"),
    ("instances", [1, 2, 3], "instance"),
]
SCENARIOS = [5, 3.2, ["cube"], {"arms": 2}]


def _cases() -> list[tuple[Env, str, Any, str]]:
    out = []
    for row in ENVS:
        for arg, value, says in BAD_ARGS:
            if arg in row.args:
                out.append((row, arg, value, says))
    return out


CASES = _cases()


@pytest.mark.parametrize(
    "row,arg,value,says", CASES, ids=[f"{r.name}-{a}={v!r}" for r, a, v, _ in CASES]
)
def test_every_env_refuses_a_bad_constructor_argument(row, arg, value, says):
    kw = {"backend" if arg == "sim_backend" else arg: value}
    with pytest.raises(HarvestError) as e:
        row.make(**kw)
    assert says in _one_line(e)


@pytest.mark.parametrize("scenario", SCENARIOS, ids=repr)
@pytest.mark.parametrize("row", ENVS, ids=IDS)
def test_every_env_refuses_a_scenario_of_the_wrong_type(row, scenario):
    make = {
        "aec": harvest_v0.env,
        "parallel": harvest_v0.parallel_env,
        "gymnasium": HarvestSingleEnv,
        "gym.make": lambda scenario: gym.make("marl_harvest/Harvest-v0", scenario=scenario),
        "vector": lambda scenario: HarvestVectorEnv(scenario, num_envs=B),
        "torchrl": lambda scenario: HarvestTorchRLEnv(scenario, batch_size=B),
    }[row.name]
    with pytest.raises(HarvestError) as e:
        make(scenario=scenario)
    assert "scenario must be a Scenario" in _one_line(e)


# --------------------------------------------------------------------------- reset

BAD_SEEDS = [-1, 2**31, 2**63, 1.5, "3", True, np.float64(2.0), [1]]


@pytest.mark.parametrize("seed", BAD_SEEDS, ids=repr)
@pytest.mark.parametrize("row", ENVS, ids=IDS)
def test_every_env_refuses_a_bad_seed_and_changes_nothing(row, seed):
    env = _fresh(row)
    before = row.state(env)
    with pytest.raises(HarvestError) as e:
        row.reset(env, seed=seed)
    assert _one_line(e).startswith("seed must be a non-negative integer or None, got")
    assert row.state(env) == before
    row.reset(env, seed=2**31 - 1)  # the largest seed is one


def _bad_options(key: str) -> list[Any]:
    wrong = [OTHER] * B if key == "instances" else OTHER
    return [5, "instance", [1], {"nope": 1}, {key: "x"}, {key: wrong}, {key: 7}]


@pytest.mark.parametrize("i", range(len(_bad_options("instance"))))
@pytest.mark.parametrize("row", [r for r in ENVS if r.name != "torchrl"], ids=IDS[:-1])
def test_every_env_refuses_bad_reset_options_and_changes_nothing(row, i):
    env = _fresh(row)
    before = row.state(env)
    options = _bad_options(row.options_key)[i]
    with pytest.raises(HarvestError) as e:
        row.reset(env, seed=1, options=options)
    text = _one_line(e)
    assert "options" in text, text
    assert row.state(env) == before
    row.reset(env, seed=1, options={})  # no options at all is fine


def test_the_documented_options_still_work():
    inst = SC.generate(1, 3)[0]
    for row in ENVS[:4]:
        env = row.make()
        row.reset(env, seed=0, options={"instance": inst})
        assert np.array_equal(env.unwrapped.instance.targets, inst.targets)
    vec = ENVS[4].make()
    vec.reset(options={"instances": [inst] * B})
    assert all(np.array_equal(p, inst.targets) for p in np.asarray(vec.sim.targets))
