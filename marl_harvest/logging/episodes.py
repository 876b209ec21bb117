"""Recording episodes: what turns a plan, a decision log, a PettingZoo episode or a PyBullet
episode into :class:`~marl_harvest.logging.recorder.Recorder` calls.

* :func:`record_episode` (a decision log, e.g. ``HarvestSim.decisions(b)``);
* :func:`record_plan` (a plan: re-simulated to recover its waits,
  :func:`~marl_harvest.backends.play.decisions_from_plan`);
* :func:`record_env_episode` (a finished PettingZoo episode);
* :func:`record_physics_episode` (a finished
  :class:`~marl_harvest.backends.pybullet.PhysicsEpisode`);
* :class:`RecordEpisode` (a PettingZoo AEC wrapper that records every step);
* :func:`play_and_record` (record what :func:`~marl_harvest.backends.play.play_plan` played:
  the one tail of ``marl-harvest run`` and ``simulate``).

Nothing here plays an episode: the backends do (:mod:`marl_harvest.backends.play`,
:mod:`marl_harvest.backends.control`), and an environment's episode is read through its public
``episode`` and ``simulator``.
"""

from __future__ import annotations

import math
import os
import time
import weakref
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pettingzoo.utils.wrappers import BaseWrapper

from marl_harvest.atomic import check_output, safe_file_name
from marl_harvest.backends import check_backend
from marl_harvest.backends.play import decisions_from_plan, play_plan
from marl_harvest.errors import HarvestError
from marl_harvest.logging.layout import layout_beside, write_layout
from marl_harvest.logging.motion import MeasuredMove
from marl_harvest.logging.recorder import CHUNK_SIZE, Recorder, event_token
from marl_harvest.physics.robot import scara_urdf
from marl_harvest.problem import Instance, Plan
from marl_harvest.scenario import Scenario


def record_episode(
    path: str | os.PathLike,
    instance: Instance,
    decisions: Iterable[tuple[Any, ...]],
    *,
    method: str = "",
    seed: int | None = None,
    scenario: str = "",
    plan: Plan | None = None,
    plan_path: str | os.PathLike | None = None,
    makespan: float | None = None,
    truncated: bool = False,
) -> Path:
    """Write a finished episode from its decision log ((arm, action, time), action n = WAIT; or
    ``HarvestSim.decisions(raw=True)``'s (arm, code, time, z), yields included)."""
    with Recorder(
        path, instance, method=method, seed=seed, scenario=scenario, plan=plan, plan_path=plan_path
    ) as rec:
        for arm, action, t, *z in decisions:
            rec.decide(arm, action, t, z=z[0] if z else None)
        return rec.finish(makespan, truncated=truncated)


def record_plan(path: str | os.PathLike, instance: Instance, plan: Plan, **kwargs: Any) -> Path:
    """Write the episode of a plan (keyword arguments as :func:`record_episode`)."""
    kwargs.setdefault("makespan", plan.makespan)
    return record_episode(path, instance, decisions_from_plan(instance, plan), plan=plan, **kwargs)


def record_env_episode(
    env: Any, path: str | os.PathLike, *, method: str = "policy", seed: int | None = None
) -> Path:
    """Write the episode a PettingZoo env has played so far, from ``env.unwrapped.simulator``
    (a PyBullet env's finished episode through :func:`record_physics_episode`)."""
    raw = env.unwrapped
    sim = raw.simulator
    if sim is None or raw.instance is None:
        raise HarvestError("the environment has no episode yet: call reset() first")
    truncated = bool(any(getattr(raw, "truncations", {}).values())) or bool(sim.truncated[0])
    scenario = getattr(getattr(raw, "scenario", None), "name", "")
    if getattr(raw, "backend", "analytic") == "pybullet":
        return record_physics_episode(
            path, raw.episode, method=method, seed=seed, scenario=scenario
        )
    with Recorder(path, raw.instance, method=method, seed=seed, scenario=scenario) as rec:
        for arm, action, t, z in sim.decisions(0, raw=True):
            rec.decide(arm, action, t, z=z)
        if bool(sim.done[0]) or truncated:
            return rec.finish(float(sim.makespan[0]), truncated=truncated)
    return Path(path)  # unfinished: closed as aborted


