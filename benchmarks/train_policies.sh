#!/usr/bin/env bash
# Train and publish the shipped policies that issue 8 asks for, two runs at a time (one torch
# thread each) on this 2-core machine. Each run is capped by wall time; a run that is cut off
# can be continued with `marl-harvest train --resume logs/train/NAME/last.pt`.
# Usage: benchmarks/train_policies.sh [A|B|C|D|E|F]   (A and B in parallel; C, the tree fine-tunes, once
# the cube20_2arm policies exist). C overwrites the from-scratch tree policies of A and B when run.
set -euo pipefail
train() {  # NAME SCENARIO MINUTES [extra train flags...]
  local name=$1 scen=$2 minutes=$3; shift 3
  mkdir -p logs/train
  marl-harvest train --scenario "scenarios/$scen.toml" --updates 100000 \
    --time-limit-min "$minutes" --threads 1 --out "logs/train/$name" "$@" \
    > "logs/train/$name.log" 2>&1
  marl-harvest publish "logs/train/$name" --name "$name" >> "logs/train/$name.log" 2>&1
}
case "${1:-A}" in
  A)
    train tree_2arm_multi tree_2arm 35
    train cube20_2arm_single cube20_2arm 30 --formulation single
    train cube20_1arm_multi cube20_1arm 20
    train cube10_3arm_multi cube10_3arm 15 --share-decoders
    ;;
  B)
    train tree_2arm_single tree_2arm 35 --formulation single
    train cube20_1arm_single cube20_1arm 15 --formulation single
    train cube10_1arm_single cube10_1arm 10 --formulation single
    train cube20_4arm_multi cube20_4arm 25 --share-decoders
    ;;
  D)  # cube20_3arm, fine-tuned from the 4-arm shared-decoder policy (2026-12-16; 2 threads)
    marl-harvest train --scenario scenarios/cube20_3arm.toml --share-decoders \
      --init policies/cube20_4arm_multi.pt --updates 100000 --time-limit-min 24 --threads 2 \
      --out logs/train/cube20_3arm_multi > logs/train/cube20_3arm_multi.log 2>&1
    marl-harvest publish logs/train/cube20_3arm_multi --name cube20_3arm_multi \
      >> logs/train/cube20_3arm_multi.log 2>&1
    ;;
  E)  # one policy for any rail (issue 14): a relative-context decoder on a mix of 1-4 arms and
      # 10-50 targets, warm-started from the 4-arm policy; stage 1 at lr 1e-3 (stopped at its
      # plateau, update 181, then finished with --resume --updates 181), stage 2 from stage 1's
      # best. The single policy beside stage 1, for the comparison at equal CPU time
      # (2026-12-21, one thread each; the single run was stopped after 20 CPU minutes).
    mix=(--share-decoders --arm-context relative --critic pooled --mix-arms 1-4
         --mix-targets 10-50 --val-size 50)
    train general_multi_stage1 cube20_2arm 45 "${mix[@]}" --init policies/cube20_4arm_multi.pt &
    mkdir -p logs/train
    marl-harvest train --scenario scenarios/cube20_2arm.toml --formulation single \
      --arm-context relative --critic pooled --mix-arms 1-4 --mix-targets 10-50 --val-size 50 \
      --init policies/cube20_2arm_single.pt --updates 100000 --time-limit-min 40 --clock cpu \
      --threads 1 --out logs/train/general_single > logs/train/general_single.log 2>&1 &
    wait
    # stage 2: a curriculum step to 10-30 targets (updates twice as cheap), two threads
    marl-harvest train --scenario scenarios/cube20_2arm.toml --share-decoders \
      --arm-context relative --critic pooled --mix-arms 1-4 --mix-targets 10-30 --val-size 50 \
      --init policies/general_multi_stage1.pt --lr 5e-4 --schedule linear --lr-final 5e-5 \
      --updates 100000 --time-limit-min 40 --threads 2 --out logs/train/general_multi \
      > logs/train/general_multi.log 2>&1
    marl-harvest publish logs/train/general_multi --name general_multi
    ;;
  F)  # more training for the 4-arm policy (issue 13, item 4): a fine-tune of cube20_4arm_multi
      # at a decaying learning rate, two threads (2026-12-21; after the pareto runs, which use
      # cube20_4arm_multi itself)
    marl-harvest train --scenario scenarios/cube20_4arm.toml --share-decoders --critic pooled \
      --init policies/cube20_4arm_multi.pt --lr 5e-4 --schedule linear --lr-final 5e-5 \
      --updates 100000 --time-limit-min 30 --threads 2 --out logs/train/cube20_4arm_multi_stage2 \
      > logs/train/cube20_4arm_multi_stage2.log 2>&1
    marl-harvest publish logs/train/cube20_4arm_multi_stage2 --name cube20_4arm_multi_stage2 \
      >> logs/train/cube20_4arm_multi_stage2.log 2>&1
    ;;
  C)  # the tree, starting from the cube20 policies (the cube-trained ones already beat the
      # from-scratch tree runs on trees: 35 minutes is only ~150 updates at 30 apples)
    for f in multi single; do  # keep the from-scratch runs as tree_2arm_${f}_scratch
      if [ -d "logs/train/tree_2arm_$f" ] && [ ! -d "logs/train/tree_2arm_${f}_scratch" ]; then
        mv "logs/train/tree_2arm_$f" "logs/train/tree_2arm_${f}_scratch"
        marl-harvest publish "logs/train/tree_2arm_${f}_scratch" --name "tree_2arm_${f}_scratch"
      fi
    done
    train tree_2arm_multi tree_2arm 20 --init policies/cube20_2arm_multi.pt &
    train tree_2arm_single tree_2arm 20 --formulation single --init policies/cube20_2arm_single.pt &
    wait
    ;;
esac
