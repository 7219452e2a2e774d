#!/usr/bin/env bash
# Installs everything wam4d needs on a fresh Debian machine: system libraries
# (MuJoCo offscreen rendering, open3d's import, video decoding), a virtual
# environment in .venv and the package itself (editable, with test tools).
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
SYSTEM_PKGS=(libegl1 libgl1 libgles2 libosmesa6 libglx-mesa0 libgl1-mesa-dri libusb-1.0-0 libgomp1 ffmpeg chromium)

missing=()
for pkg in "${SYSTEM_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null; then
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    echo "[setup] installing system packages: ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "[setup] warning: apt-get not found; please install: ${missing[*]}" >&2
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
echo "[setup] installing wam4d and its dependencies (first time: several minutes, ~5 GB)"
.venv/bin/python -m pip install -q -e ".[dev]"
# the LeRobot policy plugin, a distribution of its own so that lerobot finds it by its name
# (lerobot_policy_wam4d/pyproject.toml); its one dependency, wam4d, was installed just above
.venv/bin/python -m pip install -q --no-deps -e lerobot_policy_wam4d
touch .venv/.installed
echo "[setup] done"
