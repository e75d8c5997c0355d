#!/usr/bin/env bash
# The other Blender releases the manifest claims (4.2 - 5.0), as bpy modules, each in its own venv
# (./.venv-bpy-<version>), for tests/test_blender_versions.py.  Idempotent.  Which releases:
# KINECT_SYNTH_BPY_VERSIONS (default "4.2.23 4.5.18": the two LTS lines before 5.0; empty: none).
# Prints the venvs' Pythons, colon-separated, on its last line.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
VERSIONS=${KINECT_SYNTH_BPY_VERSIONS-4.2.23 4.5.18}
out=()
for v in $VERSIONS; do
  venv="$ROOT/.venv-bpy-$v"
  stamp="$venv/.kinect-synth-ok"
  if [ ! -f "$stamp" ]; then
    echo "setup: bpy $v in $venv" >&2
    rm -rf "$venv"
    "$PY" -m venv "$venv" >&2
    "$venv/bin/python" -m pip install -q --disable-pip-version-check "bpy==$v" numpy==1.26.4 scipy==1.13.1 >&2
    touch "$stamp"
  fi
  out+=("$venv/bin/python")
done
(IFS=:; echo "${out[*]:-}")
