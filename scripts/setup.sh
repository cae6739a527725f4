#!/usr/bin/env bash
# Set up the LTR2 workspace on Debian 12: Debian's ROS 1 packages (apt), a venv with the
# pinned Python dependencies, the four packages installed editable in the venv, and the
# catkin devel space (build/, devel/).
#
# Idempotent and fast when nothing changed: every step is skipped when its stamp under
# .stamps/ matches a hash of what it depends on (requirements.txt, package.xml, setup.py,
# CMakeLists.txt, scripts/msg/srv file lists...). Delete .stamps/ to force every step.
#
# Environment knobs:
#   LTR2_SKIP_APT=1     skip the apt step (machines where you are not root and have ROS)
#   LTR2_WITH_RVIZ=1    also install Debian's rviz (for launch files with rviz:=true)
#   LTR2_PYTHON=...     base interpreter for the venv (default /usr/bin/python3: it must be
#                       Debian's python, which sees Debian's rospy)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PY_BASE="${LTR2_PYTHON:-/usr/bin/python3}"
VENV="$ROOT/.venv"
STAMPS="$ROOT/.stamps"
PKGS=(ltr2_core ltr2_cmr ltr2_gtsam ltr2_sim ltr2_ros)

# Debian 12 packages: ROS 1 core (rospy, roslaunch, rosbag, message packages, catkin),
# rostest, message generation, tf2_ros (the repeat node reads the extrinsics from /tf_static),
# the venv, and the shared libraries the pip wheels load (open3d: libusb, libGL/EGL, X11;
# torch/open3d: libgomp).
APT_PACKAGES=(
    ros-core-python-dev ros-core-dev catkin ros-message-generation
    python3-rospy python3-roslaunch python3-rosbag python3-rostest librostest-dev
    python3-rosgraph-msgs python3-std-msgs python3-sensor-msgs python3-nav-msgs
    python3-geometry-msgs python3-visualization-msgs python3-tf2-msgs ros-tf2-msgs python3-tf2-ros
    python3-catkin-pkg python3-venv python3-dev python3-setuptools
    libusb-1.0-0 libgomp1 libgl1 libegl1 libx11-6
    cmake g++ make
)

# rviz is optional (Qt and OGRE are large; CI needs no display): LTR2_WITH_RVIZ=1 adds it.
if [ "${LTR2_WITH_RVIZ:-0}" = 1 ]; then
    APT_PACKAGES+=(rviz)
fi

now_ms() { local t=${EPOCHREALTIME/[.,]/}; echo $((t / 1000)); }
T0=$(now_ms)
log() {
    local dt=$(( $(now_ms) - T0 ))
    printf '[setup %3d.%01ds] %s\n' $((dt / 1000)) $(((dt % 1000) / 100)) "$*"
}
die() { printf '[setup] ERROR: %s\n' "$*" >&2; exit 1; }

hash_of() { # hash_of STRING... -> sha256 of the strings and of the named files' contents
    local item
    for item in "$@"; do
        if [ -f "$item" ]; then
            printf '%s\n' "$item"; cat "$item"
        else
            printf '%s\n' "$item"
        fi
    done | sha256sum | cut -d' ' -f1
}
stamp_ok() { [ -f "$STAMPS/$1" ] && [ "$(cat "$STAMPS/$1")" = "$2" ]; }
stamp_set() { mkdir -p "$STAMPS"; printf '%s\n' "$2" >"$STAMPS/$1"; }

# ---------------------------------------------------------------------------------------
# 1. apt
# ---------------------------------------------------------------------------------------
if [ "${LTR2_SKIP_APT:-0}" = 1 ]; then
    log "apt: skipped (LTR2_SKIP_APT=1)"
else
    missing=()
    for p in "${APT_PACKAGES[@]}"; do
        if ! dpkg-query -W -f='${Status}\n' "$p" 2>/dev/null | grep -q '^install ok installed$'; then
            missing+=("$p")
        fi
    done
    if [ "${#missing[@]}" -eq 0 ]; then
        log "apt: all ${#APT_PACKAGES[@]} Debian packages present"
    else
        SUDO=""
        if [ "$(id -u)" != 0 ]; then
            command -v sudo >/dev/null 2>&1 || die "need root (or sudo) to apt-get install: ${missing[*]}"
            SUDO="sudo -n"
        fi
        export DEBIAN_FRONTEND=noninteractive
        log "apt: missing ${missing[*]}; apt-get update"
        $SUDO apt-get update -qq || die "apt-get update failed"
        log "apt: installing ${#missing[@]} packages (and their dependencies)"
        $SUDO apt-get install -y -qq \
            -o Dpkg::Options::=--force-confdef -o Dpkg::Options::=--force-confold \
            "${missing[@]}" </dev/null >/tmp/ltr2-apt.log 2>&1 \
            || { tail -30 /tmp/ltr2-apt.log >&2; die "apt-get install failed (log: /tmp/ltr2-apt.log)"; }
        log "apt: done"
    fi
fi

