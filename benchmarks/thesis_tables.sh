#!/usr/bin/env bash
# The thesis's Tables 5 and 6: 100 instances, seed 0, v = 1, g = 1, n = 10 and 20, m = 1 and 2;
# the classical methods and both learned formulations (greedy, and best of 64 samples on each
# of the 8 symmetric images). OR-Tools and the local search get 1 s per instance: about 5
# minutes per scenario on this 2-core machine, two scenarios at a time. Tables go to
# logs/evaluate/<scenario>.md (and stdout); JSON/CSV beside them.
set -euo pipefail
classic=random,divide,nearest_neighbour,nearest_neighbour+ls,ortools,ortools_relaxed
table() {
  local s=$1 extra="" p
  case $s in cube10_*) extra=",exact,relaxed_bound" ;; esac
  for f in multi single; do
    p=policies/${s}_$f.pt
    [ -f "$p" ] && extra="$extra,policy:$p,policy:$p+s64+aug"
  done
  mkdir -p logs/evaluate
  marl-harvest evaluate --scenario "scenarios/$s.toml" --count 100 --seed 0 \
    --methods "$classic$extra" > "logs/evaluate/$s.md" 2> "logs/evaluate/$s.err"
}
table cube10_1arm & table cube10_2arm & wait
table cube20_1arm & table cube20_2arm & wait
for s in cube10_1arm cube10_2arm cube20_1arm cube20_2arm; do echo "## $s"; cat "logs/evaluate/$s.md"; done
