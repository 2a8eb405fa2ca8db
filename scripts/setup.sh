#!/usr/bin/env bash
# Set up dmpc on a fresh machine: torch first (pinned CPU build), then dmpc and its test tools,
# then Mesa's offscreen GL (for videos) when apt-get is available and it is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install --quiet --disable-pip-version-check -c constraints.txt torch
python -m pip install --quiet --disable-pip-version-check -c constraints.txt -e ".[dev]"
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  (apt-get update -qq && apt-get install -y -qq libosmesa6 libegl1 libgl1-mesa-dri >/dev/null) \
    || echo "setup: could not install libosmesa6; video rendering will be unavailable" >&2
fi
