#!/usr/bin/env bash
# The main job: bake a recording onto the sample 87-DOF rig with the default
# motion database, writing a .blend. Sets itself up on first use.
#   bash scripts/bake.sh [RECORDING ...] [-- extra batch_bake.py options]
# Default recording: a real Kinect v1 take from the data folder (UTKinect s01 e01), or
# where only the fetched CMU set is there, the CMU walk 35_01 as a stand-in performer.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=$(bash scripts/setup.sh | tail -n 1)
DATA=${KINECT_SYNTH_DATA:-../shared/data}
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
OUT=${OUT:-out/take.blend}
exec "$PY" scripts/batch_bake.py --input "${inputs[@]}" --output "$OUT" "${extra[@]}"
