#!/usr/bin/env bash
# Soak runs of agdo (not in CI): resources must stay flat, with no leak.
#   tools/soak.sh organize [RUNS]      RUNS consecutive `agdo organize` runs in the simulated
#                                      cell (default 200); per run: peak RSS, open file
#                                      descriptors and zenoh TCP links of the organize process
#   tools/soak.sh serve [MINUTES]      `agdo serve` for MINUTES (default 30) under a steady
#                                      request load; every SOAK_SAMPLE_S seconds: RSS, open
#                                      file descriptors and zenoh TCP links of the server
#   tools/soak.sh all                  both
# Environment:
#   SOAK_OUT=runs/soak                 where the frame, the runs and the CSV tables go
#   SOAK_CATEGORY=towel                category organized
#   SOAK_WORLD=1                       1: each run in the closed-loop simulated cell
#                                      (`--world --randomise --seed RUN`; the world process's
#                                      peak RSS is recorded too); 0: on one still synthetic frame
#   SOAK_ORGANIZE_ARGS="..."           extra arguments for every `agdo organize`
#   SOAK_REQUEST_PERIOD_S=2            seconds between grounding requests in the serve soak
#   SOAK_SAMPLE_S=30                   seconds between samples of the server
#   AGDO=target/release/agdo           the binary
# Each part writes a CSV and prints its first and last rows; a last row above the baseline
# (the first run; for the server, the first sample after requests began) by more than
# SOAK_TOLERANCE_PCT (default 20) percent of RSS, or any growth of descriptors or links, is
# reported as a leak (exit 1).
set -euo pipefail
cd "$(dirname "$0")/.."
AGDO=${AGDO:-target/release/agdo}
OUT=${SOAK_OUT:-runs/soak}
CATEGORY=${SOAK_CATEGORY:-towel}
TOL=${SOAK_TOLERANCE_PCT:-20}
mkdir -p "$OUT"
[ -x "$AGDO" ] || { echo "soak: build first: cargo build --release" >&2; exit 2; }

# rss_kb fds links of a process (links: established TCP sockets it holds).
probe() {
  local pid=$1 rss fds links
  rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)
  # The process may end between two reads: whatever is gone reads as 0.
  fds=$( (ls "/proc/$pid/fd" 2>/dev/null || true) | wc -l)
  links=$(ss -tnpH state established 2>/dev/null | grep -c "pid=$pid," || true)
  echo "${rss:-0} ${fds:-0} ${links:-0}"
}

# Compare a baseline data row of a CSV (columns: index, rss_kb, fds, links, ...) with the
# last: the first row, or with `warm` the second (after the first requests were served).
verdict() {
  local csv=$1 what=$2 base=2
  [ "${3:-}" = warm ] && base=3
  local first baseline last
  first=$(sed -n 2p "$csv"); baseline=$(sed -n "${base}p" "$csv"); last=$(tail -1 "$csv")
  echo "soak $what: columns: $(head -1 "$csv")"
  echo "soak $what: first:    $first"
  [ "$base" = 3 ] && echo "soak $what: warmed up: $baseline"
  echo "soak $what: last:     $last"
  awk -F, -v tol="$TOL" -v what="$what" -v base="$base" 'NR == base {r0 = $2; f0 = $3; l0 = $4} END {
      leak = 0
      if ($2 > r0 * (1 + tol / 100)) { print "soak " what ": RSS grew from " r0 " to " $2 " kB"; leak = 1 }
      if ($3 > f0) { print "soak " what ": file descriptors grew from " f0 " to " $3; leak = 1 }
      if ($4 > l0) { print "soak " what ": zenoh links grew from " l0 " to " $4; leak = 1 }
      if (!leak) print "soak " what ": flat (RSS within " tol " %, descriptors and links unchanged)"
      exit leak }' "$csv"
}

scene() {
  if [ ! -d "$OUT/scene/$CATEGORY/frame" ]; then
    "$AGDO" demo --categories "$CATEGORY" --out "$OUT/scene" --dry-run >/dev/null
  fi
}

