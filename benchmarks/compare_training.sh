#!/usr/bin/env bash
# Training variants at equal wall time on cube10_2arm (issue 4's measured choices):
# encoder (attention vs nazari) and learning rule (REINFORCE + shared baseline vs A2C/PPO +
# critic). Each run gets MINUTES of wall time, two at a time on this 2-core machine.
set -euo pipefail
MINUTES=${MINUTES:-8}
run() { marl-harvest train --scenario scenarios/cube10_2arm.toml --time-limit-min "$MINUTES" \
          --updates 100000 --threads 1 --out "logs/compare/$1" "${@:2}" > "logs/compare/$1.log" 2>&1; }
mkdir -p logs/compare
run attention_reinforce & run nazari_reinforce --encoder nazari & wait
run attention_ppo_critic --algo ppo --baseline critic & run attention_a2c_critic --algo a2c --baseline critic & wait
marl-harvest plot-training logs/compare/attention_reinforce logs/compare/nazari_reinforce \
  logs/compare/attention_ppo_critic logs/compare/attention_a2c_critic \
  --labels "attention + REINFORCE/shared,nazari + REINFORCE/shared,attention + PPO/critic,attention + A2C/critic" \
  --reference nearest_neighbour=8.149 --out docs/training_variants.png
for r in attention_reinforce nazari_reinforce attention_ppo_critic attention_a2c_critic; do
  python - "$r" <<'PY'
import json, sys
s = json.load(open(f"logs/compare/{sys.argv[1]}/summary.json"))
print(f"{sys.argv[1]:<24} updates {s['updates']:>5}  wall {s['wall_s']:>7.0f} s  best val {s['best_val_makespan']:.4f}")
PY
done
