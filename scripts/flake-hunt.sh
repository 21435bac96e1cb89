#!/usr/bin/env bash
# Flake hunt: the test suite run N times in a row under an artificial load, failures collected per pass.
#
# Usage: scripts/flake-hunt.sh [-n PASSES] [-l BUSY] [-o OUTDIR] [--no-packaging] [-- PYTEST_ARGS...]
#
#   -n PASSES       passes of the suite (default 3)
#   -l BUSY         busy processes (one busy loop each, on any core) beside every pass (default 2; 0: none)
#   -o OUTDIR       where each pass's log and the summary go (default: flake-hunt-YYYYmmdd-HHMMSS)
#   --no-packaging  deselect tests/test_packaging.py::test_wheel_installs, i.e. without the packaging check
#                   (scripts/ci_packaging.sh) that the suite otherwise runs beside itself, as CI does
#   PYTEST_ARGS     what to run (default: the whole suite, tests/); e.g. -- tests/test_deploy.py -x
#
# PYTHON: the interpreter (default .venv/bin/python, else python3). Each pass writes OUTDIR/pass-I.log
# (pytest -rfE: one "FAILED"/"ERROR" line per failing test); OUTDIR/summary.txt lists every pass
# (exit status, seconds, its failures) and every test that failed in any pass with how often. The
# busy processes are this script's children, killed by their pids when it ends. Exits 0 when every
# pass was green, 1 otherwise.
set -uo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PASSES=3
BUSY=2
OUT=""
PACKAGING=1
while [ $# -gt 0 ]; do
    case "$1" in
        -n) PASSES=$2; shift 2 ;;
        -l) BUSY=$2; shift 2 ;;
        -o) OUT=$2; shift 2 ;;
        --no-packaging) PACKAGING=0; shift ;;
        --) shift; break ;;
        -h|--help) sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "flake-hunt: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
case "$PASSES$BUSY" in *[!0-9]*) echo "flake-hunt: -n and -l take whole numbers" >&2; exit 2 ;; esac
if [ -z "${PYTHON:-}" ]; then
    if [ -x "$ROOT/.venv/bin/python" ]; then PYTHON=$ROOT/.venv/bin/python; else PYTHON=python3; fi
fi
OUT=${OUT:-$ROOT/flake-hunt-$(date +%Y%m%d-%H%M%S)}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
ARGS=("$@")
[ ${#ARGS[@]} -eq 0 ] && ARGS=(tests)
[ "$PACKAGING" = 0 ] && ARGS+=(--deselect tests/test_packaging.py::test_wheel_installs)

BUSY_PIDS=()
stop_load() {
    for pid in "${BUSY_PIDS[@]}"; do kill "$pid" 2>/dev/null; done
    for pid in "${BUSY_PIDS[@]}"; do wait "$pid" 2>/dev/null; done
    BUSY_PIDS=()
}
trap stop_load EXIT
trap 'stop_load; exit 130' INT TERM
for _ in $(seq 1 "$BUSY"); do
    bash -c 'while :; do :; done' &
    BUSY_PIDS+=($!)
done

SUMMARY=$OUT/summary.txt
{
    echo "flake hunt: $PASSES passes of: ${ARGS[*]}"
    echo "load: $BUSY busy processes; packaging check beside the suite: $([ "$PACKAGING" = 1 ] && echo yes || echo no)"
    echo "python: $PYTHON; started $(date -u +%Y-%m-%dT%H:%M:%SZ)"
} > "$SUMMARY"
green=0
cd "$ROOT"
for i in $(seq 1 "$PASSES"); do
    log=$OUT/pass-$i.log
    t0=$SECONDS
    "$PYTHON" -m pytest -q -rfE -p no:cacheprovider "${ARGS[@]}" > "$log" 2>&1
    code=$?
    secs=$((SECONDS - t0))
    failures=$(grep -E '^(FAILED|ERROR) ' "$log" | sed -E 's/ - .*//' || true)
    n=$(printf '%s' "$failures" | grep -c . || true)
    echo "pass $i: exit $code in ${secs} s, $n failing" >> "$SUMMARY"; echo "flake-hunt: pass $i: exit $code in ${secs} s" >&2
    [ -n "$failures" ] && printf '%s\n' "$failures" | sed 's/^/    /' >> "$SUMMARY"
    [ "$code" = 0 ] && green=$((green + 1))
    tail -n 1 "$log" | sed 's/^/    /' >> "$SUMMARY"
done
{
    echo "green passes: $green of $PASSES"
    echo "tests failing in any pass (passes failed):"
    grep -hE '^(FAILED|ERROR) ' "$OUT"/pass-*.log | sed -E 's/ - .*//' | sort | uniq -c | sort -rn | sed 's/^/   /'
} >> "$SUMMARY"
cat "$SUMMARY"
[ "$green" = "$PASSES" ]
