"""Playing a plan on a backend (``marl_harvest.backends.play``) and an environment's episode
read through its public ``episode``: what the logging layer records, without driving anything."""

from __future__ import annotations

import warnings

import pytest

from marl_harvest import harvest_v0
from marl_harvest.backends.analytic import Episode
from marl_harvest.backends.play import PlayedPlan, decisions_from_plan, play_plan
from marl_harvest.errors import HarvestError
from marl_harvest.problem import Pick, Plan
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim, follow_plans
from marl_harvest.solvers import get_solver

SMALL = Scenario(name="cube6_2arm", arms=2, targets=6)


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def _planned(seed: int = 0):
    inst = SMALL.generate(1, seed)[0]
    return inst, get_solver("nearest_neighbour").solve([inst], seed=seed)[0]


def test_analytic_play_is_the_plans_decision_log():
    inst, plan = _planned()
    sim = HarvestSim.from_instances([inst], backend="numpy")
    follow_plans(sim, [plan])
    with play_plan(SMALL, inst, "nearest_neighbour", plan) as played:
        assert isinstance(played, PlayedPlan)
        assert played.backend == "analytic" and played.episode is None
        assert played.decisions == sim.decisions(0) == decisions_from_plan(inst, plan)
        assert played.wall_s >= 0.0


def test_a_hand_made_plan_gives_its_picks_in_start_order():
    """Starts that are not decision instants: no re-simulation, the picks alone."""
    inst, _ = _planned()
    plan = Plan(routes=[[Pick(2, 0.5), Pick(0, 9.0)], [Pick(1, 0.25)]], makespan=10.0)
    assert decisions_from_plan(inst, plan) == [(1, 1, 0.25), (0, 2, 0.5), (0, 0, 9.0)]


def test_pybullet_play_hands_over_the_finished_episode_and_closes_it():
    pytest.importorskip("pybullet")
    inst, plan = _planned(1)
    with play_plan(SMALL, inst, "nearest_neighbour", plan, backend="pybullet") as played:
        ep = played.episode
        assert played.decisions is None and ep.done and ep.world is not None
        assert sorted(p.target for r in ep.plan().routes for p in r) == list(range(6))
    assert ep.world is None  # closed on leaving the block


def test_play_names_an_unknown_backend():
    inst, plan = _planned()
    with pytest.raises(HarvestError, match="backend 'mujoco' is not one of analytic, pybullet"):
        play_plan(SMALL, inst, "nearest_neighbour", plan, backend="mujoco")


@pytest.mark.parametrize("make", [harvest_v0.env, harvest_v0.parallel_env])
def test_an_environment_shows_its_episode(make):
    env = make(scenario=SMALL)
    env.reset(seed=4)
    raw = env.unwrapped
    ep = raw.episode
    assert isinstance(ep, Episode)
    assert ep.instance is raw.instance and ep.sim is raw.simulator
    env.close()
