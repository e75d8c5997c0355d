#!/usr/bin/env bash
# The main job: bake a recording onto the sample 87-DOF rig with the default
# motion database, writing a .blend. Sets itself up on first use.
#   bash scripts/bake.sh [RECORDING ...] [-- extra batch_bake.py options]
# Default recording: a real Kinect v1 take from the data folder (UTKinect s01 e01), or
# where only the fetched CMU set is there, the CMU walk 35_01 as a stand-in performer.
# Recordings, OUT and the options' paths are taken from where it is run; the defaults
# (out/take.blend, ../shared/data) from the repository root.
set -euo pipefail
HERE=$(pwd)
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=$(bash scripts/setup.sh | tail -n 1)
DATA=${KINECT_SYNTH_DATA:-$ROOT/../shared/data}
inputs=()
extra=()
while [ $# -gt 0 ]; do
  if [ "$1" = "--" ]; then shift; extra=("$@"); break; fi
  inputs+=("$1"); shift
done
if [ ${#inputs[@]} -eq 0 ]; then
  # a real Kinect take; on a machine with only the fetched CMU set, a CMU walk as stand-in performer
  inputs=("$DATA/kinect/utkinect/joints_s01_e01.txt")
  [ -f "${inputs[0]}" ] || inputs=("$DATA/mocap/cmu/asfamc/35_01.amc")
fi
OUT=${OUT:-$ROOT/out/take.blend}
cd "$HERE"
exec "$PY" "$ROOT/scripts/batch_bake.py" --input "${inputs[@]}" --output "$OUT" "${extra[@]}"
