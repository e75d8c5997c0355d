#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian / Python 3.11 machine: system packages
# (as root, where apt exists) and the Python packages of requirements.txt in
# ./.venv (or, where venv is unavailable, the running interpreter).
# Prints the Python to use on its last line.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}

if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  if ! dpkg -s libopenni2-0 libopenni2-dev >/dev/null 2>&1; then
    echo "setup: installing OpenNI2 (apt)" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq libopenni2-0 libopenni2-dev >&2
  fi
fi

VENV="$ROOT/.venv"
make_venv() { "$PY" -m venv "$VENV" >/dev/null 2>&1 && "$VENV/bin/python" -m pip --version >/dev/null 2>&1; }
if [ ! -x "$VENV/bin/python" ]; then
  if ! make_venv; then
    rm -rf "$VENV"
    # Debian's python3 needs python3-venv for virtual environments
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
      echo "setup: installing python3-venv (apt)" >&2
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv python3-pip >&2 || true
      make_venv || rm -rf "$VENV"
    fi
  fi
  [ -x "$VENV/bin/python" ] && echo "setup: created $VENV" >&2
fi
if [ -x "$VENV/bin/python" ]; then PY="$VENV/bin/python"; fi

STAMP="$ROOT/.venv-stamp"
WANT=$(sha256sum requirements.txt | cut -c1-16)-$("$PY" -c 'import sys; print(sys.prefix)' | sha256sum | cut -c1-8)
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  echo "setup: installing Python packages (requirements.txt)" >&2
  if ! "$PY" -m pip install -q --disable-pip-version-check -r requirements.txt >&2; then
    # no venv and a system Python that refuses pip (PEP 668): install for this user
    "$PY" -m pip install -q --disable-pip-version-check --user --break-system-packages -r requirements.txt >&2
  fi
  echo "$WANT" > "$STAMP"
fi
echo "$PY"
