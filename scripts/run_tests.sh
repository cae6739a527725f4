#!/usr/bin/env bash
# The whole LTR2 test suite, fail-fast, in the workspace environment (scripts/env.sh):
#   1. ruff check ., then the import contract (scripts/lint_imports.sh, .importlinter)
#   2. scripts/check_launch.py   (every launch/*.launch, src/*/launch/*.launch, tests/rostest/*.test)
#   3. pytest -q --durations=15 tests/   (the 15 slowest printed; exit 5, "no tests collected", is a failure)
#   4. rostest, one tests/rostest/*.test after another (each starts its own master), then the
#      variants in ROSTEST_VARIANTS (a .test with roslaunch arguments)
# Called by `make test` after `make setup`. Extra arguments go to pytest.
# ROSTEST_TIMEOUT (seconds, default 600) bounds each rostest run.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
ENV="$ROOT/scripts/env.sh"
LOGS="$ROOT/build/test_logs"
mkdir -p "$LOGS"
ROSTEST_TIMEOUT="${ROSTEST_TIMEOUT:-600}"

summary=()
step() { printf '\n=== %s ===\n' "$*"; }
finish() {
    local rc=$1
    printf '\n=== LTR2 test summary ===\n'
    local line
    for line in "${summary[@]}"; do printf '  %s\n' "$line"; done
    if [ "$rc" -eq 0 ]; then
        printf 'ALL CHECKS PASSED\n'
    else
        printf 'FAILED (logs in build/test_logs/)\n'
    fi
    exit "$rc"
}

# 1. ruff ---------------------------------------------------------------------------------
step "ruff check ."
if "$ENV" ruff check . 2>&1 | tee "$LOGS/ruff.log"; then
    summary+=("ruff:         ok")
else
    summary+=("ruff:         FAILED")
    finish 1
fi

# 1b. import contract -----------------------------------------------------------------------
step "lint-imports (.importlinter: package floors, no circles, who imports the simulator)"
if "$ENV" scripts/lint_imports.sh 2>&1 | tee "$LOGS/lint_imports.log"; then
    summary+=("imports:      $(grep -E '^Contracts: ' "$LOGS/lint_imports.log" | tail -n1)")
else
    summary+=("imports:      FAILED (an upward arrow or a circle: see build/test_logs/lint_imports.log)")
    finish 1
fi

# 2. launch files ---------------------------------------------------------------------------
step "check_launch (launch/, src/*/launch/, tests/rostest/)"
if "$ENV" python3 scripts/check_launch.py 2>&1 | tee "$LOGS/check_launch.log"; then
    summary+=("launch check: $(tail -n1 "$LOGS/check_launch.log" | sed 's/^check_launch: //')")
else
    summary+=("launch check: FAILED: $(tail -n1 "$LOGS/check_launch.log" | sed 's/^check_launch: //')")
    finish 1
fi

# 3. pytest ---------------------------------------------------------------------------------
step "pytest -q --durations=15 tests/ $*"
set +e
"$ENV" python3 -m pytest -q --durations=15 tests/ "$@" 2>&1 | tee "$LOGS/pytest.log"
rc=${PIPESTATUS[0]}
set -e
# pytest's closing line, e.g. "123 passed, 2 skipped in 45.67s"
closing=$(grep -v '^[[:space:]]*$' "$LOGS/pytest.log" | tail -n1 | sed -E 's/^=+ //; s/ =+$//')
if [ "$rc" -eq 0 ]; then
    summary+=("pytest:       $closing")
elif [ "$rc" -eq 5 ]; then
    summary+=("pytest:       FAILED: no tests collected (exit 5)")
    finish 1
else
    summary+=("pytest:       FAILED (exit $rc): $closing")
    finish 1
fi

# 4. rostest --------------------------------------------------------------------------------
# Variants: the same .test with other arguments. The repeat through cmr_server_node (Register.srv)
# is the only path that carries the registration over the wire, so it runs here too.
ROSTEST_VARIANTS=("tests/rostest/repeat_bag.test registration:=service")
shopt -s nullglob
tests=(tests/rostest/*.test)
shopt -u nullglob
runs=("${tests[@]}" "${ROSTEST_VARIANTS[@]}")
n_ok=0
for run in "${runs[@]}"; do
    read -r -a argv <<< "$run"
    name=$(basename "${argv[0]}" .test)
    [ "${#argv[@]}" -gt 1 ] && name="$name-$(printf '%s' "${argv[*]:1}" | tr -c 'A-Za-z0-9_.=' '_')"
    step "rostest $run"
    set +e
    # scripts/rostest.sh: the .test files live outside any package (see there).
    timeout --kill-after=20 "$ROSTEST_TIMEOUT" scripts/rostest.sh "${argv[@]}" 2>&1 \
        | tee "$LOGS/rostest-$name.log"
    rc=${PIPESTATUS[0]}
    set -e
    if [ "$rc" -ne 0 ]; then
        [ "$rc" -eq 124 ] && rc_why="timed out after ${ROSTEST_TIMEOUT}s" || rc_why="exit $rc"
        summary+=("rostest:      $n_ok of ${#runs[@]} passed; $run FAILED ($rc_why)")
        finish 1
    fi
    n_ok=$((n_ok + 1))
done
if [ "${#tests[@]}" -eq 0 ]; then
    summary+=("rostest:      no tests/rostest/*.test files")
else
    summary+=("rostest:      ${#runs[@]} of ${#runs[@]} passed ($(cd tests/rostest && ls ./*.test | sed 's|^\./||' | tr '\n' ' ' | sed 's/ $//'); variants: $(IFS=';'; echo "${ROSTEST_VARIANTS[*]#tests/rostest/}"))")
fi

finish 0
