#!/usr/bin/env bash
# Create or reuse the project's virtual environment and make it complete:
#   1. a venv with the first of python3.11 / python3.12 / python3.10 (an existing venv is reused),
#   2. system build tools the interface build needs (C/C++ compiler, Python headers),
#   3. requirements.txt installed with the exact pins of constraints.txt (never `-U`: the
#      unprefixed ros-* wheel names are shared with ROS 2 Kilted),
#   4. the rosidl interface packages of msg_schemas/ built and installed into the venv
#      (vision_msgs / tf2_msgs only where the environment does not already provide them),
#   5. this repository installed in editable mode (console scripts in <venv>/bin).
# Usage: scripts/setup_env.sh [VENV_DIR]   (default: .venv next to this repository)
# Safe to re-run; `make venv` runs it only when its inputs changed.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${1:-$ROOT/.venv}"
case "$VENV" in /*) ;; *) VENV="$PWD/$VENV" ;; esac
JOBS="${V2X_BUILD_JOBS:-2}"
# Bundled upstream interfaces first; v2x_ahd_msgs last (order does not matter for deps).
MSG_PACKAGES=(tf2_msgs vision_msgs v2x_ahd_msgs)

log() { echo "[setup_env] $*"; }
die() { echo "[setup_env] ERROR: $*" >&2; exit 1; }

# Installs Debian/Ubuntu packages when we may (root + apt-get); otherwise says what to run.
apt_install() {
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    log "installing system packages: $*"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null \
      || die "apt-get install $* failed"
  else
    die "missing system packages. Install them with:  sudo apt-get install -y $*"
  fi
}

py_version() { "$1" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")'; }

# ---------------------------------------------------------------- 1. interpreter and venv
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c 'import sys' >/dev/null 2>&1; then
  PYVER="$(py_version "$VENV/bin/python")"
  log "reusing $VENV (Python $PYVER)"
else
  PY=""
  for v in 3.11 3.12 3.10; do
    # (Must also run: a pyenv shim exists for versions that are installed but not enabled.)
    if command -v "python$v" >/dev/null 2>&1 && "python$v" -c 'import sys' >/dev/null 2>&1; then
      PY="$(command -v "python$v")"; break
    fi
  done
  if [ -z "$PY" ] && python3 -c 'import sys' >/dev/null 2>&1; then
    case "$(py_version python3)" in 3.10|3.11|3.12) PY="$(command -v python3)" ;; esac
  fi
  [ -n "$PY" ] || die "no python3.11, python3.12 or python3.10 found. Install one, e.g.:  sudo apt-get install -y python3 python3-venv python3-dev"
  PYVER="$(py_version "$PY")"
  if ! "$PY" -c 'import ensurepip, venv' >/dev/null 2>&1; then
    # Debian/Ubuntu split venv/ensurepip out of the interpreter package.
    log "python$PYVER has no venv/ensurepip module (Debian/Ubuntu package python$PYVER-venv)"
    apt_install "python$PYVER-venv"
  fi
  log "creating $VENV with $PY (Python $PYVER)"
  rm -rf "$VENV"
  "$PY" -m venv "$VENV" || die "python$PYVER -m venv failed; on Debian/Ubuntu install python$PYVER-venv"
fi
PYTHON="$VENV/bin/python"
SITE="$("$PYTHON" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"

# ---------------------------------------------------------------- 2. system build tools
need=()
command -v cc >/dev/null 2>&1 || need+=(gcc)
command -v c++ >/dev/null 2>&1 || need+=(g++)
command -v make >/dev/null 2>&1 || need+=(make)
if ! "$PYTHON" -c 'import os, sysconfig, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))'; then
  need+=("python$PYVER-dev")
fi
if [ "${#need[@]}" -gt 0 ]; then
  log "the interface build needs: ${need[*]}"
  apt_install "${need[@]}"
fi

# ---------------------------------------------------------------- 3. pinned requirements
# A cmake-installed package cannot be uninstalled by pip, and an empty or half-removed
# *.egg-info folder (no PKG-INFO) makes every later pip run crash with "Invalid version: None".
clean_broken_egg_info() {
  local d
  for d in "$SITE"/*.egg-info; do
    [ -d "$d" ] || continue
    if [ ! -f "$d/PKG-INFO" ]; then
      log "removing broken metadata folder $d"
      rm -rf "$d"
    fi
  done
}
clean_broken_egg_info

# Children of a bootstrapped rclpy python would otherwise skip setting LD_LIBRARY_PATH.
unset _ROS_WHEELS_BOOTSTRAP_COMPLETE || true
export PIP_DISABLE_PIP_VERSION_CHECK=1
# pip takes a minute even when all is installed, so skip it while the pinned inputs are the
# ones last installed (and pip sees no broken requirement).
REQ_HASH="$(cat "$ROOT/requirements.txt" "$ROOT/constraints.txt" | sha256sum | cut -d' ' -f1)"
REQ_STAMP="$VENV/.v2x_ahd_requirements.sha256"
if [ -f "$REQ_STAMP" ] && [ "$(cat "$REQ_STAMP")" = "$REQ_HASH" ] \
    && "$PYTHON" -m pip check >/dev/null 2>&1; then
  log "requirements unchanged since the last install: pip step skipped"
else
  log "installing requirements.txt with constraints.txt (Python $PYVER)"
  rm -f "$REQ_STAMP"
  # (The grep drops pip's noise about optional local mirror folders that do not exist.)
  "$PYTHON" -m pip install -q -r "$ROOT/requirements.txt" -c "$ROOT/constraints.txt" \
    2> >(grep -v "is ignored: it is neither a file nor a directory" >&2) \
    || die "pip install of requirements.txt failed (see above)"
  echo "$REQ_HASH" > "$REQ_STAMP"
fi

# ---------------------------------------------------------------- 4. interfaces
# True when <pkg> is importable from somewhere other than our own bundled build.
provided_elsewhere() {
  local pkg="$1" origin
  origin="$("$PYTHON" -c "import importlib.util as u, sys; s = u.find_spec(sys.argv[1]); print(s.submodule_search_locations[0] if s and s.submodule_search_locations else '')" "$pkg" 2>/dev/null || true)"
  [ -n "$origin" ] || return 1
  # Our bundled copy leaves a marker in share/<pkg>; anything else is a real install.
  if [ -f "$VENV/share/$pkg/v2x_ahd_vendored" ] && [ "$(cd "$origin/.." && pwd)" = "$SITE" ]; then
    return 1
  fi
  log "$pkg already provided by $origin: bundled copy not built"
  return 0
}

build_interface() {
  local pkg="$1" src="$ROOT/msg_schemas/$1" build="$VENV/build/msg_schemas/$1"
  local manifest_dir="$VENV/share/v2x_ahd_ros_setup" old_manifest new_manifest
  mkdir -p "$manifest_dir"
  old_manifest="$manifest_dir/$pkg.install_manifest.txt"
  # A build dir configured from another checkout cannot be reused.
  if [ -f "$build/CMakeCache.txt" ] && ! grep -qx "CMAKE_HOME_DIRECTORY:INTERNAL=$src" "$build/CMakeCache.txt"; then
    rm -rf "$build"
  fi
  log "building $pkg (rosidl) into $VENV"
  # Fix 1: rosidl finds its typesupports through the ament index of the venv.
  # Fix 3: prefix/install/interpreter all point at the venv, so it imports with no setup.bash.
  # (Fix 2, the wheels' /opt/python include paths, lives in msg_schemas/cmake/.)
  AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV" PYTHONPATH="" \
    "$VENV/bin/cmake" -S "$src" -B "$build" --log-level=WARNING \
      -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
      -DCMAKE_PREFIX_PATH="$VENV" -DCMAKE_INSTALL_PREFIX="$VENV" \
      -DPython3_EXECUTABLE="$PYTHON" -DPython3_FIND_VIRTUALENV=ONLY \
      >"$build.configure.log" 2>&1 || { cat "$build.configure.log" >&2; die "cmake configure of $pkg failed"; }
  AMENT_PREFIX_PATH="$VENV" PYTHONPATH="" "$VENV/bin/cmake" --build "$build" -j "$JOBS" \
    >"$build.build.log" 2>&1 || { tail -n 60 "$build.build.log" >&2; die "build of $pkg failed (log: $build.build.log)"; }
  "$VENV/bin/cmake" --install "$build" >"$build.install.log" 2>&1 \
    || { cat "$build.install.log" >&2; die "install of $pkg failed"; }
  new_manifest="$build/install_manifest.txt"
  # pip cannot uninstall these files, so we keep the manifest ourselves and drop files that a
  # previous build installed but this one no longer does (e.g. a removed .msg).
  if [ -f "$old_manifest" ]; then
    comm -23 <(sort -u "$old_manifest") <(sort -u "$new_manifest") | while read -r f; do
      case "$f" in "$VENV"/*) rm -f "$f" ;; esac
    done
  fi
  cp "$new_manifest" "$old_manifest"
}

mkdir -p "$VENV/build/msg_schemas"
for pkg in "${MSG_PACKAGES[@]}"; do
  if [ "$pkg" != v2x_ahd_msgs ] && provided_elsewhere "$pkg"; then continue; fi
  build_interface "$pkg"
done
clean_broken_egg_info

# ---------------------------------------------------------------- 5. this package
log "installing v2x_ahd_ros (editable)"
"$PYTHON" -m pip install -q --no-deps --no-build-isolation -e "$ROOT" \
  2> >(grep -v "is ignored: it is neither a file nor a directory" >&2) \
  || die "pip install -e $ROOT failed"
# An editable install skips setup.py's data_files; link them so the ament index and
# share/v2x_ahd_ros (package.xml, config/, msg_schemas/) exist in the venv like in an install.
mkdir -p "$VENV/share/ament_index/resource_index/packages" "$VENV/share/v2x_ahd_ros"
: > "$VENV/share/ament_index/resource_index/packages/v2x_ahd_ros"
for item in package.xml config msg_schemas; do
  ln -sfn "$ROOT/$item" "$VENV/share/v2x_ahd_ros/$item"
done

# Smoke test: generated type support loads and serializes (catches a broken build early).
"$PYTHON" - <<'EOF' || die "interfaces were built but do not load (see above)"
from rclpy.serialization import serialize_message
from tf2_msgs.msg import TFMessage
from v2x_ahd_msgs.msg import AgentList, CooperativeFeature
from vision_msgs.msg import Detection3DArray
import v2x_ahd_ros  # noqa: F401
for cls in (CooperativeFeature, AgentList, Detection3DArray, TFMessage):
    serialize_message(cls())
print("[setup_env] interfaces OK: v2x_ahd_msgs, vision_msgs, tf2_msgs load and serialize")
EOF
log "done: $VENV"
