#!/usr/bin/env bash
# The test suite (the README's test command): sets itself up, then runs pytest
# over tests/ with the real data (KINECT_SYNTH_DATA, default ../shared/data).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=$(bash scripts/setup.sh | tail -n 1)
# the other Blender releases the manifest claims, for tests/test_blender_versions.py
export KINECT_SYNTH_BPY_PYTHONS=${KINECT_SYNTH_BPY_PYTHONS:-$(bash scripts/setup_bpy_versions.sh | tail -n 1)}
export KINECT_SYNTH_DATA=${KINECT_SYNTH_DATA:-$(cd .. && pwd)/shared/data}
set +e
"$PY" -m pytest -q -p no:cacheprovider tests "$@"
rc=$?
set -e
if [ $rc -eq 5 ]; then echo "no tests ran" >&2; exit 1; fi
exit $rc
