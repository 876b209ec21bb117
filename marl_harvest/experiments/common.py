"""What every experiment shares: the command-line options, policy look-up, a validating
runner, the length-unit change for cube policies, and JSON / Markdown helpers.

The experiments themselves only call solvers through ``Runner`` so that every plan of a
method that claims validity is checked by the validator, and every number in a report comes
from the same seeded instances and solver seed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import re
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from marl_harvest.errors import HarvestError
from marl_harvest.evaluation import solve_with_progress
from marl_harvest.inputs import MAX_TEXT_BYTES, load_json
from marl_harvest.problem import Instance, Plan, validate
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import Solver, get_solver, is_valid_plan_method

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT_DIR = "docs/experiments"


# ----------------------------------------------------------------------------- options


@dataclass
class Options:
    """What every experiment takes from the command line (resolved defaults)."""

    name: str
    count: int | None = None  # instances per point; None: the experiment's default
    seed: int = 0
    quick: bool = False
    out_dir: Path = Path(DEFAULT_OUT_DIR)
    time_limit: float | None = None  # None: 1 s (0.05 s with --quick)
    policies: list[str] | None = None  # --policy, explicit: missing ones are errors
    policies_dir: Path = REPO / "policies"
    # pareto only (an experiment lists the ones it takes in its OPTIONS)
    budgets: list[str] | None = None  # "greedy" and/or seconds per instance
    scenarios: list[str] | None = None
    exact_limit: float | None = None
    jobs: int | None = None  # processes (one thread each) the scenarios are shared among
    ray: str | None = None  # --ray: None not at all, "local", "auto" or HOST:PORT
    resume: Path | None = None  # --resume DIR: the finished tasks of a --ray run

    def n(self, default: int, quick: int) -> int:
        if self.count is not None:
            if self.count < 1:
                raise HarvestError(f"--count must be >= 1, got {self.count}")
            return self.count
        return quick if self.quick else default

    def limit(self) -> float:
        if self.time_limit is not None:
            if not self.time_limit > 0:
                raise HarvestError(f"--time-limit must be > 0, got {self.time_limit}")
            return self.time_limit
        return 0.05 if self.quick else 1.0


@dataclass
class Output:
    """What ``run_experiment`` wrote: the JSON object, the Markdown and the figures' paths."""

    data: dict[str, Any]
    markdown: str
    figures: list[Path] = field(default_factory=list)
    ok: bool = True  # False if a method that should make valid plans made an invalid one


# ----------------------------------------------------------------------------- policies


def _show(path: Path) -> str:
    """A path as the user would type it: relative to the working directory when inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


@dataclass
class PolicyRef:
    label: str  # file stem, e.g. cube10_2arm_multi
    path: str
    formulation: str
    n_arms: int  # arms it was trained with
    shared: bool  # one decoder for every arm (serves any arm count up to max_arms)
    max_arms: int
    trained_targets: int | None  # from the model card's scenario, when there is one
    trained_scenario: str | None
    decoder: str = "pointer"  # gru: the thesis's own network (policies/thesis.py)
    relative: bool = False  # arm_context "relative": no arm-id table, any arm count
    mix: str | None = None  # trained on a mix of sizes, e.g. "n=10-50, m=1-4" (its card)

    def serves(self, m: int) -> bool:
        """Whether the network can act with ``m`` arms (per-arm decoders need exactly theirs,
        an arm-id table its size; a relative context serves any count)."""
        if self.relative:
            return True
        return m <= self.max_arms if self.shared else m == self.n_arms

    def info(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def repository_file(name: object) -> Path | None:
    """A card's ``scenario`` (a path in the repository, e.g. ``scenarios/tree_2arm.toml``) as
    a path if it names a file inside the repository, else None (the default cube's words, or
    a path that would send the look-up out of the repository)."""
    if not isinstance(name, str) or not name or Path(name).is_absolute():
        return None
    path = REPO / name
    return path if path.resolve().is_relative_to(REPO.resolve()) and path.is_file() else None


def _policy_ref(path: Path) -> PolicyRef:
    from marl_harvest.policies import load_policy

    cfg = load_policy(str(path)).cfg
    card = path.with_suffix(".json")
    scenario, targets, mix = None, None, None
    if card.exists():
        card_data = load_json(card, "a model card", limit=MAX_TEXT_BYTES)
        if not isinstance(card_data, dict):
            raise HarvestError(f"{card}: not a model card (expected a JSON object)")
        scenario = card_data.get("scenario")
        cmd = str(card_data.get("training_command", ""))
        sizes = dict(re.findall(r"--mix-(arms|targets) (\S+)", cmd))
        if sizes:
            mix = f"n={sizes.get('targets', 'fixed')}, m={sizes.get('arms', 'fixed')}"
        sc_path = repository_file(scenario)
        if sc_path is not None:
            targets = load_scenario(sc_path).targets
    shared = cfg.share_decoders or cfg.formulation == "single"
    return PolicyRef(
        path.stem,
        _show(path),
        cfg.formulation,
        cfg.n_arms,
        shared,
        cfg.max_arms,
        targets,
        scenario,
        cfg.decoder,
        cfg.arm_context == "relative",
        mix,
    )


def resolve_policies(opts: Options, defaults: Sequence[str], skipped: list[str]) -> list[PolicyRef]:
    """The policies to run: ``--policy`` paths (missing: HarvestError, exit 2) or the
    experiment's default names in ``policies_dir`` (missing: skipped with a note)."""
    if opts.policies:
        out = []
        for p in opts.policies:
            path = Path(p)
            if not path.exists():
                raise HarvestError(f"{p}: policy file not found (named with --policy)")
            out.append(_policy_ref(path))
        return out
    out = []
    for name in defaults:
        path = opts.policies_dir / f"{name}.pt"
        if path.exists():
            out.append(_policy_ref(path))
        else:
            skipped.append(f"{_show(path)}: not present (yet), skipped")
    return out


