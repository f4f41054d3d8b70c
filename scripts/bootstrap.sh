#!/usr/bin/env bash
# Idempotent setup of the workspace: venv + pinned wheels, CMake export fix, colcon build.
# Used by every make target, the tests and CI. A second run re-installs nothing and
# rebuilds only when a source under src/ changed.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
VENV="$ROOT/.venv"
log() { echo "[bootstrap] $*" >&2; }
# One bootstrap at a time per checkout (tests, make targets and people may overlap).
mkdir -p "$ROOT/log"
exec 9>"$ROOT/log/.bootstrap.lock"
flock 9

# 1. venv with the pinned requirements (re-installed only when requirements.txt changes)
req_hash="$(sha256sum requirements.txt | cut -d' ' -f1)"
stamp="$VENV/.requirements.sha256"
if [[ ! -x "$VENV/bin/python" ]]; then
  log "creating $VENV"
  "$PY" -m venv "$VENV"
fi
if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$req_hash" ]]; then
  log "installing pinned requirements into .venv (first run, or requirements.txt changed)"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r requirements.txt 2>&1 \
    | grep -v '^WARNING: Location' || true
  "$VENV/bin/python" -c 'import rclpy, numpy, rosbags, mcap, yaml' \
    || { log "pip install failed"; exit 1; }
  echo "$req_hash" > "$stamp"
else
  log "requirements up to date (no re-install)"
fi

# 2. Repair the include paths the wheels' CMake exports carry from the Python that built them
"$VENV/bin/python" "$ROOT/scripts/fix_cmake_exports.py" "$VENV"

# 3. colcon build, skipped when nothing under src/ changed since the last good build
# (caches that test runs leave under src/ -- pytest, hypothesis -- are not sources)
src_hash="$( (find src -type f -not -path '*/__pycache__/*' -not -path '*/.hypothesis/*' -not -path '*/.pytest_cache/*' -print0 | sort -z | xargs -0 sha256sum) | sha256sum | cut -d' ' -f1)"
bstamp="$ROOT/install/.src.sha256"
if [[ -f "$bstamp" && "$(cat "$bstamp")" == "$src_hash" && -f install/local_setup.bash ]]; then
  log "workspace up to date (no rebuild)"
else
  log "colcon build"
  (
    # shellcheck disable=SC1091
    source "$VENV/bin/activate"
    export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
    export CMAKE_PREFIX_PATH="$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
    colcon --log-base "$ROOT/log" build --base-paths src --build-base "$ROOT/build" \
      --install-base "$ROOT/install" \
      --cmake-args -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF \
      --event-handlers console_cohesion- status- summary+ > "$ROOT/log/colcon_build.out" 2>&1 \
      || { tail -50 "$ROOT/log/colcon_build.out" >&2; log "colcon build failed (full log: log/colcon_build.out)"; exit 1; }
    # byte-compile the installed packages: with PYTHONDONTWRITEBYTECODE set (as on these
    # machines) every command would otherwise compile them from source at each start
    python -m compileall -q "$ROOT/install" > /dev/null
    # the C loops of str_dl_estimator are required: name the cause when they were not built
    if ! compgen -G "$ROOT/install/str_dl_estimator/lib/python3*/site-packages/str_dl_estimator/_dlcore*.so" > /dev/null; then
      grep -n -i -B2 -A10 "_dlcore" "$ROOT/log/colcon_build.out" | tail -40 >&2 || true
      log "str_dl_estimator._dlcore was not built (is gcc with the Python headers installed?)"
      exit 1
    fi
  )
  echo "$src_hash" > "$bstamp"
fi
