"""What every environment shares: construction, spaces and the checks of what users send.

The AEC and parallel views of harvest_v0 hold one :class:`marl_harvest.backends.analytic.Episode`
(the batch-of-one simulator) and differ only in how actions arrive and results leave. Every
environment (those two, the Gymnasium single-policy env, the Gymnasium vector env and the
TorchRL env) checks its input through the functions here, so all refuse the same things the
same way, with :class:`marl_harvest.problem.HarvestError` (a ``ValueError``, as illegal actions
always were) and one line that names what is wrong (for an action: the arm and the action):

* :func:`check_action` (:func:`check_action_array` for a batch): an action is a Python or
  numpy integer, or a 0-d integer array, in range; never a bool, a float (``2.0`` and NaN
  included), a string, None or a longer array;
* :func:`check_env_args`: the constructor's ``scenario`` (a Scenario, a TOML path or None),
  ``max_cycles`` (None or an integer >= 1), ``render_mode`` (None or one of the env's
  ``metadata["render_modes"]``), ``backend`` (``analytic`` or ``pybullet``), ``physics`` (a
  ``PhysicsConfig`` or None), the flags (bools) and the named choices;
* :func:`check_seed`: None or an integer in ``0..MAX_SEED`` (:mod:`marl_harvest.inputs`, the
  range of every ``--seed`` too);
* :func:`check_options`: ``reset(options=...)`` is None or a dict of the env's documented
  keys, each checked; an unknown key is refused.

A refused call changes nothing: the checks run before any state does.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from marl_harvest.backends import BACKENDS, check_backend, make_episode
from marl_harvest.envs.views import EpisodeViews
from marl_harvest.errors import HarvestError
from marl_harvest.inputs import MAX_SEED
from marl_harvest.problem import Instance
from marl_harvest.scenario import Scenario, resolve_scenario
from marl_harvest.sim import observation_dim, state_dim


def observation_space_for(n: int, m: int) -> spaces.Dict:
    """One arm's observation space: the flat observation and the int8 action mask."""
    return spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (observation_dim(n, m),), np.float32),
            "action_mask": spaces.Box(0, 1, (n + 1,), np.int8),
        }
    )


def is_integer(x: Any) -> bool:
    """A Python or numpy integer (a 0-d integer array too), never a bool: what every env takes
    as an action, a seed or ``max_cycles``."""
    if isinstance(x, bool | np.bool_):
        return False
    if isinstance(x, int | np.integer):
        return True
    return isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "iu"


def _shown(x: Any) -> str:
    """An action as the error shows it: its repr and type (NaN as NaN), on one short line."""
    if isinstance(x, float) and math.isnan(x):
        return "NaN"
    if x is None:
        return "None"
    text = " ".join(repr(x).split())
    return f"{text[:60]} ({type(x).__name__})"


# --------------------------------------------------------------------------- actions


def check_action(action: Any, n_actions: int, who: str, hint: str = "") -> int:
    """The action check of every environment: ``action`` as an int in ``0..n_actions - 1``.

    Python and numpy integers and 0-d integer arrays pass; a bool, a float (even ``2.0``), NaN,
    a string, None, a longer array or an integer out of range raises HarvestError
    ``"{who}: action {action} ..."`` (``who`` names the arm; ``hint`` says what to send).
    Whether a target is *legal* now is the simulator's to say, after this check."""
    if type(action) is int:  # the usual case first: bool is a subclass, not this type
        a = action
    elif is_integer(action):
        a = int(action)
    else:
        raise HarvestError(
            f"{who}: action {_shown(action)} is not an integer" + (f": {hint}" if hint else "")
        )
    if not 0 <= a < n_actions:
        raise HarvestError(
            f"{who}: action {a} is out of range 0..{n_actions - 1}" + (f": {hint}" if hint else "")
        )
    return a


def integer_dtype(dtype: Any) -> bool:
    """A numpy or torch integer dtype (bool is none)."""
    if isinstance(dtype, np.dtype):
        return dtype.kind in "iu"
    return not (dtype.is_floating_point or dtype.is_complex) and str(dtype) != "torch.bool"


