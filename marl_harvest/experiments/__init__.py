"""The thesis's section-7 experiments (and one beyond it), one command each.

``marl-harvest experiment NAME [--count N] [--seed K] [--quick] [--out-dir D] [--policy P]``

* ``arm_improvement`` (thesis Fig 14-16): improvement of two arms over one on a velocity x
  grasp-time grid, for the multi-agent policy and nearest neighbour.
* ``generalisation`` (Fig 18-19): 2-arm policies trained on 10 or 20 targets, evaluated on
  n = 5..30, relative to nearest neighbour and OR-Tools.
* ``inference_time`` (Fig 20): seconds per instance against n, one CPU thread.
* ``tree`` (7.4.2): the apple-tree distribution, baselines against cube- and tree-trained
  policies (the cube ones as they are and with the exact change of length unit).
* ``arms`` (beyond the thesis): 1-6 arms on 20 targets, and the general policy's goals.
* ``pareto`` (beyond the thesis): the quality-time front, every method at the budgets it
  supports (greedy, 10 ms ... 10 s per instance) on eight scenarios, gap to the best known
  (``--budgets``, ``--scenarios``, ``--exact-limit``, ``--jobs``; ``--instances`` is ``--count``).
* ``uncertainty`` (beyond the thesis): failed grasps and noisy durations (docs/rules.md §8);
  closed-loop policies against plans executed open loop, replanning and the hindsight optimum.

``--ray [ADDRESS]`` (all but ``inference_time``) sends the work to Ray as tasks, with the seeds
and chunks of a local run (:mod:`marl_harvest.cluster`); ``--resume DIR`` (pareto,
uncertainty) keeps the finished tasks.

Each writes ``NAME.png`` (and sometimes a second figure), ``NAME.json`` and ``NAME.md`` into
``--out-dir`` (default ``docs/experiments``), atomically, and prints the Markdown. Instances
and solvers are seeded (``--seed``, default 0, the thesis's test-set seed); the seeds, the
definitions and the skipped policies are recorded in the JSON. Policies the experiment uses by
default that are not (yet) in ``policies/`` are skipped with a note, so the command works as
policies land; a policy named with ``--policy`` that is missing is an error (exit 2).

One module per experiment, each in three steps so that the numbers, their presentation and
the plotting can be read (and changed) apart: ``compute`` runs the solvers, ``report`` turns
its data into Markdown and JSON, ``figures`` draws the PNGs. ``common`` and ``plotting`` hold
what they share; this module only registers them and writes the files.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import ModuleType
from typing import Any

from marl_harvest.argtypes import seed, time_limit
from marl_harvest.atomic import OutputGate
from marl_harvest.errors import HarvestError
from marl_harvest.experiments import (
    arm_improvement,
    arms,
    generalisation,
    inference_time,
    pareto,
    tree,
    uncertainty,
)
from marl_harvest.experiments.common import (
    DEFAULT_OUT_DIR,
    REPO,
    Options,
    Output,
    PolicyRef,
    Run,
    Runner,
    ScaledPolicySolver,
    _clean,
    _command,
    _load,
    _machine,
    resolve_policies,
)

__all__ = [
    "EXPERIMENTS",
    "Options",
    "Output",
    "PolicyRef",
    "Run",
    "Runner",
    "ScaledPolicySolver",
    "add_experiment_command",
    "cmd_experiment",
    "resolve_policies",
    "run_experiment",
]

#: Each module has ``compute(opts) -> data``, ``report(data, opts) -> (markdown, json)`` and
#: ``figures(data, path_prefix) -> [png paths]``; ``data.ok`` is False if a method that
#: claims valid plans made an invalid one.
EXPERIMENTS: dict[str, ModuleType] = {
    "arm_improvement": arm_improvement,
    "generalisation": generalisation,
    "inference_time": inference_time,
    "tree": tree,
    "arms": arms,
    "pareto": pareto,
    "uncertainty": uncertainty,
}
#: The options only some experiments take (Options field -> its flag), and which take them.
ONLY_SOME = {
    "budgets": "--budgets",
    "scenarios": "--scenarios",
    "exact_limit": "--exact-limit",
    "jobs": "--jobs",
    "ray": "--ray",
    "resume": "--resume",
}
TAKES = {"pareto": {"budgets", "scenarios", "exact_limit", "jobs", "ray", "resume"},
         "uncertainty": {"ray", "resume"}, "arms": {"ray"}, "arm_improvement": {"ray"},
         "generalisation": {"ray"}, "tree": {"ray"}}  # fmt: skip


def experiment_outputs(opts: Options, experiment: ModuleType) -> OutputGate:
    """The experiment's files in ``opts.out_dir`` (NAME.json, NAME.md and its figures),
    checked against everything it may read: the policies named or looked up (and their
    cards) and the repository's scenarios."""
    gate = OutputGate(opts.policies, [Path(p).with_suffix(".json") for p in opts.policies or []])
    for pattern in ("*.pt", "*.json"):
        gate.add_folder_inputs(opts.policies_dir, pattern)
    gate.add_folder_inputs(REPO / "scenarios", "*.toml")
    out_dir = gate.folder(opts.out_dir, "--out-dir")
    names = [f"{opts.name}{s}.png" for s in getattr(experiment, "FIGURES", ("",))]
    for name in (f"{opts.name}.json", f"{opts.name}.md", *names):
        gate.check(out_dir / name, "--out-dir")
    return gate


