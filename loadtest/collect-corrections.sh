#!/usr/bin/env bash
# Collects correction recordings through the real server, as in
# loadtest/RESULTS.md ("Learning from corrections"): the shipped RT-H checkpoint
# corrected in language by the scripted operator (OUT/rth.rthc), and the shipped
# flat checkpoint teleoperated by it with the same rule (OUT/flat.rthc), EPISODES
# episodes of each task from seed SEED (keep it apart from the evaluation seeds
# 0..49), both at once. Each episode's outcome is recorded beside its corrections.
#
#   loadtest/collect-corrections.sh [EPISODES_PER_TASK] [SEED] [OUT_DIR]
#
# ENV=metaworld collects on Meta-World MT10 with the rth-metaworld-mt10 pair in
# .venv-metaworld (default ENV=tabletop); RTH_CHECKPOINT and FLAT_CHECKPOINT pick
# other checkpoint directories, RTH_MODE the querying mode the language
# corrections are collected in (default async; sync for a checkpoint trained with
# --motion-target current), COLLECT which of the two to collect (default
# "rth flat"), and RTH_MODELS_BIN the rth-models that summarizes the recordings
# (default target/release/rth-models).
# Then: rth-models corrections OUT/rth.rthc, and rth-models train --corrections
# (README, "Learning from corrections"). Servers listen on 127.0.0.1 only.
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES="${1:-30}"
SEED="${2:-1000}"
OUT="${3:-loadtest/out/corrections}"
ENV="${ENV:-tabletop}"
RTH_MODE="${RTH_MODE:-async}"
COLLECT="${COLLECT:-rth flat}"
case "$RTH_MODE" in async | sync) ;; *) echo "RTH_MODE is async or sync, not $RTH_MODE" >&2; exit 2 ;; esac
[ -n "${COLLECT// /}" ] || { echo "COLLECT is empty; name rth and/or flat" >&2; exit 2; }
for name in $COLLECT; do
  case "$name" in rth | flat) ;; *) echo "COLLECT names rth and/or flat, not $name" >&2; exit 2 ;; esac
done
case "$ENV" in
  tabletop) VENV=.venv; MAX_STEPS=80; CHECKPOINT=models/checkpoints/rth-tabletop ;;
  metaworld) VENV=.venv-metaworld; MAX_STEPS=500; CHECKPOINT=models/checkpoints/rth-metaworld-mt10 ;;
  *) echo "ENV is tabletop or metaworld, not $ENV" >&2; exit 2 ;;
esac
source loadtest/servers.sh
mapfile -t TASKS < <("$VENV/bin/python" -c "from rth_client.environments import ENVIRONMENTS; print('\n'.join(ENVIRONMENTS['$ENV'].tasks))")

collecting() { [[ " $COLLECT " == *" $1 "* ]]; }
collecting rth && start rth 50371 8371 --checkpoint "${RTH_CHECKPOINT:-$CHECKPOINT}"
collecting flat && start flat 50372 8372 --checkpoint "${FLAT_CHECKPOINT:-$CHECKPOINT-flat}"

collect() { # name server mode operator
  local name=$1 server=$2 mode=$3 operator=$4
  for task in "${TASKS[@]}"; do
    "$VENV/bin/rth-run" --server "$server" --session-id "collect-$name" --task "$task" --mode "$mode" \
      --operator "$operator" --episodes "$EPISODES" --seed "$SEED" --hz 0 --max-steps "$MAX_STEPS" \
      --json "$OUT/$name-${task// /_}.json" | tail -n 1
  done
}
collectors=()
collecting rth && { collect rth 127.0.0.1:50371 "$RTH_MODE" scripted > "$OUT/rth.out" & collectors+=($!); }
collecting flat && { collect flat 127.0.0.1:50372 flat teleop > "$OUT/flat.out" & collectors+=($!); }
wait "${collectors[@]}"
for name in $COLLECT; do
  cat "$OUT/$name.out"
done
for name in $COLLECT; do
  echo "== $OUT/$name.rthc"
  "${RTH_MODELS_BIN:-target/release/rth-models}" corrections "$OUT/$name.rthc"
done
