"""Publish a training run's best policy to ``policies/`` with its model card.

The card says how the file was made and how good it is: the exact training command (from
the run's saved config), scenario, seed, updates, wall time on the training machine, the
validation result, the git commit, and a fresh greedy evaluation on the scenario's
100-instance test set (seed 0) next to nearest neighbour on the same instances.
"""

from __future__ import annotations

import json
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

from marl_harvest.atomic import OutputGate, plain_name
from marl_harvest.errors import HarvestError
from marl_harvest.inputs import MAX_TEXT_BYTES, load_json
from marl_harvest.problem import validate
from marl_harvest.scenario import Scenario, load_scenario


def training_command(config: dict) -> str:
    """The ``marl-harvest train`` command line that reproduces a run's config."""
    from marl_harvest.policies.model import Architecture
    from marl_harvest.train import TrainConfig

    default = TrainConfig()
    parts = ["marl-harvest train"]
    arch = {f.name for f in fields(Architecture)}  # the run's flags first, then the network's
    for f in sorted(fields(TrainConfig), key=lambda f: f.name in arch):
        v = config.get(f.name, getattr(default, f.name))
        if v == getattr(default, f.name) or f.name == "resume":
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            parts.append(flag if v else "--no-" + f.name.replace("_", "-"))
        else:
            parts.append(f"{flag} {v}")
    return " ".join(parts)


def publish(
    run: str | Path, name: str, out_dir: str | Path = "policies", count: int = 100, note: str = ""
) -> Path:
    """Copy ``run/best.pt`` to ``out_dir/name.pt`` and write ``name.json`` and ``name.md``;
    ``note``: one line of the card for what the run's config does not say."""
    if "\n" in note or len(note) > 2000:
        raise HarvestError("--note: one line of at most 2000 characters")
    plain_name(name, "--name")  # a file name in out_dir, never a path out of it
    from marl_harvest.policies.model import load_policy

    run, out_dir = Path(run), Path(out_dir)
    summary = read_summary(run)
    cfg = summary["config"]
    load_policy(run / "best.pt")  # a one-line error for a bad file, before anything is written
    scenario = load_scenario(cfg["scenario"]) if cfg.get("scenario") else Scenario()
    # The outputs, before anything is written: a plain name, in out_dir, none of them a file
    # of the run (publish RUN --out-dir RUN --name summary would replace its summary.json),
    # the scenario or a link.
    gate = OutputGate(cfg.get("scenario")).add_folder_inputs(run)
    gate.folder(out_dir, "--out-dir")
    dest = out_dir / f"{name}.pt"
    for out in (dest, dest.with_suffix(".json"), dest.with_suffix(".md")):
        gate.check(out, "--name")
    best = (run / "best.pt").read_bytes()
    gate.write(dest, lambda f: f.write(best), binary=True)
    results = policy_test_results(dest, scenario.generate(count, 0))
    grid = policy_test_grid(cfg, scenario, dest, count)
    card = model_card(dest, summary, results, grid, count, note)
    gate.text(dest.with_suffix(".json"), json.dumps(card, indent=1) + "\n")
    gate.text(dest.with_suffix(".md"), card_markdown(name, dest, card, summary, count, note))
    return dest


