#!/usr/bin/env bash
# The import contract (.importlinter: the package floors, no circles, who may import the
# simulator), with import-linter. The source trees go first on PYTHONPATH: catkin's devel
# space holds relay packages (an __init__.py that runs the source one), in which import-linter
# would find no modules. Run inside scripts/env.sh (make lint, make test).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
SRC=""
for p in ltr2_core ltr2_gtsam ltr2_cmr ltr2_sim ltr2_ros; do SRC="$SRC$ROOT/src/$p/src:"; done
PYTHONPATH="$SRC${PYTHONPATH:-}" exec lint-imports --no-cache "$ROOT/.importlinter" "$@"
