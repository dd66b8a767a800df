#!/usr/bin/env bash
# Creates (or reuses) .venv and installs trocarpose into it; installs Mesa EGL when missing.
# Usage: source scripts/bootstrap.sh [runtime|dev]   (dev adds the training + test extras)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PROFILE="${1:-runtime}"

# Headless OpenGL for the renderer: Mesa's EGL + llvmpipe (or a GPU driver where present).
need_apt=()
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "[setup] installing system packages: ${need_apt[*]}" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && SUDO="sudo"
  $SUDO apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >&2 \
    || echo "[setup] warning: could not install ${need_apt[*]}; rendering will fail without them" >&2
fi

PY="${PYTHON:-python3}"
if [ ! -x "$ROOT/.venv/bin/python" ]; then
  echo "[setup] creating $ROOT/.venv" >&2
  "$PY" -m venv "$ROOT/.venv"
  "$ROOT/.venv/bin/python" -m pip install -q --upgrade pip >&2
fi

extras=""
[ "$PROFILE" = "dev" ] && extras="[train,test]"
# Reinstall only when pyproject.toml or the profile changed.
stamp="$ROOT/.venv/.trocarpose-$PROFILE.stamp"
want="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing trocarpose$extras into .venv (torch==2.13.0 from pip's sources; see README for the CPU build elsewhere)" >&2
  "$ROOT/.venv/bin/python" -m pip install -q -e "$ROOT$extras" >&2
  echo "$want" >"$stamp"
fi
export PATH="$ROOT/.venv/bin:$PATH"
