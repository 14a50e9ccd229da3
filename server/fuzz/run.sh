#!/usr/bin/env bash
# Builds the fuzz targets (cargo-fuzz, nightly Rust, AddressSanitizer, debug
# assertions) and runs each for a bounded time, growing corpus/<target>.
# Prints one row per target. A crash stops that target and leaves its input in
# artifacts/<target>/; rerun it with `cargo +nightly fuzz run <target> <file>`.
#
#   server/fuzz/run.sh [SECONDS_PER_TARGET] [TARGET ...]   (default: 60 s, every target)
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
shift || true
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
  targets=(frame_decode http_step_json grpc_step_request motion_parse openpi_observation)
fi
rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
command -v cargo-fuzz >/dev/null 2>&1 || cargo install cargo-fuzz --locked
cargo +nightly fuzz build

rows=()
status=0
for target in "${targets[@]}"; do
  echo "== $target: $seconds s"
  log="fuzz/target/$target.log"
  if cargo +nightly fuzz run "$target" -- -max_total_time="$seconds" -rss_limit_mb=4096 \
      -print_final_stats=1 >"$log" 2>&1; then
    result=ok
  else
    result="CRASH: see $log and fuzz/artifacts/$target/"
    status=1
  fi
  runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo "?")
  cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*' || echo "?")
  corpus=$(find "fuzz/corpus/$target" -type f | wc -l)
  rows+=("| $target | $seconds | $runs | $cov | $corpus | $result |")
done
echo
echo "| target | seconds | inputs run | coverage (edges) | corpus files | result |"
echo "|---|---:|---:|---:|---:|---|"
printf '%s\n' "${rows[@]}"
exit $status