# ----------------------------------------------------------------------------- running


@dataclass
class Run:
    """One method on one set of instances."""

    makespans: np.ndarray
    time_s: float  # mean seconds per instance
    invalid: int  # plans the validator rejects (counted only for methods that claim validity)
    plans: list[Plan]
    stats: dict[str, int] = field(default_factory=dict)  # e.g. ortools: routes repaired

    @property
    def mean(self) -> float:
        return float(self.makespans.mean())

    @property
    def std(self) -> float:
        return float(self.makespans.std())


class Runner:
    """Solvers built once per name and reused; every run validated."""

    def __init__(self, time_limit: float, seed: int, ray: str | None = None) -> None:
        self.time_limit = time_limit
        self.seed = seed
        self.ray = ray  # --ray: runs of a method named by a string go to Ray, in chunks
        self._solvers: dict[str, Solver] = {}

    def solver(self, method: str) -> Solver:
        if method not in self._solvers:
            self._solvers[method] = get_solver(method, self.time_limit)
        return self._solvers[method]

    def run(self, method: str | Solver, instances: Sequence[Instance]) -> Run:
        solver = self.solver(method) if isinstance(method, str) else method
        stats = None
        if self.ray is not None and isinstance(method, str):  # the same chunks and seeds
            from marl_harvest.evaluation import solve_on_ray

            got, remote = solve_on_ray(instances, [method], self.seed, self.time_limit,
                                       self.ray, None, keep=True)  # fmt: skip
            plans, stats = got[method], remote[method]
        else:
            plans = solve_with_progress(solver, instances, self.seed)
        bad = 0
        if is_valid_plan_method(solver):
            bad = sum(1 for i, p in zip(instances, plans, strict=True) if validate(i, p))
        return Run(
            makespans=np.array([p.makespan for p in plans], dtype=np.float64),
            time_s=float(np.mean([p.solve_time_s for p in plans])),
            invalid=bad,
            plans=plans,
            stats=dict(stats if stats is not None else getattr(solver, "stats_total", None) or {}),
        )


def progress_bar(total: int, desc: str) -> tqdm:
    """A progress bar on stderr, shown only where stderr is a terminal."""
    return tqdm(
        total=total, desc=desc, unit="run", file=sys.stderr, disable=not sys.stderr.isatty()
    )


def _policy_method(ref: PolicyRef, suffix: str = "") -> str:
    return f"policy:{ref.path}{suffix}"