def run_experiment(opts: Options) -> Output:
    """Run one experiment and write NAME.json, NAME.md and its PNG(s) into ``opts.out_dir``."""
    if opts.name not in EXPERIMENTS:
        raise HarvestError(f"unknown experiment {opts.name!r}; available: {', '.join(EXPERIMENTS)}")
    experiment = EXPERIMENTS[opts.name]
    for key, flag in ONLY_SOME.items():
        if getattr(opts, key) is not None and key not in TAKES.get(opts.name, set()):
            users = ", ".join(k for k, v in TAKES.items() if key in v)
            raise HarvestError(f"{flag} applies to the {users} experiment only, not {opts.name}")
    gate = experiment_outputs(opts, experiment)  # before the hours of work, not after
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a shared machine; and inference times are per thread
    try:
        t0 = time.perf_counter()
        machine = _machine()
        data = experiment.compute(opts)
        body, obj = experiment.report(data, opts)
        wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
        if opts.ray is not None:  # a Ray the runs left up (Runner keeps it between runs)
            import importlib.util

            if importlib.util.find_spec("ray") is not None:
                import ray

                from marl_harvest.cluster import disconnect

                disconnect(ray)
    out_dir = Path(opts.out_dir)
    with gate:  # every figure is held to the inputs when written, too
        figures = experiment.figures(data, out_dir / opts.name)
    pngs = [p.name for p in figures]
    obj = {
        "experiment": opts.name,
        "command": _command(opts),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "seeds": {
            "instances": opts.seed,
            "solvers": opts.seed,
            "note": "instance i of a test set is drawn from SeedSequence(seed).spawn()[i]; "
            "every solver gets the same seed (sampling, local search, OR-Tools ReSeed)",
        },
        "quick": opts.quick,
        "wall_s": wall,
        "machine": machine,
        "figures": pngs,
        **obj,
    }
    header = (
        f"`{_command(opts)}` (seed {opts.seed} for instances and solvers; {wall:.0f} s on "
        f"{machine['cpu_count']} shared CPUs, load {_load(machine)})\n\n"
    )
    markdown = header + body + "\n\n" + "".join(f"![{p}]({p})\n" for p in pngs)
    gate.text(out_dir / f"{opts.name}.json", json.dumps(_clean(obj), indent=1) + "\n")
    gate.text(out_dir / f"{opts.name}.md", markdown)
    return Output(obj, markdown, figures, ok=bool(data.ok))