def check_action_array(
    actions: Any, n_actions: int, shape: tuple[int, ...], who: Callable[[tuple[int, ...]], str]
) -> np.ndarray:
    """A batch of actions (array-like, ``shape``) as an int64 array, each as
    :func:`check_action` checks one: integers (the dtype says so: no bool, no float), in
    range; the first bad one raises the same error, ``who(index)`` naming its sub-env (and
    arm)."""
    try:
        a = np.asarray(actions)
    except (ValueError, TypeError):  # ragged lists, objects numpy cannot hold
        raise HarvestError(
            f"actions must be integers of shape {shape}, got {type(actions).__name__} that is "
            "not an array"
        ) from None
    if not isinstance(actions, np.ndarray) and a.dtype.kind in "iu":  # a list: numpy would
        flat = np.asarray(actions, dtype=object).ravel()  # take True for 1, so see each item
        if not all(is_integer(x) for x in flat):
            at = next(i for i, x in enumerate(flat) if not is_integer(x))
            check_action(flat[at], n_actions, who(tuple(map(int, np.unravel_index(at, a.shape)))))
    if a.shape != shape or not integer_dtype(a.dtype):
        raise HarvestError(
            f"actions must be integers of shape {shape}, got shape {a.shape} dtype {a.dtype}"
        )
    bad = (a < 0) | (a >= n_actions)
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        check_action(a[at], n_actions, who(at))
    return a.astype(np.int64, copy=False)


# --------------------------------------------------------------------------- arguments


def check_seed(seed: Any) -> int | None:
    """``seed`` as an int, or None: an integer in ``0..MAX_SEED`` (the project's seed range,
    every ``--seed`` too); a bool, a float or a string is refused."""
    if seed is None:
        return None
    if not is_integer(seed) or not 0 <= int(seed) <= MAX_SEED:
        raise HarvestError(
            f"seed must be a non-negative integer or None, got {_shown(seed)} (seeds are "
            f"0..{MAX_SEED})"
        )
    return int(seed)


def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise HarvestError(f"{name} must be True or False, got {_shown(value)}")
    return bool(value)


def check_env_args(
    scenario: Any,
    *,
    max_cycles: Any = None,
    render_mode: Any = None,
    render_modes: Sequence[str] = (),
    backend: Any = "analytic",
    physics: Any = None,
    flags: Mapping[str, Any] | None = None,
    choices: Mapping[str, tuple[Any, Sequence[str]]] | None = None,
) -> tuple[Scenario, int | None]:
    """The constructor check of every environment: the scenario (resolved) and ``max_cycles``
    as an int or None, once every argument is as documented: ``max_cycles`` None or an
    integer >= 1; ``render_mode`` None or in ``render_modes``; ``backend`` one of
    :data:`marl_harvest.backends.BACKENDS` (None: the env has no such argument); ``physics``
    None or a ``PhysicsConfig``; each of ``flags`` a bool; each of ``choices`` (name ->
    (value, allowed)) one of its values; ``scenario`` a Scenario, a TOML path or None."""
    if max_cycles is not None and (not is_integer(max_cycles) or int(max_cycles) < 1):
        raise HarvestError(
            f"max_cycles must be a positive integer or None, got {_shown(max_cycles)}"
        )
    if render_mode is not None and render_mode not in render_modes:
        raise HarvestError(f"render_mode {_shown(render_mode)} not in {list(render_modes)}")
    if backend is not None:
        if not isinstance(backend, str):
            raise HarvestError(
                f"backend must be one of {', '.join(BACKENDS)}, got {_shown(backend)}"
            )
        check_backend(backend)
    if physics is not None:
        from marl_harvest.physics.world import PhysicsConfig

        if not isinstance(physics, PhysicsConfig):
            raise HarvestError(f"physics must be a PhysicsConfig or None, got {_shown(physics)}")
    for name, value in (flags or {}).items():
        _check_flag(name, value)
    for name, (value, allowed) in (choices or {}).items():
        if not isinstance(value, str) or value not in allowed:
            raise HarvestError(
                f"{name} must be one of {', '.join(map(repr, allowed))}, got {_shown(value)}"
            )
    if scenario is not None and not isinstance(scenario, Scenario | str | os.PathLike):
        raise HarvestError(
            f"scenario must be a Scenario, a TOML path or None, got {_shown(scenario)}"
        )
    return resolve_scenario(scenario), None if max_cycles is None else int(max_cycles)