def physics_decisions(episode: Any) -> list[tuple[Any, ...]]:
    """(arm, target or WAIT, time, measured outcome) of a PhysicsEpisode, in decision order;
    a yield is (arm, YIELD = 2n + 1, time, measured outcome, height).

    ``episode.sim.decisions(0)`` logs a move the physics rejected as action ``n + 1 + j``, and
    ``episode.record.moves`` holds the MoveResults in the order they ended; an arm has one move
    at a time, so its moves pair with its target decisions in order. The instants (arrival,
    failure) and the recorded path are the world's own (``MoveResult.arrive``, ``failed_at``,
    ``path``). A move still going when the episode was truncated ends, as failed (reason
    "truncated"), at the makespan, with the path the world has so far.
    """
    world = episode.world
    if world is None:
        raise HarvestError("the physics episode is closed: record it before episode.close()")
    n = episode.instance.n_targets
    moves: dict[int, list[Any]] = {}
    for mv in reversed(episode.record.moves):
        moves.setdefault(mv.arm, []).append(mv)  # reversed: pop() gives the earliest
    makespan = float(episode.sim.makespan[0])
    out: list[tuple[Any, ...]] = []
    for arm, action, t, z in episode.sim.decisions(0, raw=True):
        if action == n:
            out.append((arm, n, t, None))
            continue
        if action in (2 * n + 1, 3 * n + 2):  # a yield (refused: 3n + 2)
            queue = moves.get(arm, [])
            mv = queue.pop() if queue else None
            end = max(makespan, t) if mv is None else float(mv.end)
            failed = mv is None or mv.failed
            measured = MeasuredMove(end, failed_at=end if failed else None,
                                    reason="truncated" if mv is None else event_token(mv.reason),
                                    path=() if mv is None else mv.path)  # fmt: skip
            out.append((arm, 2 * n + 1, t, measured, z))
            continue
        j = action if action < n else action - n - 1
        queue = moves.get(arm, [])
        if not queue:
            if not episode.truncated:
                raise HarvestError(f"arm {arm}: the move to target {j} at t={t!r} never ended")
            end = max(makespan, t)
            path = world.move_path(arm)
            out.append((arm, j, t, MeasuredMove(end, failed_at=end, reason="truncated", path=path)))
            continue
        mv = queue.pop()
        if mv.target != j or mv.failed != (action > n) or abs(mv.start - t) > 1e-6 * max(1, t):
            raise HarvestError(
                f"arm {arm}: the decision for target {j} at t={t!r} does not match the physics "
                f"move {mv}"
            )
        end = float(mv.end)
        if not mv.failed:
            out.append((arm, j, t, MeasuredMove(end, arrive=mv.arrive, path=mv.path)))
            continue
        reason = "collision" if mv.other_arm is not None else event_token(mv.reason)
        out.append(
            (arm, j, t, MeasuredMove(end, None, mv.failed_at, reason, mv.other_arm, mv.path))
        )
    left = [mv for q in moves.values() for mv in q]
    if left:
        raise HarvestError(f"physics moves without a decision: {left[:3]}")
    return out


def record_physics_episode(
    path: str | os.PathLike,
    episode: Any,
    *,
    method: str = "",
    seed: int | None = None,
    scenario: str | None = None,
    plan_path: str | os.PathLike | None = None,
    chunk_size: int = CHUNK_SIZE,
) -> Path:
    """Write a finished :class:`~marl_harvest.backends.pybullet.PhysicsEpisode` (before its
    ``close()``: the geometry comes from its world) with the times PyBullet measured.

    The arms stand on the world's rails with its link lengths and move as the world sampled
    them (metadata ``motion: physics``; ``PhysicsConfig.motion_rate=0`` leaves the motion
    modelled); /episode says ``backend: "pybullet"`` with the physics settings, and its summary
    the collisions and failed moves.
    """
    world = episode.world
    decisions = physics_decisions(episode)
    cfg = episode.config
    extra = {
        "rule_margin": float(cfg.rule_margin),
        "safety_mask": bool(episode.safety_mask),
        "dwell": float(world.dwell),
        "collision_penalty": float(cfg.collision_penalty),
        "time_step": float(cfg.time_step),
    }
    name = episode.scenario.name if scenario is None else scenario
    recorded = all(d[3] is None or d[3].path or d[1] == 2 * episode.n + 1 for d in decisions)
    urdf = scara_urdf(world.robot.with_links(world.l1, world.l2))  # the arm PyBullet ran
    with Recorder(
        path,
        episode.instance,
        method=method,
        seed=seed,
        scenario=name,
        plan=episode.plan(),
        plan_path=plan_path,
        chunk_size=chunk_size,
        backend="pybullet",
        rails=world.rail_axes,
        links=(world.l1, world.l2),
        extra=extra,
        motion="physics" if recorded else "modelled",
        urdf=urdf,
        # The episode is over: it is written in one go (tens of ms), so flushing each simulated
        # second would protect nothing and cost a chunk each (a tenth of the write).
        flush_every_s=math.inf,
    ) as rec:
        rec.attach("robot.urdf", "application/xml", urdf.encode())  # the arm PyBullet ran
        for arm, action, t, measured, *z in decisions:
            rec.decide(arm, action, t, measured, z=z[0] if z else None)
        return rec.finish(float(episode.sim.makespan[0]), truncated=bool(episode.truncated))


def default_log_path(
    scenario: str,
    method: str,
    seed: int | None,
    folder: str = "logs",
    backend: str = "analytic",
) -> Path:
    """``logs/<scenario>_<method>[_<backend>]_s<seed>.mcap`` (the backend when not analytic)."""
    safe = safe_file_name(f"{scenario or 'episode'}_{method or 'method'}".replace("+", "_"))
    if backend != "analytic":
        safe += f"_{backend}"
    return Path(folder) / f"{safe}_s{seed if seed is not None else 'x'}.mcap"


