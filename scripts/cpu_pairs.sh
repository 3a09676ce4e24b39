#!/usr/bin/env bash
# The runtime's CPU per thread, two trees compared on the same machine: alternating runs of
# `edge-run` (make run's profile) under `edge.cputime` (9 s warm-up, 12 s window), each on its
# own ROS domain with localhost discovery so no other run's traffic reaches it.
#
#   scripts/cpu_pairs.sh BASE_TREE OUT_DIR [RUNS] [DATA]
#
# BASE_TREE is another checkout (e.g. `git worktree add /tmp/base <commit>`); the tree this
# script is in is "head". Both run with this tree's .venv. Writes OUT_DIR/{base,head}-N.json
# (edge.cputime's report) and .log (edge-run's summary) and prints one line per run.
set -euo pipefail

HEAD_TREE=$(cd "$(dirname "$0")/.." && pwd)
BASE_TREE=$(cd "${1:?usage: cpu_pairs.sh BASE_TREE OUT_DIR [RUNS] [DATA]}" && pwd)
OUT=${2:?usage: cpu_pairs.sh BASE_TREE OUT_DIR [RUNS] [DATA]}
RUNS=${3:-3}
DATA=${4:-$HEAD_TREE/../shared/data}
PY=$HEAD_TREE/.venv/bin/python
mkdir -p "$OUT"
for i in $(seq 1 "$RUNS"); do
  for tree in base head; do
    dir=$HEAD_TREE
    [ "$tree" = base ] && dir=$BASE_TREE
    status=0
    (cd "$dir" && ROS_DOMAIN_ID=$((150 + i)) ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
      PYTHONPATH=$dir "$PY" -m edge.cputime --warmup 9 --seconds 12 --json "$OUT/$tree-$i.json" \
      -- edge-run --profile profiles/dev-2core.toml --data "$DATA" --quiet) \
      > "$OUT/$tree-$i.log" 2>&1 || status=$?
    echo "$tree $i exit $status, load average $(cut -d' ' -f1 /proc/loadavg)"
  done
done