def check_options(options: Any, allowed: Mapping[str, Callable[[Any], Any]]) -> dict[str, Any]:
    """``reset(options=...)``: None (no options) or a dict of the documented keys ``allowed``
    (key -> the check that returns its value or raises); an unknown key is refused."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise HarvestError(
            f"options must be a dict or None, got {type(options).__name__}; the keys are "
            f"{', '.join(allowed)}"
        )
    unknown = [k for k in options if k not in allowed]
    if unknown:
        raise HarvestError(
            f"options: unknown key {_shown(unknown[0])}; the keys are {', '.join(allowed)}"
        )
    out = {}
    for key, value in options.items():
        try:
            out[key] = allowed[key](value)
        except HarvestError as e:
            raise HarvestError(f"options[{key!r}]: {e}") from None
    return out


def instance_option(n: int, m: int) -> Callable[[Any], Instance | None]:
    """The check of ``options["instance"]``: an Instance of ``m`` arms and ``n`` targets (None:
    draw one, as without the key)."""

    def check(value: Any) -> Instance | None:
        if value is None:
            return None
        if not isinstance(value, Instance):
            raise HarvestError(f"expected an Instance, got {_shown(value)}")
        if (value.n_arms, value.n_targets) != (m, n):
            raise HarvestError(
                f"has {value.n_arms} arms and {value.n_targets} targets; this environment was "
                f"built for {m} arms and {n} targets"
            )
        return value

    return check


def _ignored(value: Any) -> None:
    return None


def _outcome_seed(value: Any) -> int | None:
    return check_seed(value)


def episode_options(n: int, m: int) -> dict[str, Callable[[Any], Any]]:
    """The ``reset(options=...)`` keys of the AEC, parallel and single-policy envs:
    ``instance`` (an Instance of the env's shape, played instead of a drawn one),
    ``outcome_seed`` (under an outcome model, docs/rules.md §8: the episode's luck is
    ``outcome_rng(outcome_seed, 0)``'s, instead of the env's own generator's) and
    ``options``, accepted and ignored (PettingZoo's ``api_test`` sends
    ``options={"options": 1}`` to see that reset takes options at all)."""
    return {"instance": instance_option(n, m), "outcome_seed": _outcome_seed,
            "options": _ignored}  # fmt: skip


class HarvestEnvBase(EpisodeViews):
    """Constructor, spaces and checks of the AEC env and the parallel env."""

    metadata: dict[str, Any]

    def _setup(
        self,
        scenario: Scenario | str | os.PathLike | None,
        render_mode: str | None,
        max_cycles: int | None,
        info_plan: bool,
        backend: str,
        physics: Any,
        safety_mask: bool,
    ) -> None:
        self.scenario, self.max_cycles = check_env_args(
            scenario,
            max_cycles=max_cycles,
            render_mode=render_mode,
            render_modes=self.metadata["render_modes"],
            backend=backend,
            physics=physics,
            flags={"info_plan": info_plan, "safety_mask": safety_mask},
        )
        self.render_mode, self.info_plan = render_mode, bool(info_plan)
        n, m = self.scenario.targets, self.scenario.arms
        self.possible_agents = [f"arm_{k}" for k in range(m)]
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        self.state_space = spaces.Box(-np.inf, np.inf, (state_dim(n, m),), np.float32)
        # One space object per agent, so each can be seeded on its own.
        self.observation_spaces = {a: observation_space_for(n, m) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(n + 1) for a in self.possible_agents}
        self.backend = backend
        self._episode = make_episode(self.scenario, backend, physics, bool(safety_mask))
        self._n = n
        self._options = episode_options(n, m)
        self._hint = f"send a target index 0..{n - 1} or WAIT = {n}"
        self._zeros = np.zeros(n + 1, dtype=np.int8)
        self._wait_only = np.zeros(n + 1, dtype=np.int8)
        self._wait_only[n] = 1
        self._has_reset = False

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ shared steps

    def _reset_episode(self, seed: Any, options: dict[str, Any] | None) -> None:
        seed, opts = check_seed(seed), check_options(options, self._options)
        self._episode.reset(seed, opts.get("instance"), outcome_seed=opts.get("outcome_seed"))
        self._has_reset = True

    def _need_reset(self, what: str) -> None:
        if not self._has_reset:
            raise HarvestError(f"reset() must be called before {what}")

    def _action(self, k: int, action: Any) -> int:
        """``action`` of arm k as an int (:func:`check_action`); legality is the simulator's."""
        if type(action) is int and 0 <= action <= self._n:  # the usual case first
            return action
        return check_action(action, self._n + 1, f"arm {k} ({self.possible_agents[k]})", self._hint)

    def _apply(self, k: int, a: int) -> float:
        """One decision of arm k (the actor) on the episode; illegal ones raise, named."""
        try:
            return self._episode.step(a)
        except HarvestError:
            raise
        except ValueError as e:  # the simulator's explanation, already naming arm and action
            raise HarvestError(str(e)) from None

    def _mask(self, k: int) -> np.ndarray:
        """(n + 1,) int8: arm k's legal targets and WAIT."""
        ep = self._episode
        out = np.empty(self._n + 1, dtype=np.int8)
        out[:-1] = ep.legal[k]
        out[-1] = ep.wait_ok[k]
        return out

    # ------------------------------------------------------------------ views, after reset

    def state(self) -> np.ndarray:
        """The global state (for a centralised critic)."""
        self._need_reset("state()")
        return self._episode.state()

    def render(self) -> str | np.ndarray | None:
        """``ansi``: a status line; ``rgb_array``: an image (PyBullet's camera, or a drawing)."""
        if self.render_mode is not None:
            self._need_reset("render()")
        return super().render()
