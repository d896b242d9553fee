#!/usr/bin/env bash
# Set up everything treeslam needs on Debian: system libraries, a .venv, the package.
# Idempotent: a second run only checks, unless pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d's shared library links libusb, GL/EGL and X11 even when no window is opened.
system_packages=(libusb-1.0-0 libgl1 libegl1 libx11-6 libgomp1 libudev1)
missing=()
for pkg in "${system_packages[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo_cmd=""
  [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  echo "setup: installing Debian packages: ${missing[*]}" >&2
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${missing[@]}" >/dev/null
fi

python_bin="${PYTHON:-}"
if [ -z "$python_bin" ]; then
  for candidate in python3.11 python3; do
    if command -v "$candidate" >/dev/null 2>&1; then python_bin="$candidate"; break; fi
  done
fi
[ -n "$python_bin" ] || { echo "setup: no python3 found; install Python 3.11" >&2; exit 1; }
"$python_bin" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
  || { echo "setup: treeslam needs Python >= 3.11, found $("$python_bin" --version)" >&2; exit 1; }
if [ ! -x .venv/bin/python ]; then
  # Debian's python3 needs python3-venv for ensurepip.
  if ! "$python_bin" -m venv .venv 2>/dev/null; then
    rm -rf .venv
    sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq python3-venv >/dev/null
    "$python_bin" -m venv .venv
  fi
fi

stamp=".venv/.treeslam-setup"
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing treeslam and its Python dependencies into .venv (first run takes a few minutes)" >&2
  log=".venv/pip-install.log"
  if ! { .venv/bin/python -m pip install --disable-pip-version-check --upgrade pip \
         && .venv/bin/python -m pip install --disable-pip-version-check -e ".[test]"; } > "$log" 2>&1; then
    grep -v "^WARNING: Location" "$log" | tail -40 >&2
    echo "setup: pip install failed; the whole log is in $log" >&2
    exit 1
  fi
  .venv/bin/python -c "import treeslam, gtsam, open3d, zenoh, rosbags, small_gicp" \
    || { echo "setup: the Python install failed; see the messages above" >&2; exit 1; }
  echo "$want" > "$stamp"
fi