def _resume(text: str | None) -> Path | None:
    if text is not None and not text.strip():
        raise HarvestError("--resume: an empty path; name the folder of the finished tasks")
    return Path(text) if text is not None else None


def cmd_experiment(args: argparse.Namespace) -> int:
    opts = Options(
        name=args.name,
        count=args.count,
        seed=args.seed,
        quick=args.quick,
        out_dir=Path(args.out_dir),
        time_limit=args.time_limit,
        policies=args.policy,
        policies_dir=Path(args.policies_dir) if args.policies_dir else REPO / "policies",
        budgets=args.budgets.split(",") if args.budgets is not None else None,
        scenarios=args.scenarios.split(",") if args.scenarios is not None else None,
        exact_limit=args.exact_limit,
        jobs=args.jobs,
        ray=args.ray,
        resume=_resume(args.resume),
    )
    out = run_experiment(opts)
    print(out.markdown)
    files = [f"{opts.name}.json", f"{opts.name}.md", *out.data["figures"]]
    print(f"wrote {', '.join(str(Path(opts.out_dir) / f) for f in files)}")
    return 0 if out.ok else 1


def add_experiment_command(subparsers: Any) -> None:
    """Register ``marl-harvest experiment NAME`` (thesis section 7's figures)."""
    x = subparsers.add_parser(
        "experiment", help="reproduce a thesis experiment: figure, JSON, Markdown"
    )
    x.add_argument("name", choices=list(EXPERIMENTS), help="which experiment")
    x.add_argument(
        "--count",
        "--instances",
        dest="count",
        type=int,
        help="instances per point (default: 100; inference_time 20)",
    )
    x.add_argument("--seed", type=seed, default=0, help="seed of instances and solvers (0)")
    x.add_argument("--quick", action="store_true", help="a tiny grid and count (for tests)")
    x.add_argument("--out-dir", default=DEFAULT_OUT_DIR, help=f"default {DEFAULT_OUT_DIR}")
    x.add_argument(
        "--time-limit",
        type=time_limit,
        help="seconds per instance for ortools and +ls (default 1; 0.05 with --quick)",
    )
    x.add_argument(
        "--policy",
        action="append",
        help="policy file to use instead of the "
        "defaults (repeatable; arm_improvement: the 1-arm then the 2-arm one); "
        "a missing file is an error",
    )
    x.add_argument(
        "--policies-dir",
        help="where the default policies are looked up (default: the repository's policies/)",
    )
    x.add_argument(
        "--budgets",
        help="pareto: budgets per instance, comma-separated: greedy and/or seconds "
        f"(default {','.join(pareto.BUDGETS)})",
    )
    x.add_argument(
        "--scenarios",
        help="pareto: the scenarios to run, comma-separated (default all: "
        f"{','.join(s[0] for s in pareto.SCENARIOS)})",
    )
    x.add_argument(
        "--exact-limit",
        type=float,
        help=f"pareto: seconds per instance for exact (default {pareto.EXACT_LIMIT:g})",
    )
    x.add_argument(
        "--jobs",
        type=int,
        help="pareto: run the scenarios in this many processes, one thread each (default 1; "
        "a scenario's methods always share one process, so their ratios hold)",
    )
    x.add_argument(
        "--ray",
        nargs="?",
        const="local",
        metavar="ADDRESS",
        help="all but inference_time: run the work on Ray (pip install 'marl-harvest[ray]'): "
        "alone, a local Ray on this machine's CPUs; 'auto', the cluster `ray start` made; or "
        "HOST:PORT (--resume: pareto and uncertainty)",
    )
    x.add_argument(
        "--resume",
        metavar="DIR",
        help="--ray: keep each finished task's result in DIR, and skip those already there",
    )
    x.set_defaults(func=cmd_experiment)
