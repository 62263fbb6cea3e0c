#!/usr/bin/env bash
# Run the whole test suite N times in shuffled order, with BUSY extra processes
# loading the cores, and log per run: seed, pass/fail counts, wall time and the
# failing test ids.
#
#   scripts/flake_hunt.sh N [LOG]        (default N=10, LOG=flake_hunt.log)
#   BUSY=2 (default) busy-loop processes; extra pytest options in PYTEST_ARGS.
#
# Each run is `scripts/test -p randomly --randomly-seed=SEED` (pytest-randomly):
# a failing run is reproduced with the same seed. The busy processes are ended
# on exit, whatever the way out (their pids only).
set -uo pipefail
n_runs="${1:-10}"
log="${2:-flake_hunt.log}"
busy="${BUSY:-2}"
here="$(cd "$(dirname "$0")" && pwd)"
work="$(mktemp -d)"
busy_pids=()

cleanup() {
    for pid in "${busy_pids[@]}"; do kill "$pid" 2>/dev/null; done
    wait 2>/dev/null
    rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

for _ in $(seq 1 "$busy"); do
    python3 -c 'while True: pass' &
    busy_pids+=("$!")
done

rev="$(git -C "$here" describe --always --dirty 2>/dev/null || echo unknown)"
echo "flake hunt: $n_runs runs, $busy busy processes, $(nproc) cores, rev $rev, $(date -u +%FT%TZ)" | tee -a "$log"
green=0
for i in $(seq 1 "$n_runs"); do
    seed=$(( (RANDOM << 15 | RANDOM) ))
    out="$work/run$i.txt"
    t0=$(date +%s)
    # shellcheck disable=SC2086  # PYTEST_ARGS is a list of options
    bash "$here/test" -p randomly --randomly-seed="$seed" -q -p no:cacheprovider ${PYTEST_ARGS:-} \
        >"$out" 2>&1
    rc=$?
    dt=$(( $(date +%s) - t0 ))
    # pytest's last line: "N passed, M failed in Ts" (framed by "=" without -q)
    summary="$(grep -E '(passed|failed|error).* in [0-9.]+s' "$out" | tail -1 | tr -d '=' | xargs)"
    [ "$rc" -eq 0 ] && green=$((green + 1))
    echo "run $i/$n_runs seed=$seed rc=$rc wall=${dt}s rev=$(git -C "$here" describe --always --dirty 2>/dev/null) :: ${summary:-no summary}" | tee -a "$log"
    grep -E '^(FAILED|ERROR) ' "$out" | sed 's/^/    /' | tee -a "$log"
    if [ "$rc" -ne 0 ]; then
        cp "$out" "${log%.log}-run$i-seed$seed.txt"
    fi
done
echo "flake hunt done: $green of $n_runs runs green, $(date -u +%FT%TZ)" | tee -a "$log"
[ "$green" -eq "$n_runs" ]