class ScaledPolicySolver:
    """A policy run on the same instance in another length unit, so it sees targets in
    about the unit cube it was trained on.

    Every point (homes and targets) maps to ``(p - centre) / scale + 0.5`` and the velocity
    and margin are divided by ``scale``: every action's duration, every zone comparison and
    hence every plan and makespan are unchanged, so the plan found on the scaled instance is
    a plan of the original one (the validator checks it on the original).
    """

    batched = True
    valid_plans = True

    def __init__(self, inner: Solver, centre: np.ndarray, scale: float) -> None:
        self.inner = inner
        self.centre = np.asarray(centre, dtype=np.float64)
        self.scale = float(scale)
        self.name = f"{inner.name} (scaled x1/{self.scale:.3g})"

    def scaled(self, inst: Instance) -> Instance:
        def f(p: np.ndarray) -> np.ndarray:
            return (p - self.centre) / self.scale + 0.5

        return Instance(
            f(inst.homes),
            f(inst.targets),
            inst.velocity / self.scale,
            inst.grasp_time,
            inst.margin / self.scale,
        )

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        return self.inner.solve([self.scaled(i) for i in instances], seed=seed)


# ----------------------------------------------------------------------------- output


def _clean(x: Any) -> Any:
    """JSON-safe: numpy to Python, NaN/inf to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(float(x)) else None
    return x


def _machine() -> dict[str, Any]:
    import torch

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average_at_start": list(load) if load else None,
    }


def format_time(t: float) -> str:
    """Seconds as a table cell: ``12.3 ms`` below a second, ``1.23 s`` from there."""
    return f"{t * 1e3:.3g} ms" if t < 1 else f"{t:.3g} s"


def _pct(x: float | None, signed: bool = True) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{100 * x:+.1f} %" if signed else f"{100 * x:.1f} %"


def _command(opts: Options) -> str:
    parts = ["marl-harvest", "experiment", opts.name, "--seed", str(opts.seed)]
    if opts.count is not None:
        parts += ["--count", str(opts.count)]
    if opts.quick:
        parts.append("--quick")
    if opts.time_limit is not None:
        parts += ["--time-limit", f"{opts.time_limit:g}"]
    for p in opts.policies or []:
        parts += ["--policy", p]
    if opts.policies_dir != REPO / "policies":
        parts += ["--policies-dir", _show(opts.policies_dir)]
    if opts.budgets is not None:
        parts += ["--budgets", ",".join(opts.budgets)]
    if opts.scenarios is not None:
        parts += ["--scenarios", ",".join(opts.scenarios)]
    if opts.exact_limit is not None:
        parts += ["--exact-limit", f"{opts.exact_limit:g}"]
    if opts.jobs is not None:
        parts += ["--jobs", str(opts.jobs)]
    if opts.ray is not None:
        parts += ["--ray"] + ([opts.ray] if opts.ray != "local" else [])
    if opts.resume is not None:
        parts += ["--resume", str(opts.resume)]
    if opts.out_dir != Path(DEFAULT_OUT_DIR):
        parts += ["--out-dir", str(opts.out_dir)]
    return " ".join(parts)


def _load(machine: dict[str, Any]) -> str:
    load = machine.get("load_average_at_start")
    return f"{load[0]:.1f}" if load else "unknown"


def _repaired(run: Run) -> dict[str, int]:
    """OR-Tools' count of instances whose routes needed a repair to respect collisions."""
    return {"repaired": run.stats["repaired"]} if "repaired" in run.stats else {}


def _trained_tag(refs: Sequence[PolicyRef], label: str) -> str:
    for r in refs:
        if r.label == label and r.mix:
            return f" (trained on a mix: {r.mix})"
        if r.label == label:
            n = f"n={r.trained_targets}, " if r.trained_targets else ""
            return f" (trained {n}m={r.n_arms})"
    return ""


def bullets(template: str) -> list[str]:
    """The items of a Markdown bullet list, each on one line: the notes are written as a
    wrapped Markdown list in each report, and stored in the JSON one string per note."""
    items: list[str] = []
    for line in textwrap.dedent(template).strip().splitlines():
        if line.startswith("- "):
            items.append(line[2:].strip())
        elif line.strip():
            items[-1] += " " + line.strip()
    return items


def notes_section(notes: Sequence[str], skipped: Sequence[str]) -> str:
    """The Markdown after a report's tables: its notes, then the policies it skipped."""
    lines = [""]
    if notes:
        lines += ["Notes:", ""] + [f"- {n}" for n in notes]
    if skipped:
        lines += ["", "Skipped:", ""] + [f"- {s}" for s in skipped]
    return "\n" + "\n".join(lines)
