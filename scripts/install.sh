#!/usr/bin/env bash
# Install humanfield into .venv at the repository root (CPU build of PyTorch first, so that no
# multi-gigabyte CUDA build is pulled in), with the test references.
set -euo pipefail
cd "$(dirname "$0")/.."
# open3d (a test reference) needs the system library libusb-1.0-0.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null
fi
python3.11 -m venv .venv 2>/dev/null || python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q "torch==2.13.0"
.venv/bin/pip install -q -e ".[test,app]"
# Build the Anny body models, warp's kernels and the marching-cubes tables once, into the cache
# the commands and the tests share ($HUMANFIELD_CACHE_DIR, default ~/.cache/humanfield): ~2 min
# of CPU, run while the downloads below wait on the network.
.venv/bin/python scripts/warm_cache.py &
warm=$!
# The Khronos glTF validator (npm) checks the rigged exports in the tests; node from Debian.
if ! command -v npm >/dev/null && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  (apt-get update -qq && apt-get install -y -qq nodejs npm) >/dev/null
fi
if command -v npm >/dev/null; then
  npm install --silent --no-audit --no-fund --prefix .tools gltf-validator@2.0.0-dev.3.10 >/dev/null
fi
# The web app's end-to-end test runs in Debian's Chromium (driven by playwright, no browser download).
if ! command -v chromium >/dev/null && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  (apt-get update -qq && apt-get install -y -qq chromium) >/dev/null
fi
wait "$warm"
echo "installed: $(.venv/bin/humanfield --help | head -1)"
