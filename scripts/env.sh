#!/usr/bin/env bash
# Run a command inside the LTR2 workspace environment:
#   - catkin's devel/setup.bash sourced (ROS_PACKAGE_PATH has src/, PYTHONPATH has devel's
#     generated messages and package relays), when it exists;
#   - the venv's bin/ first on PATH, so `python3`, `ltr2`, `pytest`, `ruff` and every node
#     script with `#!/usr/bin/env python3` run on the venv's Python (open3d, torch, gtsam...),
#     which also sees Debian's rospy/rosbag through --system-site-packages.
#
# Usage:
#   scripts/env.sh CMD [ARGS...]   run CMD in the environment (exec)
#   scripts/env.sh                 open an interactive bash in the environment
#   source scripts/env.sh          set the environment up in the current bash shell
#
# Built by `make setup`; works (without the devel/ part) before catkin_make has run.

_ltr2_sourced=0
if [ -n "${BASH_SOURCE[0]:-}" ] && [ "${BASH_SOURCE[0]}" != "$0" ]; then
    _ltr2_sourced=1
fi

LTR2_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export LTR2_ROOT

if [ -f "$LTR2_ROOT/devel/setup.bash" ]; then
    # catkin's setup files reference unset variables; relax nounset while sourcing.
    _ltr2_had_u=0
    case "$-" in *u*) _ltr2_had_u=1; set +u ;; esac
    # catkin's setup.sh parses the positional parameters (--extend, --local): source it
    # from a function with none, or it would read this script's command line.
    _ltr2_source_devel() { set --; source "$LTR2_ROOT/devel/setup.bash"; }
    # shellcheck disable=SC1091
    _ltr2_source_devel
    unset -f _ltr2_source_devel
    [ "$_ltr2_had_u" = 1 ] && set -u
    unset _ltr2_had_u
fi

if [ -x "$LTR2_ROOT/.venv/bin/python3" ]; then
    export VIRTUAL_ENV="$LTR2_ROOT/.venv"
    case ":$PATH:" in
        "$VIRTUAL_ENV/bin:"*) ;;
        *) export PATH="$VIRTUAL_ENV/bin:$PATH" ;;
    esac
    unset PYTHONHOME
fi

export ROS_PYTHON_VERSION="${ROS_PYTHON_VERSION:-3}"
# Keep Python from writing user-site packages into the picture (pip --user installs).
export PYTHONNOUSERSITE=1

if [ "$_ltr2_sourced" = 1 ]; then
    unset _ltr2_sourced
    return 0
fi
unset _ltr2_sourced

if [ "$#" -eq 0 ]; then
    echo "LTR2 environment: venv $VIRTUAL_ENV, ROS_PACKAGE_PATH=${ROS_PACKAGE_PATH:-}" >&2
    exec bash --norc -i
fi
exec "$@"
