#!/usr/bin/env bash
# rostest for the workspace's tests/rostest/*.test files, in the workspace environment.
# Plain `rostest tests/rostest/x.test` fails there ("ResourceNotFound"): rostest names
# results after the package that holds the file, and tests/ is in no package. This passes
# --package=ltr2 --pkgdir=<repo> and keeps the XML results under build/test_results/.
#
# Usage: scripts/rostest.sh [rostest options] FILE.test [name:=value...]
#        e.g. scripts/rostest.sh --text tests/rostest/sim_hz.test
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
exec "$ROOT/scripts/env.sh" rostest --package=ltr2 --pkgdir="$ROOT" \
    --results-base-dir="$ROOT/build/test_results" "$@"