organize_soak() {
  local runs=${1:-200} csv="$OUT/organize.csv"
  [ "${SOAK_WORLD:-1}" = 1 ] || scene
  echo "run,peak_rss_kb,max_fds,max_links,world_peak_rss_kb,seconds,exit,outcome,goal_reached" > "$csv"
  for i in $(seq 1 "$runs"); do
    local started=$SECONDS peak=0 fds=0 links=0 wpeak=0 rc=0 source
    if [ "${SOAK_WORLD:-1}" = 1 ]; then
      # The closed-loop world: a new randomised scene each run (seed = run number).
      source="--world --randomise --seed $i"
    else
      source="--frame $OUT/scene/$CATEGORY/frame --calibration $OUT/scene/$CATEGORY/calibration.yaml"
    fi
    # shellcheck disable=SC2086
    "$AGDO" organize --category "$CATEGORY" $source --robot sim \
      --out "$OUT/organize/run-$i" ${SOAK_ORGANIZE_ARGS:-} >"$OUT/organize.stdout" 2>"$OUT/organize.stderr" &
    local pid=$!
    while kill -0 "$pid" 2>/dev/null; do
      read -r r f l < <(probe "$pid") || continue
      [ "$r" -gt "$peak" ] && peak=$r
      [ "$f" -gt "$fds" ] && fds=$f
      [ "$l" -gt "$links" ] && links=$l
      # The simulated cell's own process (MuJoCo), a child of organize.
      local w
      for w in $(pgrep -P "$pid" 2>/dev/null || true); do
        read -r r _ _ < <(probe "$w") || continue
        [ "$r" -gt "$wpeak" ] && wpeak=$r
      done
      sleep 0.2
    done
    wait "$pid" || rc=$?
    local outcome goal
    outcome=$(grep -o '^outcome: [a-z]*' "$OUT/organize.stdout" | head -1 | cut -d' ' -f2)
    goal=$(grep -q '^score: goal reached' "$OUT/organize.stdout" && echo yes || echo no)
    echo "$i,$peak,$fds,$links,$wpeak,$((SECONDS - started)),$rc,${outcome:-none},$goal" >> "$csv"
    [ "$rc" -eq 0 ] || { echo "soak organize: run $i failed (exit $rc):" >&2; tail -5 "$OUT/organize.stderr" >&2; }
    rm -rf "$OUT/organize/run-$i"
  done
  echo "soak organize: of $runs runs $(awk -F, 'NR > 1 && $8 == "succeeded" {n++} NR > 1 && $9 == "yes" {g++} END {print n + 0 " succeeded, " g + 0 " reached the goal"}' "$csv")"
  verdict "$csv" organize
}

serve_soak() {
  local minutes=${1:-30} csv="$OUT/serve.csv" period=${SOAK_REQUEST_PERIOD_S:-2} every=${SOAK_SAMPLE_S:-30}
  scene
  local port
  port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  "$AGDO" serve --plugin heuristic --category "$CATEGORY" --key agdo/soak/grounding \
    --listen "tcp/127.0.0.1:$port" > "$OUT/serve.stdout" 2> "$OUT/serve.stderr" &
  local server=$!
  trap 'kill $server 2>/dev/null || true' EXIT
  for _ in $(seq 1 100); do grep -q serving "$OUT/serve.stdout" 2>/dev/null && break; sleep 0.2; done
  echo "second,rss_kb,fds,links,requests,failed" > "$csv"
  local start=$SECONDS next_sample=0 requests=0 failed=0
  while [ $((SECONDS - start)) -lt $((minutes * 60)) ]; do
    if [ $((SECONDS - start)) -ge "$next_sample" ]; then
      read -r r f l < <(probe "$server")
      echo "$((SECONDS - start)),$r,$f,$l,$requests,$failed" >> "$csv"
      next_sample=$((next_sample + every))
    fi
    if ! "$AGDO" ground --plugin remote --plugin-option key=agdo/soak/grounding \
        --plugin-option "connect=tcp/127.0.0.1:$port" --image "$OUT/scene/$CATEGORY/frame/rgb.png" \
        --prompt pick >/dev/null 2>>"$OUT/ground.stderr"; then
      failed=$((failed + 1))
    fi
    requests=$((requests + 1))
    sleep "$period"
  done
  read -r r f l < <(probe "$server")
  echo "$((SECONDS - start)),$r,$f,$l,$requests,$failed" >> "$csv"
  kill "$server" 2>/dev/null || true
  trap - EXIT
  echo "soak serve: $requests requests, $failed failed"
  verdict "$csv" serve warm
}

case "${1:-all}" in
  organize) organize_soak "${2:-200}" ;;
  serve) serve_soak "${2:-30}" ;;
  all) organize_soak 200; serve_soak 30 ;;
  *) echo "usage: tools/soak.sh organize [RUNS] | serve [MINUTES] | all" >&2; exit 2 ;;
esac
