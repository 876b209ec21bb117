"""Planning methods behind one interface: ``get_solver(name).solve(instances, seed)``.

Every method returns plans made through the one simulator, except the two whose
``valid_plans`` is False: ``ortools_relaxed`` and ``relaxed_bound`` ignore the collision
rule and serve as references. ``<method>+ls`` passes a method's plans through the local
search (:mod:`marl_harvest.solvers.local_search`). ``policy:PATH+search`` is the anytime
planner of :mod:`marl_harvest.solvers.policy_search`, bounded by time or by evaluations.

Time limits (seconds per instance; budgets are described in :mod:`marl_harvest.solvers.base`)
apply to ``ortools``, ``ortools_relaxed``, ``exact``, ``+ls`` and ``+search``, and cover
everything each does for an instance. ``<method>+ls`` counts the method's plan inside its
limit: a timed method gets :data:`BASE_SHARE` of it as its own limit, the local search the
rest. The other methods (``random``, ``divide``, ``nearest_neighbour``, ``relaxed_bound``,
``policy:PATH`` greedy, ``+sK``, ``+aug``) do a fixed amount of work and take no limit.
"""

from __future__ import annotations

from collections.abc import Callable

from marl_harvest.errors import HarvestError
from marl_harvest.solvers.base import Solver, check_time_limit
from marl_harvest.solvers.divide import DivideSolver
from marl_harvest.solvers.local_search import ImprovedSolver
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver
from marl_harvest.solvers.random_choice import RandomSolver


def _lazy(module: str, cls: str, timed: bool) -> Callable[[float | None], Solver]:
    def make(time_limit: float | None) -> Solver:
        import importlib

        klass = getattr(importlib.import_module(f"marl_harvest.solvers.{module}"), cls)
        return klass(time_limit=time_limit) if timed and time_limit is not None else klass()

    return make


#: Share of a ``+ls`` time limit that a timed method (ortools, exact) gets for its own plan.
BASE_SHARE = 0.5

#: name -> factory(time_limit); time_limit applies to the methods that search.
SOLVERS: dict[str, Callable[[float | None], Solver]] = {
    "random": lambda _: RandomSolver(),
    "divide": lambda _: DivideSolver(),
    "nearest_neighbour": lambda _: NearestNeighbourSolver(),
    "ortools": _lazy("ortools_solver", "OrtoolsSolver", timed=True),
    "ortools_relaxed": _lazy("ortools_solver", "OrtoolsRelaxedSolver", timed=True),
    "exact": _lazy("exact", "ExactSolver", timed=True),  # out of time: best plan, not proven
    "relaxed_bound": _lazy("relaxed_bound", "RelaxedBoundSolver", timed=False),
}


def get_solver(
    name: str,
    time_limit: float | None = None,
    samples: int = 0,
    augment: bool = False,
    budget_evals: int | None = None,
) -> Solver:
    """A solver by name; ``time_limit`` (seconds per instance) applies to ortools, exact,
    ``+ls`` and ``+search``; ``policy:PATH`` loads a trained policy (``samples``,
    ``augment``: best-of decoding). ``budget_evals`` (simulator evaluations per instance)
    bounds ``+search`` instead of the time, for reproducible runs; others ignore it."""
    base = name.removesuffix("+ls")
    if base.startswith("policy:"):  # policy:PATH[+sK][+aug][+ls] or policy:PATH+search
        from marl_harvest.solvers.policy_solver import PolicySolver

        path, *opts = _policy_spec(base)
        if "search" in opts:
            if opts != ["search"] or base != name:
                raise HarvestError(
                    f"method {name!r}: +search does not combine with other options "
                    "(it samples, augments and runs the local search itself)"
                )
            from marl_harvest.solvers.policy_search import PolicySearchSolver

            limit = 1.0 if time_limit is None else time_limit
            return PolicySearchSolver(path, time_limit=limit, budget_evals=budget_evals)
        for o in opts:
            if o == "aug":
                augment = True
            elif o[:1] == "s" and o[1:].isdigit():
                samples = int(o[1:])
            else:
                raise HarvestError(
                    f"method {name!r}: unknown option +{o} (use +sK, +aug, +ls, or +search alone)"
                )
        solver = PolicySolver(path, samples=samples, augment=augment)
        if base != name:
            return ImprovedSolver(solver, time_limit=1.0 if time_limit is None else time_limit)
        return solver
    if base not in SOLVERS:
        known = sorted(SOLVERS) + [f"{k}+ls" for k in sorted(SOLVERS)]
        known += ["policy:PATH", "policy:PATH+search"]
        raise HarvestError(f"unknown method {name!r}; available: {', '.join(known)}")
    if base == name:
        return SOLVERS[base](time_limit)
    limit = 1.0 if time_limit is None else time_limit
    check_time_limit(name, limit, allow_zero=True)
    # +ls: the limit covers the method's plan; a timed one plans within its share of it
    try:
        planner = SOLVERS[base](BASE_SHARE * limit)
    except HarvestError as e:
        raise HarvestError(f"{name}: {base} gets {BASE_SHARE:.0%} of the time limit; {e}") from None
    return ImprovedSolver(planner, time_limit=limit)


def _policy_spec(base: str) -> list[str]:
    """``policy:PATH+opt+opt`` (without ``+ls``) as ``[PATH, opt, opt]``."""
    return base.removeprefix("policy:").split("+")


def method_file(name: str) -> str | None:
    """The policy file a method reads (``policy:PATH...``), or None: an input of the command."""
    base = name.removesuffix("+ls")
    return _policy_spec(base)[0] if base.startswith("policy:") else None


def is_valid_plan_method(solver: Solver) -> bool:
    """False for the references that ignore the collision rule."""
    return bool(getattr(solver, "valid_plans", True))


__all__ = ["SOLVERS", "Solver", "get_solver", "is_valid_plan_method", "method_file"]
