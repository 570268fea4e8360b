#!/usr/bin/env bash
# Install ralpmr and everything it needs on a fresh Debian/Ubuntu machine.
#   scripts/install.sh          → system libraries + .venv with ralpmr + the viewer's web libraries (npm)
#   scripts/install.sh test     → the same plus the test extras, the glTF validator (node) and Chromium
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
want_test=${1:-}

need_apt=()
# open3d needs libusb-1.0 (and libgomp) at import time; a fresh machine lacks them.
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_apt+=(libusb-1.0-0)
ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1' || need_apt+=(libgomp1)
# npm installs the viewer's three.js and WebXR emulator (served locally; nothing is fetched at run time).
if ! command -v npm >/dev/null; then need_apt+=(nodejs npm); fi
# Browser tests drive Debian's Chromium through Playwright (executable_path); nothing is downloaded
# at run time, so never `playwright install`.
if [ "$want_test" = "test" ] && ! command -v chromium >/dev/null; then need_apt+=(chromium); fi
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "install: system packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "install: creating .venv"
  "$PY" -m venv .venv
fi
log=.venv/install.log
pip_quiet() {  # pip's and setuptools' chatter goes to the log; shown only if pip fails
  if ! .venv/bin/python -m pip "$@" >>"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "install: pip $* failed (full log: $log)" >&2
    exit 1
  fi
}
: >"$log"
pip_quiet install -q --upgrade pip
extras=""
[ "$want_test" = "test" ] && extras="[test]"
echo "install: pip install -e .${extras}"
pip_quiet install -q -e ".${extras}"

echo "install: viewer web libraries (npm: three, iwer)"
(cd src/ralpmr/viewer/web && { [ -f package-lock.json ] && npm ci --silent --no-audit --no-fund || npm install --silent --no-audit --no-fund; }) >/dev/null
if [ "$want_test" = "test" ] && [ -f tests/gltf_validator/package.json ]; then
  echo "install: glTF validator (npm)"
  (cd tests/gltf_validator && { [ -f package-lock.json ] && npm ci --silent --no-audit --no-fund || npm install --silent --no-audit --no-fund; }) >/dev/null
fi
.venv/bin/python -c "import open3d, cv2, pydicom, prefect" >/dev/null
echo "install: ok"
