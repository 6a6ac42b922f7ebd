#!/usr/bin/env bash
# Install what agdo needs to build, run and test, where it is missing; quick when present.
#   - Debian packages: OpenCV 4 headers, clang and libclang (for the opencv crate), pkg-config,
#     Chromium with its WebDriver (the console's browser tests), and EGL with Mesa (the simulated
#     cell renders its camera headless through MuJoCo)
#   - a Python virtualenv with torch==2.13.0 (the libtorch that tch 0.26 links) and the
#     packages of tools/requirements.txt (reference models, export scripts, robot driver tests),
#     every package at the version tools/constraints.txt pins
#   - a stable link to the wheel's libtorch, and a shared cargo target folder
# Everything lives under $AGDO_CACHE (default /var/cache/agdo) so fresh clones reuse it.
set -euo pipefail
cd "$(dirname "$0")/.."
AGDO_CACHE=${AGDO_CACHE:-/var/cache/agdo}
TORCH_VERSION=2.13.0
mkdir -p "$AGDO_CACHE"

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo is missing; install a Rust toolchain (1.88 or newer) with rustup first" >&2
  exit 1
fi

need=()
for pkg in libopencv-dev clang libclang-dev pkg-config chromium chromium-driver \
    libegl1 libgl1-mesa-dri libegl-mesa0; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
python3 -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
if [ ${#need[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${need[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

venv="$AGDO_CACHE/venv"
py="$venv/bin/python"
stamp="$venv/.agdo-requirements"
want="torch==$TORCH_VERSION $(cat tools/requirements.txt tools/constraints.txt | sha256sum | cut -c1-16)"
if [ ! -x "$py" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: preparing the Python virtualenv $venv (torch $TORCH_VERSION, first time takes a few minutes)"
  [ -x "$py" ] || python3 -m venv "$venv"
  "$py" -m pip install -q --upgrade pip
  "$py" -m pip install -q "torch==$TORCH_VERSION" -r tools/requirements.txt -c tools/constraints.txt
  echo "$want" > "$stamp"
fi

torch_dir=$("$py" -c 'import os, torch; print(os.path.dirname(torch.__file__))')
[ "$(readlink "$AGDO_CACHE/libtorch" 2>/dev/null)" = "$torch_dir" ] || ln -sfn "$torch_dir" "$AGDO_CACHE/libtorch"

# One cargo target folder for every clone, so that a fresh clone rebuilds only agdo itself.
if [ ! -e target ]; then
  mkdir -p "$AGDO_CACHE/target"
  ln -s "$AGDO_CACHE/target" target
fi
