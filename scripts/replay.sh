#!/usr/bin/env bash
# make replay BAG=... [SPEED=1]: see scripts/replay.py
set -euo pipefail
cd "$(dirname "$0")/.."
exec python scripts/replay.py "$1" --rate "${2:-1}"