class RecordEpisode(BaseWrapper):
    """PettingZoo AEC wrapper: every episode is streamed to an MCAP file as it is played.

    A PyBullet env (``backend="pybullet"``) knows a move's outcome only when it ends, so its
    episode is written when it ends (:func:`record_physics_episode`); an unfinished one leaves
    no file. ``path`` may hold ``{episode}`` (0, 1, ...) and ``{seed}``; without them episodes
    after the first get ``-1``, ``-2``, ... before the suffix. A file is finished when the episode
    terminates or truncates; one left unfinished (a later ``reset``, ``close``, or the
    interpreter exiting after an exception) is closed and marked aborted.
    """

    def __init__(self, env: Any, path: str | os.PathLike, *, method: str = "policy") -> None:
        super().__init__(env)
        self.path_template = str(path)
        self.method = method
        self.recorder: Recorder | None = None
        self.paths: list[Path] = []
        self._seen = 0
        self._finalizer: weakref.finalize | None = None
        self._physics: tuple[Path, int | None, str] | None = None  # a PyBullet episode to write

    def _path_for(self, index: int, seed: int | None) -> Path:
        if "{" in self.path_template:
            return Path(self.path_template.format(episode=index, seed=seed))
        p = Path(self.path_template)
        return p if index == 0 else p.with_name(f"{p.stem}-{index}{p.suffix}")

    def _stop(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # closes the recorder once (a no-op when finished)
            self._finalizer = None
        self.recorder = None
        self._physics = None

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        self._stop()
        self.env.reset(seed=seed, options=options)
        raw = self.env.unwrapped
        path = self._path_for(len(self.paths), seed)
        scenario = getattr(getattr(raw, "scenario", None), "name", "")
        if getattr(raw, "backend", "analytic") == "pybullet":
            self._physics = (path, seed, scenario)
            self._pull()
            return
        self.paths.append(path)
        rec = Recorder(path, raw.instance, method=self.method, seed=seed, scenario=scenario)
        self.recorder = rec
        self._finalizer = weakref.finalize(self, rec.close)
        self._seen = 0
        self._pull()

    def step(self, action: Any) -> None:
        self.env.step(action)
        self._pull()

    def close(self) -> None:
        self._stop()
        self.env.close()

    def _pull(self) -> None:
        """Pass the simulator's new decisions to the recorder; finish at the episode's end."""
        raw = self.env.unwrapped
        if self._physics is not None:
            if any(raw.truncations.values()) or all(raw.terminations.values()):
                path, seed, scenario = self._physics
                self._physics = None
                record_physics_episode(
                    path, raw.episode, method=self.method, seed=seed, scenario=scenario
                )
                self.paths.append(path)
            return
        rec = self.recorder
        if rec is None or rec.closed:
            return
        sim = raw.simulator
        for i in range(self._seen, sim.t):
            k = int(sim.log_arm[0, i])
            if k >= 0:
                rec.decide(
                    k,
                    int(sim.log_action[0, i]),
                    float(sim.log_time[0, i]),
                    z=float(sim.log_z[0, i]),
                )  # fmt: skip (z: a yield's height)
        self._seen = sim.t
        truncated = any(raw.truncations.values())
        if truncated or all(raw.terminations.values()):
            rec.finish(float(sim.makespan[0]), truncated=truncated)


def play_and_record(
    log: str | os.PathLike | None,
    scenario: Scenario,
    inst: Instance,
    method: str,
    plan: Plan,
    *,
    backend: str = "analytic",
    seed: int = 0,
    time_limit: float | None = None,
    safety_mask: bool = True,
    frames: list | None = None,
    plan_path: str | os.PathLike | None = None,
    report: Callable[[Any, float], None] | None = None,
) -> tuple[Path | None, float]:
    """Play ``plan`` (made by ``method``) on ``backend`` and write the episode to ``log``.

    The playing is :func:`~marl_harvest.backends.play.play_plan`'s (analytic: the plan *is*
    the episode; PyBullet: the method's controller plays the instance); ``report(episode,
    wall_s)`` sees a finished PyBullet episode before its world closes. The Foxglove layout for
    the instance's arm count goes beside the log
    (:func:`~marl_harvest.logging.layout.layout_beside`). Returns the log's path (None without
    a log) and the seconds spent writing it.
    """
    if log is not None:  # both outputs checked before the work
        check_output(log)
        check_output(layout_beside(log))
    check_backend(backend)
    if backend == "analytic" and log is None:
        return None, 0.0  # nothing to play, nothing to write
    meta = {"method": method, "seed": seed, "scenario": scenario.name, "plan_path": plan_path}
    with play_plan(
        scenario, inst, method, plan, backend=backend, seed=seed, time_limit=time_limit,
        safety_mask=safety_mask, frames=frames,
    ) as played:  # fmt: skip
        if report is not None and played.episode is not None:
            report(played.episode, played.wall_s)
        if log is None:
            return None, 0.0
        t0 = time.perf_counter()
        if played.decisions is not None:  # analytic
            out = record_episode(
                log, inst, played.decisions, plan=plan, makespan=plan.makespan, **meta
            )
        else:
            out = record_physics_episode(log, played.episode, **meta)
        write_layout(layout_beside(out), inst.n_arms)
        return out, time.perf_counter() - t0
