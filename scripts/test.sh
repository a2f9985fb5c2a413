#!/usr/bin/env bash
# The test suite: `cargo test --release` with any arguments passed on (e.g. `--test mesh_io`),
# then the data-backed tests that skipped because their data (../shared, or $PDCMATCH_SHARED)
# was not found, counted and named. Exit status: cargo's.
set -uo pipefail
cd "$(dirname "$0")/.."
log="$(mktemp "${TMPDIR:-/tmp}/pdcmatch-skips.XXXXXX")"
trap 'rm -f "$log"' EXIT
export PDCMATCH_SKIP_LOG="$log"
cargo test --release "$@"
status=$?
n=$(sort -u "$log" | grep -c .)
echo
if [ "$n" -gt 0 ]; then
  echo "SKIPPED $n data-backed tests: their data was not found (the benchmark data and reference"
  echo "fixtures are not shipped; see README, Testing):"
  sort -u "$log" | sed 's/^/  SKIP /'
elif [ "$status" -eq 0 ]; then
  echo "no data-backed test skipped"
fi
exit "$status"
