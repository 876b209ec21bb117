#!/usr/bin/env bash
# The thesis's Tables 5 and 6 for the classical methods: 100 instances, seed 0, v = 1, g = 1,
# n = 10 and 20, m = 1 and 2. About 15 minutes on a 2-core machine (OR-Tools and the local
# search get 1 s per instance). Tables go to stdout; JSON/CSV to logs/evaluate/.
set -euo pipefail
methods=random,divide,nearest_neighbour,nearest_neighbour+ls,ortools,ortools_relaxed
for s in cube10_1arm cube10_2arm cube20_1arm cube20_2arm; do
  extra=""
  case $s in cube10_*) extra=",exact,relaxed_bound" ;; esac
  marl-harvest evaluate --scenario scenarios/$s.toml --count 100 --seed 0 --methods "$methods$extra"
  echo
done
