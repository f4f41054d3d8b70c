#!/usr/bin/env bash
# make demo [FAULT=motor|weight|band|tie|none] [SPEED=1]: see scripts/demo.py
set -euo pipefail
cd "$(dirname "$0")/.."
exec python scripts/demo.py --fault "${1:-motor}" --speed "${2:-1}"
