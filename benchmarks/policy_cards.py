"""The README's table of shipped policies, from their model cards (policies/*.json).

python benchmarks/policy_cards.py
"""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    print(
        "| policy | formulation | trained on | updates | wall time | validation greedy "
        "(seed 999999) | test greedy (seed 0) | nearest neighbour (test) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for path in sorted((ROOT / "policies").glob("*.json")):
        c = json.loads(path.read_text())
        t = c["test_set"]
        init = (
            c["training_command"].split("--init ")[1].split()[0]
            if "--init" in c["training_command"]
            else ""
        )
        cmd = c["training_command"]
        shared = " (shared decoders)" if "--share-decoders" in cmd else ""
        if "--decoder gru" in cmd:
            shared = " (the thesis's GRU network, A2C)"
        elif "--baseline critic" in cmd:
            shared += " (PPO + pointer critic)" if "--algo ppo" in cmd else " (critic)"
        if "--arm-context relative" in cmd:
            shared = " (one relative-context decoder, any arm count)"
        cpu = ""
        if "--clock cpu" in cmd:
            cpu = f" ({float(cmd.split('--time-limit-min ')[1].split()[0]):.0f} CPU min)"
        trained = f"`{Path(c['scenario']).stem}`"
        val = f"{c['validation']['best_greedy_makespan']:.3f}"
        if c.get("test_grid"):  # a mix of sizes: validated as the mean ratio to nn on a grid
            arms = cmd.split("--mix-arms ")[1].split()[0] if "--mix-arms" in cmd else "fixed"
            targets = cmd.split("--mix-targets ")[1].split()[0] if "--mix-targets" in cmd else "-"
            trained = f"a mix: {arms} arms, {targets} targets (test: `{Path(c['scenario']).stem}`)"
            val += " (ratio to nn)"
        print(
            f"| [`{c['file']}`](policies/{Path(c['file']).stem}.md) | {c['formulation']}{shared} "
            f"| {trained}{f', from `{Path(init).stem}`' if init else ''} "
            f"| {c['updates']} | {c['wall_time_s'] / 60:.0f} min{cpu} "
            f"| {val} | {t['policy_greedy']['mean']:.3f} "
            f"| {t['nearest_neighbour']['mean']:.3f} |"
        )


if __name__ == "__main__":
    main()
