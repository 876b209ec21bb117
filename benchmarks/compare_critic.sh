#!/usr/bin/env bash
# Issue 18: the centralised pointer-network critic against POMO's shared baseline, at equal time
# (MINUTES each, one torch thread). The limit is on each process's CPU time (--clock cpu): on a
# shared 2-core machine wall time would favour whichever run had the machine to itself. PAR runs
# at a time (default 4).
#   POMO      REINFORCE + shared baseline (the default)
#   A2C       A2C + GAE + pointer critic (value normalisation, clipped value loss, linear lr)
#   PPO       PPO (4 epochs of minibatches, KL stop) + the same critic
#   combo     REINFORCE with both baselines (shared + critic GAE advantages)
# Then the curves (plot-training) and a table of the best validation makespans.
set -euo pipefail
MINUTES=${MINUTES:-15}
PAR=${PAR:-4}
OUT=${OUT:-logs/critic}
SCENARIOS=${SCENARIOS:-"cube10_2arm cube20_2arm"}
VARIANTS=${VARIANTS:-"pomo a2c ppo combo"}
declare -A ARGS=(
  [pomo]=""
  [a2c]="--algo a2c --baseline critic --schedule linear --batch-size 1024"
  [ppo]="--algo ppo --baseline critic --ppo-steps 4 --schedule linear"
  [combo]="--baseline shared+critic"
)
mkdir -p "$OUT"
# TABLE_ONLY=1: only the figures and the table, from runs already in $OUT/<scenario>_<variant>.
[ "${TABLE_ONLY:-0}" = 1 ] || for s in $SCENARIOS; do
  for v in $VARIANTS; do
    # shellcheck disable=SC2086
    marl-harvest train --scenario "scenarios/$s.toml" --updates 100000 --time-limit-min "$MINUTES" \
      --clock cpu --threads 1 --out "$OUT/${s}_$v" ${ARGS[$v]} > "$OUT/${s}_$v.log" 2>&1 &
    while [ "$(jobs -rp | wc -l)" -ge "$PAR" ]; do sleep 5; done
  done
done
wait
for s in $SCENARIOS; do
  runs=(); labels=()
  for v in $VARIANTS; do  # the runs there are (this session ran pomo and ppo on cube20)
    if [ -f "$OUT/${s}_$v/summary.json" ]; then runs+=("$OUT/${s}_$v"); labels+=("$v"); fi
  done
  marl-harvest plot-training "${runs[@]}" --labels "$(IFS=,; echo "${labels[*]}")" \
    --x cpu --out "docs/critic_${s}.png"
done
python - "$OUT" $SCENARIOS <<'PY'
import csv, json, sys
from pathlib import Path
out = Path(sys.argv[1])
print("| scenario | variant | updates | CPU min | best validation | vs POMO | critic EV (last) |")
print("|---|---|---|---|---|---|---|")
for s in sys.argv[2:]:
    pomo = json.loads((out / f"{s}_pomo" / "summary.json").read_text())["best_val_makespan"]
    for run in sorted(out.glob(f"{s}_*/summary.json")):
        summ = json.loads(run.read_text())
        rows = list(csv.DictReader(open(run.parent / "metrics.csv")))
        ev = [r.get("critic_ev", "") for r in rows if r.get("critic_ev", "")]
        best = summ["best_val_makespan"]
        print(f"| {s} | {run.parent.name[len(s) + 1:]} | {summ['updates']} | "
              f"{float(rows[-1]['cpu_s']) / 60:.1f} | {best:.4f} | {100 * (best / pomo - 1):+.2f} % | "
              f"{ev[-1] if ev else '-'} |")
PY
