"""SuperSuit wrappers on harvest_v0's dict observations, driven by masked random agents.

Most SuperSuit observation wrappers (dtype, flatten, normalize_obs, frame_stack, black_death,
agent_indicator, pad_observations) accept only Box spaces, and the action-repeating ones
(sticky_actions, frame_skip, delay_observations) replay stale actions that the masks no longer
allow. What applies: reward wrappers, and ``observation_lambda_v0`` with a space function that
keeps the dict. The vector constructors work because every arm ends at the same step, so
``MarkovVectorEnv`` needs no ``black_death``. Needs ``pip install 'marl-harvest[supersuit]'``.
Run: ``python examples/supersuit_random.py``.
"""

from __future__ import annotations

import argparse

import numpy as np
import supersuit as ss
from gymnasium import spaces

from marl_harvest import harvest_v0


def as_float64(obs: dict, space: spaces.Dict) -> dict:
    """dtype_v0 for dict observations: cast the features, keep the int8 mask."""
    return {**obs, "observation": obs["observation"].astype(np.float64)}


def float64_space(space: spaces.Dict, agent=None) -> spaces.Dict:
    box = space["observation"]
    return spaces.Dict({"observation": spaces.Box(-np.inf, np.inf, box.shape, np.float64),
                        "action_mask": space["action_mask"]})  # fmt: skip


def wrap(env):
    """The wrappers that work on both APIs: scaled reward, float64 features."""
    env = ss.reward_lambda_v0(env, lambda r: r / 10)
    return ss.observation_lambda_v0(env, as_float64, float64_space)


def aec_random(episodes: int = 5, seed: int = 0) -> list[float]:
    """The AEC loop of the README with Gymnasium's masked sampling; returns the makespans."""
    env = wrap(harvest_v0.env())
    spans = []
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        for s in env.action_spaces.values():
            s.seed(seed + ep)
        for agent in env.agent_iter():
            obs, reward, term, trunc, info = env.last()
            mask = obs["action_mask"]
            env.step(None if term or trunc else env.action_space(agent).sample(mask=mask))
        spans.append(info["makespan"])
    return spans


def vector_random(steps: int = 500, n_envs: int = 2, seed: int = 0) -> list[float]:
    """A Gymnasium-style vector loop: one sub-env per (copy, arm); returns finished makespans."""
    par = wrap(harvest_v0.parallel_env())
    m = len(par.possible_agents)
    venv = ss.pettingzoo_env_to_vec_env_v1(par)
    venv = ss.concat_vec_envs_v1(venv, n_envs, num_cpus=0, base_class="gymnasium")
    rng = np.random.default_rng(seed)
    obs, _ = venv.reset(seed=seed)
    ret, spans = np.zeros(venv.num_envs), []
    for _ in range(steps):
        actions = np.array([rng.choice(np.flatnonzero(mask)) for mask in obs["action_mask"]])
        obs, rew, term, trunc, infos = venv.step(actions)
        ret += rew
        for i in np.flatnonzero(term | trunc):
            # SuperSuit merges the reset's infos into the last step's, so the final makespan
            # is read from the summed (team) reward: return = -makespan.
            if i % m == 0:  # sub-env i is arm i % m of copy i // m
                spans.append(float(-ret[i] * 10))
            ret[i] = 0.0
    venv.close()
    return spans


def main(episodes: int = 5, steps: int = 500) -> None:
    spans = aec_random(episodes)
    print(f"AEC, {episodes} random episodes: mean makespan {np.mean(spans):.3f}")
    spans = vector_random(steps)
    print(f"vector env, {steps} steps: {len(spans)} episodes, mean makespan {np.mean(spans):.3f}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--steps", type=int, default=500)
    a = p.parse_args()
    main(a.episodes, a.steps)
