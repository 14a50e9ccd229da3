#!/usr/bin/env bash
# Closed-loop evaluation of the shipped checkpoints through the real server, as
# in loadtest/RESULTS.md, on the evaluation seeds: RT-H async, RT-H sync and the
# flat baseline, each overlapped (the next frame sent while the action executes,
# with the state that action commands, as rth-run and a pipelined robot do: the
# headline figures) and in lockstep,
# and RT-H with the scripted operator's language corrections (lockstep).
#
#   loadtest/closed-loop-eval.sh [EPISODES_PER_TASK] [OUT_DIR]
#
# RTH_CHECKPOINT and FLAT_CHECKPOINT pick other checkpoint directories (default:
# the shipped pair). OVERLAP_FLAGS go to the overlapped runs' rth-eval
# (--no-forecast-state sends each frame's own state, as before 2026-12-24).
#
# Needs target/release/rth-server (cargo build --release --workspace --bins) and
# .venv with client/python installed (./test.sh makes it). Servers listen on
# 127.0.0.1 only and are stopped when the script ends.
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES="${1:-50}"
OUT="${2:-loadtest/out/closed-loop}"
source loadtest/servers.sh

start rth 50361 8361 --checkpoint "${RTH_CHECKPOINT:-models/checkpoints/rth-tabletop}"
start flat 50362 8362 --checkpoint "${FLAT_CHECKPOINT:-models/checkpoints/rth-tabletop-flat}"

evaluate rth-async-overlap 127.0.0.1:50361 async --overlap ${OVERLAP_FLAGS:-}
evaluate flat-overlap 127.0.0.1:50362 flat --overlap ${OVERLAP_FLAGS:-}
evaluate rth-sync-overlap 127.0.0.1:50361 sync --overlap ${OVERLAP_FLAGS:-}
evaluate rth-async 127.0.0.1:50361 async
evaluate flat 127.0.0.1:50362 flat
evaluate rth-sync 127.0.0.1:50361 sync
evaluate rth-async-corrected 127.0.0.1:50361 async --operator scripted
echo "reports in $OUT"
