"""scripts/evaluate_kinect.py and core.evaluation.sensor_fit_metrics on real Kinect recordings."""

import json
import subprocess
import sys

import numpy as np

from kinect_synth_addon.core.control import resample_signal
from kinect_synth_addon.core.evaluation import database_ranges, sensor_fit_metrics
from kinect_synth_addon.core.synthesis import Synthesizer
from kinect_synth_addon.sources.recordings import load_recording

from conftest import ROOT, require_data
from engine_data import small_db


def test_sensor_fit_metrics_on_a_real_take(tmp_path):
    db = small_db(tmp_path)
    seq = resample_signal(load_recording(require_data("kinect", "utkinect", "joints_s02_e01.txt")), 30.0)
    seq = type(seq)(seq.timestamps[:300], seq.positions[:300], seq.confidence[:300], seq.joint_names, seq.source,
                    seq.fps)
    perf = db.reference_skeleton()
    syn = Synthesizer(db, joints=seq.joint_names, performer=perf)
    m = syn.run(seq)
    r = sensor_fit_metrics(seq, m, perf, database_ranges(db))
    assert r["frames"] == 300 and r["bad_frames"] == 0
    assert 0 < r["fit_cm"] < 20
    assert np.isfinite(r["jitter"]) and np.isfinite(r["jitter_raw"])
    assert 0 <= r["out_of_range"] <= 1
    # the metric sees a real misfit: the same take shifted 10 cm sideways fits clearly worse
    shifted = type(seq)(seq.timestamps, seq.positions + [0.1, 0, 0], seq.confidence, seq.joint_names)
    r2 = sensor_fit_metrics(shifted, m, perf)
    assert r2["fit_cm"] > r["fit_cm"] + 3


def test_evaluate_kinect_script(tmp_path):
    recs = [require_data("kinect", "utkinect", "joints_s03_e01.txt"),
            require_data("kinect", "msr-action3d", "real_world_coordinates", "a01_s01_e01_skeleton3D.txt")]
    files = [str(p) for p in (require_data("mocap", "hdm05"),)]
    out = tmp_path / "k.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate_kinect.py"), *map(str, recs),
                        "--db", *files, "--json", str(out)], capture_output=True, text=True, timeout=900,
                       env={**__import__("os").environ, "KINECT_SYNTH_CACHE": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert set(rep["datasets"]) == {"utkinect", "msr-action3d"}
    for ds in rep["datasets"].values():
        assert ds["bad_frames"] == 0 and ds["recordings"] == 1 and np.isfinite(ds["fit_cm"])
        assert np.isfinite(ds["fit_tracked_cm"]) and set(ds["fit_by_joint_cm"]) == set(rep["joints"])
        # levelled to the floor, the database's standing poses reach a standing performer's knees
        # (with the camera's height left in, they sat 16-25 cm off: the search found crouches)
        assert max(ds["fit_by_joint_cm"]["KneeLeft"], ds["fit_by_joint_cm"]["KneeRight"]) < 10
    assert rep["floor"] is True
