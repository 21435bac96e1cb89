#!/usr/bin/env bash
# Packaging checks (issue 17), run by CI through `./run test` (tests/test_packaging.py::test_wheel_installs):
#
#   1. build the wheel from a copy of the tree (tracked and untracked-not-ignored files);
#   2. a tiny training run and its exported actors, with the project's own environment (.venv);
#   3. core: install the wheel alone into a fresh venv (no torch there), then from a temporary
#      directory identify, design, filter, robot-sim + deploy of the exported actors, report;
#      then add [train] to the same venv (-c constraints.txt: the CPU torch) and run
#      `workbench demo` from another directory (one setting and the designed bank, one update each);
#   4. minimum versions: the wheel with [train,onnx,lsl,tensorboard] and the test tools under
#      constraints-min.txt into a fresh venv, lint-imports and the fast tests ([ray]'s bound was
#      checked by hand: ray is a 65 MB download).
#
# Usage: scripts/ci_packaging.sh [WORKDIR]   (default: a new temporary directory, removed at the end)
# PYTHON: the interpreter the venvs are made from (default python3); DEV_WORKBENCH: the `workbench` of
# an environment with [train] for step 2 (default .venv/bin/workbench, which `./run test` made). Prints one line per step,
# "ci-packaging: STEP ok in S s", and exits non-zero at the first failure.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-python3}
if [ $# -ge 1 ]; then WORK=$1; mkdir -p "$WORK"; else WORK=$(mktemp -d); trap 'rm -rf "$WORK"' EXIT; fi
WORK=$(cd "$WORK" && pwd)
export OMP_NUM_THREADS=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# no byte-compiling of every file at install (torch has ~15,000); the modules a command imports are
# compiled on first import and kept (so this script's environment writes bytecode)
PIP_QUIET=(--quiet --no-input --no-compile)
unset PYTHONDONTWRITEBYTECODE
# the fresh venvs must see only what is installed into them: a PYTHONPATH holding the checkout (and its
# .egg-info) makes pip take the wheel's distribution as installed and skip it
unset PYTHONPATH
t0=$SECONDS
step_start=$SECONDS

done_step() {  # $1: step name
    echo "ci-packaging: $1 ok in $((SECONDS - step_start)) s" >&2
    step_start=$SECONDS
}

fail() { echo "ci-packaging: FAILED: $*" >&2; exit 1; }

# ---- 1. the wheel --------------------------------------------------------------------------
SRC=$WORK/src
mkdir -p "$SRC" "$WORK/dist"
(cd "$ROOT" && git ls-files -z --cached --others --exclude-standard) | (cd "$ROOT" && xargs -0 cp --parents -t "$SRC")
"$PYTHON" -m pip wheel --quiet --no-input --no-deps -w "$WORK/dist" "$SRC" > "$WORK/build.log" 2>&1 \
    || { cat "$WORK/build.log" >&2; fail "the wheel did not build"; }
WHEEL=$(ls "$WORK"/dist/dammrl_workbench-*.whl)
"$PYTHON" - "$WHEEL" <<'EOF' || fail "the wheel lacks the bundled study"
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
assert "workbench/_data/subject01.csv.gz" in names and "workbench/_data/README.md" in names, names[:20]
EOF
done_step "build $(basename "$WHEEL")"

# ---- 2. an exported actors file to deploy (the project's own environment: training needs torch) ---
DEV_WORKBENCH=${DEV_WORKBENCH:-$ROOT/.venv/bin/workbench}
"$DEV_WORKBENCH" train --setting 4 --out "$WORK/run" --steps 600 --num-envs 2 --num-steps 300 --update-epochs 1 \
    --no-progress -q > /dev/null
"$DEV_WORKBENCH" export "$WORK/run" --out "$WORK/exported" --no-onnx -q > /dev/null
[ -f "$WORK/exported/actors.json" ] || fail "workbench export wrote no actors.json"
done_step "a run and its exported actors"

# ---- 3. core: the wheel alone, no torch ------------------------------------------------------------
"$PYTHON" -m venv "$WORK/venv"
"$WORK/venv/bin/pip" install "${PIP_QUIET[@]}" -c "$ROOT/constraints.txt" "$WHEEL"
VPY=$WORK/venv/bin/python
WB=$WORK/venv/bin/workbench
"$VPY" -c 'import importlib.util, sys; sys.exit(importlib.util.find_spec("torch") is not None)' \
    || fail "the core install brought torch"
mkdir -p "$WORK/core"
(
    cd "$WORK/core"
    rec=$("$VPY" -c 'from workbench import bundled_recordings; print(bundled_recordings("subject01")[0])')
    "$WB" identify "$rec" --out model.json --no-plot --quiet
    "$WB" design --model model.json --bank-size 2 --out controllers.json > /dev/null
    "$WB" filter "$rec" --model model.json --out estimates.csv > /dev/null
    "$WB" robot-sim --port 0 --speed 5 --sessions 1 --link-timeout 2.0 > sim.out 2> sim.err &
    sim=$!
    for _ in $(seq 600); do grep -q "tcp://" sim.out 2> /dev/null && break; sleep 0.1; done
    url=$(grep -o "tcp://127.0.0.1:[0-9]*" sim.out) || { kill "$sim"; fail "robot-sim did not start"; }
    "$WB" deploy "$WORK/exported/actors.json" --robot "$url" --duration 2 --watchdog 2.0 --log session.csv > deploy.out
    wait "$sim"
    grep -q "session finished: 200 samples" deploy.out || fail "deploy: $(cat deploy.out)"
    "$WB" report --run "$WORK/run" --model model.json --controllers controllers.json --out report > /dev/null
    [ -f report/report.html ] || fail "report wrote no report.html"
    "$VPY" -c 'import sys; import rl, identification, workbench; assert "torch" not in sys.modules'
)
done_step "core install (no torch): identify, design, filter, robot-sim, deploy, report"

# ---- 4. [train] added to it: the demo from another directory -------------------------------------
"$WORK/venv/bin/pip" install "${PIP_QUIET[@]}" -c "$ROOT/constraints.txt" "$WHEEL[train]"
mkdir -p "$WORK/elsewhere"
(
    cd "$WORK/elsewhere"
    "$WB" demo --workspace "$WORK/demo" --settings 2 --steps 2400 --num-envs 8 --episodes 1 --no-progress \
        > "$WORK/demo.out"
    report=$(tail -n 1 "$WORK/demo.out")
    [ -f "$report" ] || fail "demo printed no report path: $(tail -n 3 "$WORK/demo.out")"
)
done_step "[train] install and the demo"

# ---- 5. minimum versions -------------------------------------------------------------------------
"$PYTHON" -m venv "$WORK/min-venv"
tools=$("$PYTHON" - "$ROOT/pyproject.toml" <<'EOF'
import sys, tomllib
test = tomllib.load(open(sys.argv[1], "rb"))["project"]["optional-dependencies"]["test"]
print(" ".join(d for d in test if not d.startswith("dammrl-workbench")))
EOF
)
# shellcheck disable=SC2086  # the tools are one requirement per word
"$WORK/min-venv/bin/pip" install "${PIP_QUIET[@]}" -c "$ROOT/constraints-min.txt" -c "$ROOT/constraints.txt" \
    "$WHEEL[train,onnx,lsl,tensorboard]" $tools
"$WORK/min-venv/bin/python" - "$ROOT/constraints-min.txt" <<'EOF' || fail "an installed version is not its pin"
import importlib.metadata as md, sys
for line in open(sys.argv[1]):
    line = line.split("#")[0].strip()
    if not line:
        continue
    name, pin = line.split("==")
    try:
        got = md.version(name)
    except md.PackageNotFoundError:
        continue               # an extra this step does not install ([ray])
    assert got == pin, f"{name}: {got} installed, {pin} pinned"
EOF
(
    cd "$SRC"      # the tests of the copy the wheel was built from, on the installed minimum versions
    "$WORK/min-venv/bin/lint-imports" --no-cache > /dev/null
    "$WORK/min-venv/bin/python" -c 'import pylsl; assert pylsl.library_version() > 0'   # its bundled liblsl
    # each pinned library at work: casadi (fits), scipy (kmeans2 rng), python-control (margins, steps), filterpy
    # (the Kalman peers), numba (the compiled kernel), matplotlib (svg/pdf), torch, tqdm and tensorboard
    # (training with --tensorboard), gymnasium and pettingzoo (their checkers), onnx/onnxruntime, grimp
    "$WORK/min-venv/bin/python" -m pytest -q -p no:cacheprovider -x --durations=5 -m "not slow" \
        tests/test_identification.py tests/test_identification_bank.py tests/test_metrics.py tests/test_env.py \
        tests/test_interop.py tests/test_architecture.py \
        tests/test_estimation.py::test_batched_filter_agrees_with_filterpy \
        tests/test_estimation.py::test_rts_matches_filterpy_without_input \
        tests/test_estimation.py::test_mmae_agrees_with_filterpy_bank \
        tests/test_packaging.py::test_identify_plot_follows_the_suffix tests/test_packaging.py::test_bank_plot_pdf \
        tests/test_packaging.py::test_constraints_min_pins_every_lower_bound
    "$WORK/min-venv/bin/python" -m pytest -q -p no:cacheprovider -x \
        "tests/test_kernel.py::test_compiled_equals_numpy_linear_plant[4-kalman]" \
        tests/test_export.py::test_onnx_export_runs_in_onnxruntime
)
done_step "minimum versions: lint-imports and the fast tests"
echo "ci-packaging: all ok in $((SECONDS - t0)) s" >&2
