#!/usr/bin/env bash
# Fuzz every reader of outside input with cargo-fuzz (libFuzzer, nightly, AddressSanitizer).
#   tools/fuzz.sh [SECONDS] [TARGET...]   each target SECONDS long (default 600), one after another
# Installs cargo-fuzz from crates.io and the nightly toolchain where missing. Each corpus is
# seeded from the repository's own files (strategies, calibrations, frames, records, scripts,
# settings, and fuzz/seeds/, which `AGDO_BLESS=1 cargo test --release hardening::seeds`
# regenerates from the project's encoders). Crashes land in fuzz/artifacts/<target>/; copy
# each into fuzz/regressions/<target>/ so the normal test suite keeps it. A summary line per
# target (time, executions, crashes) goes to fuzz/logs/summary.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-600}
shift || true

rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
command -v cargo-fuzz >/dev/null 2>&1 || cargo install cargo-fuzz --locked
export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=0}

declare -A seeds=(
  [strategy]="strategies/*.yaml tests/strategies/*.yaml tests/strategies/bad/*.yaml"
  [calibration]="examples/calibration.yaml tests/golden/runs/*/calibration.yaml"
  [intrinsics]="tests/golden/runs/*/frames/*/intrinsics.json"
  [frame_rgb]="tests/golden/runs/*/frames/*/rgb.png"
  [frame_depth]="tests/golden/runs/*/frames/*/depth.png"
  [safetensors]=""
  [assign_problem]="examples/assign-*.json"
  [run_record]="tests/golden/*.jsonl tests/golden/runs/*/record.jsonl"
  [scripted]="tests/scripts/*.yaml core/assets/demo-script.yaml"
  [dataset]=""
  [settings]="robots/zenoh.example.json5"
  [plane]=""
  [remote_wire]=""
  [camera_frame]=""
)
robots_targets=" settings plane remote_wire camera_frame "

targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(strategy calibration intrinsics frame_rgb frame_depth safetensors assign_problem run_record scripted dataset settings plane remote_wire camera_frame)
need_robots=0
for t in "${targets[@]}"; do [[ "$robots_targets" == *" $t "* ]] && need_robots=1; done
# One build of every target (AddressSanitizer, debug assertions), then each binary in turn.
if [ "${FUZZ_NO_BUILD:-0}" != 1 ]; then
  features=()
  [ "$need_robots" = 1 ] && features=(--features robots)
  cargo +nightly fuzz build -a "${features[@]}"
fi
bin_dir=fuzz/target/x86_64-unknown-linux-gnu/release
mkdir -p fuzz/logs
for t in "${targets[@]}"; do
  corpus="fuzz/corpus/$t"
  mkdir -p "$corpus" "fuzz/artifacts/$t"
  for f in ${seeds[$t]:-} fuzz/seeds/"$t"/*; do
    [ -f "$f" ] && cp -n "$f" "$corpus/seed-$(echo "$f" | tr '/' '_')"
  done
  echo "fuzz: $t for $secs s"
  log="fuzz/logs/$t.log"
  started=$(date +%s)
  set +e
  "$bin_dir/$t" -artifact_prefix="fuzz/artifacts/$t/" -max_total_time="$secs" -rss_limit_mb=2048 \
    -malloc_limit_mb=1024 -timeout=10 -print_final_stats=1 "$corpus" >"$log" 2>&1
  rc=$?
  set -e
  took=$(( $(date +%s) - started ))
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  crashes=$(ls "fuzz/artifacts/$t" 2>/dev/null | wc -l)
  line="$t: ${took} s, ${execs:-?} executions, exit $rc, ${crashes} artifact(s) in fuzz/artifacts/$t"
  echo "$line" | tee -a fuzz/logs/summary.txt
done
