"""``train``, ``plot-training``, ``publish``: a training run, its curves, its policy file."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from marl_harvest.argtypes import instance_count
from marl_harvest.problem import HarvestError


def cmd_train(args: argparse.Namespace) -> int:
    from marl_harvest import train

    summary = train.train(train.config_from_args(args))
    print(f"{summary['updates']} updates in {summary['wall_s']:.0f} s, best validation makespan "
          f"{summary['best_val_makespan']:.4f}; files in {args.out}/")  # fmt: skip
    return train.exit_code(summary)  # 128 + the signal when a SIGTERM/SIGINT stopped it


def cmd_plot_training(args: argparse.Namespace) -> int:
    from marl_harvest.plots import plot_training

    refs = {}
    for item in args.reference or []:
        name, _, value = item.partition("=")
        try:
            refs[name] = float(value)
        except ValueError:
            raise HarvestError(f"--reference {item!r}: expected NAME=NUMBER") from None
    for run in args.runs:
        if not (Path(run) / "metrics.csv").exists():
            raise HarvestError(f"{run}: no metrics.csv (not a training run folder)")
    labels = args.labels.split(",") if args.labels else None
    if labels and len(labels) != len(args.runs):
        raise HarvestError(f"--labels: {len(labels)} labels for {len(args.runs)} runs")
    from marl_harvest.atomic import OutputGate

    gate = OutputGate([Path(r) / f for r in args.runs for f in ("metrics.csv", "summary.json")])
    gate.check(args.out, "--out")  # before any drawing
    try:
        with gate:
            out = plot_training(args.runs, args.out, labels, refs, args.x, args.ratio)
    except ValueError as e:
        raise HarvestError(str(e)) from None
    print(f"wrote {out}")
    return 0


def cmd_publish(args: argparse.Namespace) -> int:
    from marl_harvest.commands.publish import publish

    dest = publish(args.run, args.name, args.out_dir, args.count, args.note or "")
    print(f"wrote {dest} and its model card {dest.with_suffix('.md')}")
    return 0


def cmd_upgrade_policy(args: argparse.Namespace) -> int:
    """A layout-1 policy file (from before the margin feature) rewritten as layout 2, in place
    or to ``--out``; its model card (``.json``/``.md`` beside it) says so."""
    import json

    import torch

    from marl_harvest.atomic import OutputGate, atomic_text, atomic_torch_save
    from marl_harvest.policies.model import load_policy, upgrade_policy
    from marl_harvest.sim.features import OBSERVATION_LAYOUT_VERSION

    src = Path(args.policy)
    out = Path(args.out) if args.out else src
    gate = OutputGate(*([] if out == src else [src]))
    gate.check(out, "--out" if args.out else "the policy file")
    load_policy(src, upgrade=True)  # checked by content first: a one-line error, nothing written
    blob = torch.load(src, map_location="cpu", weights_only=True)
    if blob.get("observation_layout", 1) == OBSERVATION_LAYOUT_VERSION:
        print(f"{src}: already observation layout {OBSERVATION_LAYOUT_VERSION}; nothing to do")
        return 0
    note = (
        f"upgraded from observation layout 1 to {OBSERVATION_LAYOUT_VERSION} by "
        f"`marl-harvest upgrade-policy`: the margin's input weights are zero, so it decides as "
        "it did; it has not been trained to use the margin"
    )
    card_json, card_md = out.with_suffix(".json"), out.with_suffix(".md")
    src_json, src_md = src.with_suffix(".json"), src.with_suffix(".md")
    with gate:
        atomic_torch_save(out, upgrade_policy(blob, src))
        if src_json.is_file():
            card = json.loads(src_json.read_text())
            card["upgraded"] = note
            gate.check(card_json, "the model card")
            atomic_text(card_json, json.dumps(card, indent=1) + "\n")
        if src_md.is_file():
            gate.check(card_md, "the model card")
            atomic_text(card_md, src_md.read_text().rstrip("\n") + f"\n- **Upgraded**: {note}.\n")
    load_policy(out)  # the result loads as a current policy
    print(f"wrote {out} (observation layout {OBSERVATION_LAYOUT_VERSION})")
    return 0


def add_commands(sub: Any) -> None:
    t = sub.add_parser("train", help="train a policy (see marl_harvest/train.py)")
    from marl_harvest.train import add_arguments

    add_arguments(t)
    t.set_defaults(func=cmd_train)
    pt = sub.add_parser("plot-training", help="PNG of training curves from run folders")
    pt.add_argument("runs", nargs="+", help="training run folders (with metrics.csv)")
    pt.add_argument("--out", default="docs/training.png")
    pt.add_argument("--labels", help="comma-separated, one per run")
    pt.add_argument("--reference", action="append", help="NAME=MAKESPAN line, repeatable")
    pt.add_argument("--x", choices=("wall", "cpu", "updates"), default="wall",
                    help="x axis: wall time, CPU time (--clock cpu runs), updates")  # fmt: skip
    pt.add_argument("--ratio", action="store_true",
                    help="runs on a mix of sizes (--mix-arms/--mix-targets): their validation "
                    "is a ratio to nearest neighbour; no training curves")  # fmt: skip
    pt.set_defaults(func=cmd_plot_training)
    pb = sub.add_parser("publish", help="copy a run's best policy to policies/ with a model card")
    pb.add_argument("run", help="training run folder")
    pb.add_argument("--name", required=True, help="file name in policies/ (without .pt)")
    pb.add_argument("--out-dir", default="policies")
    pb.add_argument("--count", type=instance_count, default=100, help="test instances (seed 0)")
    pb.add_argument("--note", help="a line for the card: what the config does not say (e.g. a "
                    "resumed interruption, where the run started from)")  # fmt: skip
    pb.set_defaults(func=cmd_publish)
    up = sub.add_parser(
        "upgrade-policy",
        help="rewrite a policy file from before the margin feature (observation layout 1) as "
        "the current layout; it decides the same (its margin weights are zero)",
    )
    up.add_argument("policy", help="a policy file (.pt)")
    up.add_argument("--out", help="write here instead of in place")
    up.set_defaults(func=cmd_upgrade_policy)