def read_summary(run: Path) -> dict:
    """The run's ``summary.json``, checked to hold what a card needs."""
    for f in ("best.pt", "summary.json"):
        if not (run / f).exists():
            raise HarvestError(f"{run}: no {f} (not a finished training run)")
    path = run / "summary.json"
    try:
        summary = load_json(path, "a training summary", limit=MAX_TEXT_BYTES)
    except HarvestError as e:
        why = str(e).removeprefix(f"{path}: ")
        raise HarvestError(f"{run}/summary.json: not readable JSON ({why})") from None
    need = ("config", "updates", "episodes", "wall_s", "best_val_makespan", "git_commit")
    missing = [k for k in need if not isinstance(summary, dict) or k not in summary]
    if not missing:
        config = summary["config"] if isinstance(summary["config"], dict) else {}
        missing = [f"config.{k}" for k in ("formulation", "seed", "val_size") if k not in config]
    if missing:
        raise HarvestError(f"{run}/summary.json: not a training summary (no {missing[0]!r})")
    for key in ("updates", "episodes", "wall_s", "best_val_makespan"):
        value = summary[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
            raise HarvestError(
                f"{run}/summary.json: key {key!r}: expected a number, got {value!r:.60}"
            )
    return summary


def policy_test_results(dest: Path, test: list) -> dict:
    """The published policy, greedy, and nearest neighbour on the test set."""
    from marl_harvest.solvers import get_solver

    results = {}
    for method in (f"policy:{dest}", "nearest_neighbour"):
        plans = get_solver(method).solve(test)
        ms = np.array([p.makespan for p in plans])
        ok = all(validate(i, p) == [] for i, p in zip(test, plans, strict=True))
        key = "policy_greedy" if method.startswith("policy:") else method
        t = float(np.mean([p.solve_time_s for p in plans]))
        results[key] = {"mean": float(ms.mean()), "std": float(ms.std()), "all_valid": ok,
                        "time_per_instance_s": t}  # fmt: skip
    return results


def policy_test_grid(cfg: dict, scenario: Scenario, dest: Path, count: int) -> list[dict]:
    """A run on a mix of sizes: its test set on each scenario of its validation grid too."""
    from marl_harvest.solvers import get_solver

    grid: list[dict] = []
    if cfg.get("mix_arms") or cfg.get("mix_targets"):
        from marl_harvest.train import TrainConfig, validation_grid

        known = {k: v for k, v in cfg.items() if k in TrainConfig.__dataclass_fields__}
        for sc in validation_grid(TrainConfig(**known), scenario):
            insts = sc.generate(count, 0)
            pol_ms, nn_ms = ([p.makespan for p in get_solver(m).solve(insts)]
                             for m in (f"policy:{dest}", "nearest_neighbour"))  # fmt: skip
            grid.append({"arms": sc.arms, "targets": sc.targets,
                         "policy_greedy": float(np.mean(pol_ms)),
                         "nearest_neighbour": float(np.mean(nn_ms))})  # fmt: skip
    return grid


def model_card(
    dest: Path, summary: dict, results: dict, grid: list[dict], count: int, note: str
) -> dict:
    """The card's JSON: the run, its training command, validation and test results."""
    cfg = summary["config"]
    return {
        "file": dest.name,
        "formulation": cfg["formulation"],
        "scenario": cfg.get("scenario") or "the default cube, 10 targets, 2 arms",
        "training_command": training_command(cfg),
        "seed": cfg["seed"],
        "updates": summary["updates"],
        "episodes": summary["episodes"],
        "wall_time_s": summary["wall_s"],
        "validation": {
            "instances": cfg["val_size"],
            "seed": cfg["val_seed"],
            "best_greedy_makespan": summary["best_val_makespan"],
        },  # fmt: skip
        "test_set": {"instances": count, "seed": 0, **results},
        "test_grid": grid,
        "git_commit": summary["git_commit"],
        "note": note,
        "published": time.strftime("%Y-%m-%d"),
        "machine": "this project's 2-core CPU machine, "
        + (
            f"{cfg['threads']} torch thread(s)" if cfg.get("threads") else "torch's default threads"
        ),
    }


def card_markdown(name: str, dest: Path, card: dict, summary: dict, count: int, note: str) -> str:
    """The card as Markdown, beside the policy."""
    cfg, grid = summary["config"], card["test_grid"]
    pol, nn = card["test_set"]["policy_greedy"], card["test_set"]["nearest_neighbour"]
    note_line = f"- **Note**: {note}\n" if note else ""
    validation_line = (
        f"- **Validation** ({cfg['val_size']} instances, seed {cfg['val_seed']}): best greedy "
        f"mean\n  makespan {summary['best_val_makespan']:.4f}"
    )
    if grid:
        validation_line = (
            f"- **Trained on a mix**: arm counts {cfg.get('mix_arms') or 'fixed'}, target counts "
            f"{cfg.get('mix_targets') or 'fixed'} (drawn per update)\n"
            f"- **Validation** ({cfg['val_size']} instances per scenario of the grid below, seed "
            f"{cfg['val_seed']}): best mean ratio of greedy to nearest neighbour "
            f"{summary['best_val_makespan']:.4f}"
        )
        rows = "\n".join(
            f"| {g['arms']} | {g['targets']} | {g['policy_greedy']:.4f} | "
            f"{g['nearest_neighbour']:.4f} | "
            f"{g['policy_greedy'] / g['nearest_neighbour'] - 1:+.2%} |"
            for g in grid
        )
        note_line += (
            f"\nTest sets of the grid ({count} instances each, seed 0, greedy):\n\n"
            "| arms | targets | policy | nearest neighbour | policy vs nn |\n"
            "|---|---|---|---|---|\n"
            f"{rows}\n\n"
        )
    return f"""# {name}

- **Formulation**: {card["formulation"]}; scenario `{card["scenario"]}`
- **Trained by**: `{card["training_command"]}`
- **Seed** {card["seed"]}, **updates** {card["updates"]} ({card["episodes"]:,} episodes),
  **wall time** {card["wall_time_s"] / 60:.1f} min on {card["machine"]}
{validation_line}
- **Test set** ({count} instances, seed 0): greedy {pol["mean"]:.4f} ± {pol["std"]:.4f}
  (all valid: {pol["all_valid"]}); nearest neighbour {nn["mean"]:.4f} ± {nn["std"]:.4f}
- **Git commit** of the training code: `{card["git_commit"]}`
{note_line}- Load with `marl_harvest.policies.load_policy("{dest}")` (plain
  `torch.load(weights_only=True)` works too); plan with `marl-harvest solve --method policy:{dest}`.
"""
