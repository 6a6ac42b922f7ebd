#!/usr/bin/env bash
# The learned plugins trained on the simulated cell and compared, as `make world-models` runs it:
# 1. a world data set (`agdo synth --world`), unless one is already there;
# 2. OS-AGDO, its three ablations (without DefoSEM, without the Meta-Net, without OEKFM) and
#    OOAL, from random weights with the scratch recipe, each into $OUT/<name>/best.safetensors
#    (a run stopped half-way resumes from its last checkpoint; a finished one is kept);
# 3. `agdo grid` of the heuristic and every model on the test split: $OUT/compare/metrics.md,
#    grid.jpg, grid.html;
# 4. with BENCH_SEEDS > 0, `agdo bench task` of each plugin on the test seeds: $OUT/bench/<name>.
# Settings (environment): AGDO, DATA, OUT, TRAIN_SEEDS, TEST_SEEDS, ITERS, EVAL_EVERY, SIZE,
# JOBS (trainings at once, each then on CPU_THREADS threads), BENCH_SEEDS, TEST_FIRST_SEED.
set -euo pipefail

AGDO=${AGDO:-target/release/agdo}
DATA=${DATA:-data/world}
OUT=${OUT:-runs/world-models}
TRAIN_SEEDS=${TRAIN_SEEDS:-3}
TEST_SEEDS=${TEST_SEEDS:-2}
TEST_FIRST_SEED=${TEST_FIRST_SEED:-1001}
ITERS=${ITERS:-3000}
EVAL_EVERY=${EVAL_EVERY:-1000}
SIZE=${SIZE:-tiny}
JOBS=${JOBS:-1}
BENCH_SEEDS=${BENCH_SEEDS:-0}

# name plugin parts-left-out
MODELS=(
  "os-agdo os-agdo -"
  "os-agdo-no-defosem os-agdo defosem"
  "os-agdo-no-meta-net os-agdo meta-net"
  "os-agdo-no-oekfm os-agdo oekfm"
  "ooal ooal -"
)

if [[ ! -f $DATA/synth-world.json ]]; then
  "$AGDO" synth --world --out "$DATA" --train-seeds "$TRAIN_SEEDS" --test-seeds "$TEST_SEEDS" \
    --test-first-seed "$TEST_FIRST_SEED" --jobs 2
fi

train_one() {
  local name=$1 plugin=$2 without=$3 dir=$OUT/$1
  local how=(--init "random:$SIZE" --recipe scratch --seed 0)
  [[ $without != - ]] && how+=(--without "$without")
  if [[ -f $dir/last.safetensors ]]; then
    if grep -aq "\"train.iter\":\"$ITERS\"" "$dir/last.safetensors"; then
      echo "$name: already trained ($dir)"
      return 0
    fi
    how=(--resume "$dir/last.safetensors")
  fi
  mkdir -p "$dir"
  echo "$name: training into $dir"
  "$AGDO" train --plugin "$plugin" "${how[@]}" --data "$DATA" --out "$dir" --iters "$ITERS" \
    --eval-every "$EVAL_EVERY" > "$dir/train.out" 2>&1 || { cat "$dir/train.out"; return 1; }
  tail -n 6 "$dir/train.out"
}
export -f train_one
export AGDO DATA OUT ITERS EVAL_EVERY SIZE

if (( JOBS > 1 )); then
  # Small models use two cores poorly; two trainings on one thread each finish sooner.
  export OMP_NUM_THREADS=${CPU_THREADS:-1} MKL_NUM_THREADS=${CPU_THREADS:-1}
fi
printf '%s\n' "${MODELS[@]}" | xargs -P "$JOBS" -L 1 bash -c 'train_one "$@"' _

grid=(--plugin heuristic=heuristic:)
for m in "${MODELS[@]}"; do
  read -r name _plugin _ <<< "$m"
  grid+=(--plugin "$name=$_plugin:$OUT/$name/best.safetensors")
done
"$AGDO" grid "${grid[@]}" --data "$DATA" --out "$OUT/compare" --precision fp32

if (( BENCH_SEEDS > 0 )); then
  "$AGDO" bench task --plugin heuristic --categories all --seeds "$BENCH_SEEDS" \
    --first-seed "$TEST_FIRST_SEED" --jobs 2 --out "$OUT/bench/heuristic"
  for m in "${MODELS[@]}"; do
    read -r name plugin _ <<< "$m"
    "$AGDO" bench task --plugin "$plugin" --weights "$OUT/$name/best.safetensors" --categories all \
      --seeds "$BENCH_SEEDS" --first-seed "$TEST_FIRST_SEED" --jobs 2 --out "$OUT/bench/$name"
  done
fi
