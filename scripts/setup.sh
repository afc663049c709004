#!/usr/bin/env bash
# Set up colmap-hartley on Debian with Python 3.11: the Debian libraries open3d loads, a virtual
# environment .venv at the repository root, and the package in it (editable).
#   scripts/setup.sh          the tool
#   scripts/setup.sh test     the tool, the test suite's and the benchmarks' extras
# Safe to run again: it installs only what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

extras="${1:-}"
# open3d 0.20 needs these to import (libusb, GL, X11) and to render offscreen (Filament on Mesa's
# software Vulkan; the legacy renderer through Mesa's EGL when Vulkan fails).
debs=(libusb-1.0-0 libegl1 libgl1 libx11-6 libegl-mesa0 libgl1-mesa-dri libgomp1 libvulkan1 mesa-vulkan-drivers)
missing=()
for p in "${debs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi
  echo "setup: installing Debian packages: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

py="${PYTHON:-python3.11}"
command -v "$py" >/dev/null 2>&1 || py=python3
[ -x .venv/bin/python ] || "$py" -m venv .venv

spec="."
[ "$extras" = "test" ] && spec=".[test,bench,cluster]"
stamp=".setup-stamp-${extras:-tool}"
# Reinstall only when the project's requirements changed since the last successful set-up.
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing Python packages into .venv (first run takes a few minutes)"
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
  .venv/bin/python -m pip install -q --disable-pip-version-check -e "$spec" 2> >(grep -v "is ignored: it is neither" >&2)
  touch "$stamp"
fi
