#!/usr/bin/env bash
# Retrain the shipped policies (issue: policies that learn from the planner), keeping their
# file names: each run starts from a published file (--init), trains over margins 0 to 0.15 m
# on the CPU clock, and is published under the shipped name with its card.
#
# Usage: ALGO=improve|reinforce benchmarks/retrain_policies.sh LANE [MINUTES]
#   compare-4arm, compare-2arm, compare-general: the equal-CPU comparisons, POMO and improve
#     from the same weights, one lane each (run two lanes at a time on the 2-core machine);
#   cube10_2arm, cube10_3arm, cube20_3arm: the other shipped policies with $ALGO (this
#     session: POMO for the 2-arm one, improve for the 3-arm ones: the comparisons' winners
#     at that arm count);
#   continue-4arm: 10 more minutes of improve from the published cube20_4arm_multi.pt;
#   single: cube20_2arm_single with $ALGO (the formulations compared at equal CPU time);
#   robust-2arm, robust-4arm: POMO under --noise 0.3,0.3 (domain randomisation over the outcome
#     model, docs/rules.md §8) on the 10-target cubes, margin 0, from the shipped 2-arm and
#     4-arm policies; published as cube10_{2,4}arm_robust; robust-2arm-more continues the
#     published 2-arm one.
# A lane only trains; `publish NAME RUN` publishes a run (the comparisons decide which).
set -euo pipefail
ALGO=${ALGO:-improve}
MIN=${2:-10}
IMPROVE=(--algo improve --improve-pomo 1)
train_one() {  # RUN INIT SCENARIO ALGO_FLAGS... -- EXTRA FLAGS...
  local run=$1 init=$2 scen=$3; shift 3
  mkdir -p logs/train
  [ -f "logs/train/$run.init.pt" ] || cp "$init" "logs/train/$run.init.pt"
  marl-harvest train --scenario "scenarios/$scen.toml" --mix-margins 0-0.15 --updates 100000 \
    --time-limit-min "$MIN" --clock cpu --lr 2e-4 --threads 1 \
    --init "logs/train/$run.init.pt" --out "logs/train/$run" "$@" > "logs/train/$run.log" 2>&1
}
train_robust() {  # RUN INIT SCENARIO EXTRA FLAGS...
  local run=$1 init=$2 scen=$3; shift 3
  mkdir -p logs/train
  [ -f "logs/train/$run.init.pt" ] || cp "$init" "logs/train/$run.init.pt"
  marl-harvest train --scenario "scenarios/$scen.toml" --noise 0.3,0.3 --updates 100000 \
    --time-limit-min "$MIN" --clock cpu --lr 2e-4 --threads 1 \
    --init "logs/train/$run.init.pt" --out "logs/train/$run" "$@" > "logs/train/$run.log" 2>&1
}
flags() { if [ "$1" = improve ]; then echo "${IMPROVE[@]}"; fi; }
GENERAL=(--mix-arms 1-6 --mix-targets 10-100 --val-size 50 --val-every 20 --share-decoders
         --arm-context relative --critic pooled)
case "${1:?lane}" in
  compare-4arm-pomo) train_one cube20_4arm_pomo policies/cube20_4arm_multi_stage2.pt cube20_4arm --share-decoders ;;
  compare-4arm-improve) train_one cube20_4arm_improve policies/cube20_4arm_multi_stage2.pt cube20_4arm --share-decoders "${IMPROVE[@]}" ;;
  compare-2arm-pomo) train_one cube20_2arm_pomo policies/cube20_2arm_multi.pt cube20_2arm ;;
  compare-2arm-improve) train_one cube20_2arm_improve policies/cube20_2arm_multi.pt cube20_2arm "${IMPROVE[@]}" ;;
  compare-general-pomo) train_one general_pomo policies/general_multi.pt cube20_2arm "${GENERAL[@]}" ;;
  compare-general-improve) train_one general_improve policies/general_multi.pt cube20_2arm "${GENERAL[@]}" "${IMPROVE[@]}" ;;
  cube10_2arm)
    # shellcheck disable=SC2046
    train_one "cube10_2arm_$ALGO" policies/cube10_2arm_multi.pt cube10_2arm $(flags "$ALGO") ;;
  cube10_3arm)
    # shellcheck disable=SC2046
    train_one "cube10_3arm_$ALGO" policies/cube10_3arm_multi.pt cube10_3arm --share-decoders $(flags "$ALGO") ;;
  cube20_3arm)
    # shellcheck disable=SC2046
    train_one "cube20_3arm_$ALGO" policies/cube20_3arm_multi.pt cube20_3arm --share-decoders $(flags "$ALGO") ;;
  continue-4arm)  # a longer schedule: more of the winner, from its published file
    train_one cube20_4arm_improve2 policies/cube20_4arm_multi.pt cube20_4arm --share-decoders "${IMPROVE[@]}" ;;
  single)
    # shellcheck disable=SC2046
    train_one "cube20_2arm_single_$ALGO" policies/cube20_2arm_single.pt cube20_2arm --formulation single $(flags "$ALGO")
    ;;
  robust-2arm) train_robust cube10_2arm_robust policies/cube10_2arm_multi.pt cube10_2arm ;;
  robust-2arm-more) train_robust cube10_2arm_robust2 policies/cube10_2arm_robust.pt cube10_2arm ;;
  robust-4arm) train_robust cube10_4arm_robust policies/cube20_4arm_multi.pt cube10_4arm --share-decoders ;;
  *) echo "unknown lane $1" >&2; exit 2 ;;
esac
