#!/usr/bin/env bash
# `make test`: every part of the suite runs even when an earlier part fails (and every test
# binary of a part, `--no-fail-fast`); the end names the parts that failed and exits 1.
#   tools/test.sh            as this CPU is
#   tools/test.sh --avx2     as on a CPU with AVX2 and no AVX-512 or AMX (libtorch's ATen and
#                            oneDNN capped there), so an AMX machine runs the suite the way an
#                            AVX2-only EPYC does
set -uo pipefail
cd "$(dirname "$0")/.."
CARGO=${CARGO:-cargo}
if [ "${1:-}" = "--avx2" ]; then
  export ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2
  echo "test: as on an AVX2-only CPU (ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2)"
fi
failed=()
part() {
  local name=$1
  shift
  echo "== test part $name: $*"
  local started=$SECONDS
  if "$@"; then
    echo "== test part $name passed in $((SECONDS - started)) s"
  else
    echo "== test part $name FAILED after $((SECONDS - started)) s"
    failed+=("$name")
  fi
}
part workspace "$CARGO" test --release --workspace --no-fail-fast
part tls "$CARGO" test --release -p agdo-robots --features tls --test tls --test roles --no-fail-fast
if [ ${#failed[@]} -gt 0 ]; then
  echo "make test: these parts failed: ${failed[*]}" >&2
  exit 1
fi
echo "make test: every part passed"