# ---------------------------------------------------------------------------------------
# 2. venv (sees Debian's rospy through --system-site-packages)
# ---------------------------------------------------------------------------------------
venv_ok() {
    [ -x "$VENV/bin/python3" ] && [ -f "$VENV/pyvenv.cfg" ] \
        && grep -Eq '^include-system-site-packages *= *true' "$VENV/pyvenv.cfg" \
        && "$VENV/bin/python3" -c 'import sys' >/dev/null 2>&1
}
if venv_ok; then
    log "venv: $VENV ok"
else
    [ -x "$PY_BASE" ] || die "$PY_BASE not found (apt-get install python3-venv)"
    if [ -e "$VENV" ]; then
        log "venv: $VENV is broken or lacks system site packages; recreating"
        rm -rf "$VENV"
    fi
    log "venv: creating $VENV from $PY_BASE --system-site-packages"
    "$PY_BASE" -m venv --system-site-packages "$VENV"
    rm -f "$STAMPS"/pip-* "$STAMPS"/editable-* "$STAMPS"/catkin-*
fi
PY="$VENV/bin/python3"
"$PY" -c 'import rospy, rosbag, roslaunch' 2>/dev/null \
    || die "the venv does not see Debian's rospy/rosbag/roslaunch (is $PY_BASE Debian's python?)"
PIP=("$PY" -m pip --disable-pip-version-check --no-input)
pip_q() { # pip without the noise of find-links folders that this machine's pip.conf names
    set +e
    "${PIP[@]}" "$@" 2>&1 | grep -v 'is neither a file nor a directory'
    local rc=${PIPESTATUS[0]}
    set -e
    return "$rc"
}

# ---------------------------------------------------------------------------------------
# 3. pinned requirements
# ---------------------------------------------------------------------------------------
h_req=$(hash_of requirements.txt "$("$PY" -VV)")
if stamp_ok pip-requirements "$h_req"; then
    log "pip: requirements.txt unchanged, skipped"
else
    log "pip: installing requirements.txt into the venv (first time: several minutes)"
    pip_q install -q -r requirements.txt || die "pip install -r requirements.txt failed"
    stamp_set pip-requirements "$h_req"
    rm -f "$STAMPS"/editable-*
    log "pip: done"
fi

# ---------------------------------------------------------------------------------------
# 4. the workspace packages, editable
# ---------------------------------------------------------------------------------------
pkg_files=()
for p in "${PKGS[@]}"; do pkg_files+=("src/$p/setup.py" "src/$p/package.xml"); done
h_edit=$(hash_of "${pkg_files[@]}" "$("$PY" -VV)")
if stamp_ok editable-packages "$h_edit" && "$PY" -c "
import importlib.util, sys
sys.exit(any(importlib.util.find_spec(p) is None for p in sys.argv[1:]))" "${PKGS[@]}"; then
    log "pip: editable ${PKGS[*]} unchanged, skipped"
else
    log "pip: installing ${PKGS[*]} editable"
    edit_args=()
    for p in "${PKGS[@]}"; do edit_args+=(-e "src/$p"); done
    pip_q install -q --no-deps --no-build-isolation "${edit_args[@]}" \
        || die "pip install -e of the workspace packages failed"
    stamp_set editable-packages "$h_edit"
    log "pip: done"
fi

# ---------------------------------------------------------------------------------------
# 5. catkin devel space
# ---------------------------------------------------------------------------------------
catkin_inputs() {
    local p d
    for p in "${PKGS[@]}"; do
        for d in package.xml CMakeLists.txt setup.py; do printf '%s\n' "src/$p/$d"; done
        for d in scripts msg srv; do
            [ -d "src/$p/$d" ] || continue
            find "src/$p/$d" -maxdepth 1 -type f -printf '%p %m\n' | sort
            [ "$d" = scripts ] || find "src/$p/$d" -maxdepth 1 -type f | sort
        done
    done
}
mapfile -t c_in < <(catkin_inputs)
h_catkin=$(hash_of "${c_in[@]}" "$PY" "$ROOT")
if stamp_ok catkin-devel "$h_catkin" && [ -f devel/setup.bash ]; then
    log "catkin: packages unchanged, skipped (build/, devel/)"
else
    log "catkin: catkin_make (build/, devel/)"
    # PYTHON_EXECUTABLE = the venv's python: catkin writes it into the shebang of the
    # devel-space relays of scripts/ (devel/lib/<pkg>/<script>), which roslaunch prefers.
    mkdir -p "$ROOT/build"
    if ! "$ROOT/scripts/env.sh" catkin_make -C "$ROOT" \
            -DPYTHON_EXECUTABLE="$PY" -DCATKIN_ENABLE_TESTING=OFF \
            >"$ROOT/build/catkin_make.log" 2>&1; then
        tail -40 "$ROOT/build/catkin_make.log" >&2
        die "catkin_make failed (log: build/catkin_make.log)"
    fi
    stamp_set catkin-devel "$h_catkin"
    log "catkin: done"
fi

"$ROOT/scripts/env.sh" rospack find ltr2_ros >/dev/null 2>&1 \
    || die "rospack cannot find ltr2_ros after sourcing devel/setup.bash"
log "ready: run commands with scripts/env.sh CMD (or: source scripts/env.sh)"
