#!/usr/bin/env bash
# Fine-tune the shipped policies over margins 0 to 0.15 m (issue: physically safe plans), two
# runs at a time (one torch thread each) on this 2-core machine, each from the published file
# of the same name (upgraded to observation layout 2 first: `marl-harvest upgrade-policy`),
# capped by wall time, then published under the same name with its card.
# Usage: benchmarks/finetune_margins.sh A|B|C|D   (A and B in parallel, then C and D)
set -euo pipefail
tune() {  # NAME SCENARIO MINUTES [extra train flags...]
  local name=$1 scen=$2 minutes=$3; shift 3
  mkdir -p logs/train
  cp "policies/$name.pt" "logs/train/$name.init.pt"  # publish rewrites the file it started from
  marl-harvest train --scenario "scenarios/$scen.toml" --updates 100000 \
    --time-limit-min "$minutes" --threads 1 --lr 2e-4 --mix-margins 0-0.15 \
    --init "logs/train/$name.init.pt" --out "logs/train/${name}_margins" "$@" \
    > "logs/train/${name}_margins.log" 2>&1
  marl-harvest publish "logs/train/${name}_margins" --name "$name" \
    --note "fine-tuned over margins 0-0.15 m (--mix-margins) from the previous $name.pt" \
    >> "logs/train/${name}_margins.log" 2>&1
}
case "${1:-A}" in
  A)
    tune cube20_2arm_multi cube20_2arm 15
    tune cube10_2arm_multi cube10_2arm 10
    ;;
  B)
    tune cube20_4arm_multi cube20_4arm 15 --share-decoders
    tune cube10_3arm_multi cube10_3arm 10 --share-decoders
    ;;
  C)
    tune general_multi cube20_2arm 15 --mix-arms 1-4 --mix-targets 10-30 --val-size 50 \
      --share-decoders --arm-context relative --critic pooled
    ;;
  D)
    tune cube20_3arm_multi cube20_3arm 15 --share-decoders
    tune tree_2arm_multi tree_2arm 10
    ;;
esac
