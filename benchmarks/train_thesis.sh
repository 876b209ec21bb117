#!/usr/bin/env bash
# Issue 19: the thesis's own network (Nazari et al.'s pointer network with a GRU decoder,
# marl_harvest/policies/thesis.py) trained with the thesis's settings (Table 4), then the same
# network under the project's training, one run after the other (one torch thread).
#
# Thesis settings -> TrainConfig: A2C + GAE (gamma 0.99, lambda 0.97), Adam 1e-3, no advantage
# normalisation (thesis 8.1: GAE without AN was best); "sample size 1024" = a fixed pool of 1024
# training instances gone through in shuffled epochs (thesis 7.2); "batch size 64" = 64 episodes
# per update (one instance each, no POMO copies, no augmentation), one gradient step per update.
# Validation: 100 fresh held-out draws of the scenario (val seed 999999), not the pool.
#
# Usage: benchmarks/train_thesis.sh   (env: RUNS=run folder root, default /work/runs;
#        PUBLISH_DIR=where the policies and cards go, default policies; MH=the CLI command)
set -euo pipefail
RUNS=${RUNS:-/work/runs}
PUBLISH_DIR=${PUBLISH_DIR:-policies}
MH=${MH:-marl-harvest}
mkdir -p "$RUNS/pools"
ARCH=(--formulation single --encoder nazari --decoder gru --embed-dim 128 --hidden-dim 128)
THESIS=(--algo a2c --baseline critic --sample-size 64 --batch-size 64 --pomo 1 --no-augment
        --no-norm-adv --value-clip 0 --lr 1e-3 --gamma 0.99 --gae-lambda 0.97 --pool-epochs
        --no-val-on-pool)

run() {  # NAME SCENARIO MINUTES [extra train flags...]
  local name=$1 scen=$2 minutes=$3; shift 3
  echo "== $(date -Is) $name"
  $MH train --scenario "scenarios/$scen.toml" "${ARCH[@]}" --updates 1000000 \
    --time-limit-min "$minutes" --threads 1 --out "$RUNS/$name" "$@" > "$RUNS/$name.log" 2>&1
  $MH publish "$RUNS/$name" --name "$name" --out-dir "$PUBLISH_DIR" >> "$RUNS/$name.log" 2>&1
  tail -n 3 "$RUNS/$name.log"
}

for scen in cube10_2arm cube20_2arm; do  # the thesis's pool: 1024 instances, seed 19
  pool="$RUNS/pools/${scen}_1024.json"
  [ -f "$pool" ] || $MH generate --scenario "scenarios/$scen.toml" --count 1024 --seed 19 \
    --out "$pool"
  run "${scen}_thesis" "$scen" 30 "${THESIS[@]}" --instances "$pool"
done
# The same network under the project's training: REINFORCE, POMO shared baseline (8 rollouts
# of each fresh instance on its symmetric images), 1024 episodes per update.
run cube10_2arm_thesis_pomo cube10_2arm 15 --algo reinforce --baseline shared
echo "== $(date -Is) done"
