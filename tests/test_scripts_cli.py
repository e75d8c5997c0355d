"""The command-line scripts run the way ``blender --background --python SCRIPT -- ARGS`` runs them.

Blender executes the file with ``__file__`` set and ``__name__ == "__main__"``, does not put the
script's folder on ``sys.path``, and leaves its own arguments in ``sys.argv`` before ``--``.
"""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# what Blender does with -P, in a plain interpreter started elsewhere (no scripts/ on the path)
AS_BLENDER = """
import sys
path = sys.argv[1]
sys.argv = ["blender", "--background", "--python", path, "--"] + sys.argv[2:]
sys.path = [p for p in sys.path if p not in ("", ".")]
code = compile(open(path).read(), path, "exec")
exec(code, {"__file__": path, "__name__": "__main__"})
"""


def as_blender(script, *args, cwd, without=()):
    hide = "".join(f"sys.modules[{m!r}] = None\n" for m in without)  # a module this Python lacks
    return subprocess.run([sys.executable, "-c", "import sys\n" + hide + AS_BLENDER, str(ROOT / "scripts" / script),
                           *args], capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.mark.parametrize("script, option", [("batch_bake.py", "--target-rig"), ("make_sample_rig.py", "--no-body"),
                                            ("bench_bake.py", "--sections"),
                                            ("inspect_recording.py", "--checksums")])
def test_blender_run_scripts_read_the_arguments_after_the_double_dash(tmp_path, script, option):
    r = as_blender(script, "--help", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert f"usage: {script}" in r.stdout and option in r.stdout


def test_batch_bake_help_says_what_the_defaults_are(tmp_path):
    r = as_blender("batch_bake.py", "--help", cwd=tmp_path)
    text = " ".join(r.stdout.split())
    assert "default: the data folder's CMU + HDM05 clips, mocap/cmu/asfamc and mocap/hdm05" in text  # not Bandai
    assert "as NAME_<input's name> for several" in text and "the first frame of every Action" in text
    assert "searched through their subfolders" in text


def test_inspect_recording_in_blender_describes_a_real_take(tmp_path):
    from conftest import require_data

    rec = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    r = as_blender("inspect_recording.py", str(rec), "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    import json

    info = json.loads(r.stdout)
    assert info["format"] == "utkinect" and info["frames"] == 545 and len(info["joint_names"]) == 20


def test_inspect_recording_describes_the_mocap_clips_the_batch_takes(tmp_path):
    """A .bvh or .amc, which the batch bakes as a stand-in performer, is described (frames, rate, joints, the
    skeleton or joint map it is read with), not refused as an unknown recording; a truncated one is an error."""
    import json

    from conftest import require_data

    amc = require_data("mocap", "cmu", "asfamc", "35_01.amc")
    r = as_blender("inspect_recording.py", str(amc), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "format:    amc (ASF/AMC motion clip)" in r.stdout and "frames:    358   duration 2.983 s" in r.stdout
    assert f"skeleton:  {amc.parent / '35.asf'}" in r.stdout and "joints:    31 (root, lhipjoint," in r.stdout
    assert "tracking" not in r.stdout
    daz = require_data("mocap", "cmu-daz", "SheffieldML-GPmat-bvh", "11_01.bvh")
    r = as_blender("inspect_recording.py", str(daz), "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["format"] == "bvh" and info["frames"] == 598 and info["skeleton"].startswith("joint map 'cmu_daz'")
    cut = tmp_path / "cut.amc"
    cut.write_bytes(amc.read_bytes()[:20000])
    (tmp_path / "35.asf").write_bytes((amc.parent / "35.asf").read_bytes())
    r = as_blender("inspect_recording.py", str(cut), cwd=tmp_path)
    assert r.returncode == 2 and f"error: {cut}:" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_batch_bake_ignores_blenders_own_arguments(tmp_path):
    # Blender's "--background --python FILE" must not reach argparse; what follows "--" must
    r = as_blender("batch_bake.py", "--input", str(tmp_path / "take.txt"), cwd=tmp_path)
    assert r.returncode == 2
    assert "the following arguments are required: --output" in r.stderr
    assert "--background" not in r.stderr and "Traceback" not in r.stderr


def test_batch_bake_in_a_blender_without_scipy_says_what_to_do(tmp_path):
    # Blender bundles numpy, not scipy: the extension's wheels bring it
    rec = tmp_path / "take.txt"
    rec.write_text("1 2 3\n")
    r = as_blender("batch_bake.py", "--input", str(rec), "--output", str(tmp_path / "o.blend"), cwd=tmp_path,
                   without=("scipy",))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "scipy cannot be imported" in r.stdout and "install the Kinect Synth extension" in r.stdout
    assert "Traceback" not in r.stderr


def test_a_call_from_python_passes_its_arguments_as_they_are():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from _common import script_args
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    assert script_args(["--methods", "nn"]) == ["--methods", "nn"]  # none dropped as a program name
    assert script_args(["-x", "--", "--y"]) == ["-x", "--", "--y"]


def test_durations_read_as_a_clock():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from _common import clock_text
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    assert [clock_text(s) for s in (0.4, 42, 725, 3723)] == ["0:00", "0:42", "12:05", "1:02:03"]


def test_an_output_where_no_file_can_be_made_is_said_before_any_work(tmp_path):
    """``os.access`` tells root every folder is writable, /proc too: the batch's ``--output /proc/x.blend`` (or a
    --db-cache, --json there) passed the check and failed only at the save, every take solved for nothing. The
    check now makes (and removes) a file there; a folder where one can be made is fine and is left as it was."""
    from kinect_synth_addon.core.cli import output_problem

    assert output_problem("/proc/kinect-synth-take.blend") == "cannot be made: /proc is not writable"
    assert output_problem("/proc/sub/cache", folder=True) == "cannot be made: /proc is not writable"
    assert output_problem(tmp_path / "new" / "take.blend") is None
    assert output_problem(tmp_path / "cache", folder=True) is None
    assert list(tmp_path.iterdir()) == []  # the trial file is gone, and nothing was made


def test_bake_sh_takes_the_recordings_and_out_from_where_it_is_run(tmp_path):
    """``cd shoot && bash ~/kinect-synth/scripts/bake.sh take.bvh`` bakes shoot/take.bvh, and OUT=shot.blend
    lands in shoot/; with no OUT the take goes to the repository's out/take.blend as the README says.
    (The repository here links the real scripts and add-on; its setup step only names this Python.)"""
    import os

    from conftest import require_data

    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    for name in ("bake.sh", "batch_bake.py", "_common.py"):
        (repo / "scripts" / name).symlink_to(ROOT / "scripts" / name)
    (repo / "kinect_synth_addon").symlink_to(ROOT / "kinect_synth_addon")
    (repo / "scripts" / "setup.sh").write_text(f"echo {sys.executable}\n")
    shoot = tmp_path / "shoot"
    shoot.mkdir()
    (shoot / "take.bvh").write_bytes(require_data("mocap", "cmu", "bvh", "02_01.bvh").read_bytes())
    env = dict(os.environ, HOME=str(tmp_path))
    for out, where in (("shot.blend", shoot / "shot.blend"), (None, repo / "out" / "take.blend")):
        run_env = dict(env, OUT=out) if out else {k: v for k, v in env.items() if k != "OUT"}
        r = subprocess.run(["bash", str(repo / "scripts" / "bake.sh"), "take.bvh", "--", "--mode", "clip"],
                           capture_output=True, text=True, cwd=shoot, env=run_env, timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "[1/1] take.bvh: Action 'take'" in r.stdout and where.is_file(), r.stdout


def test_inspect_recording_into_a_pipe_closed_early_ends_quietly(tmp_path):
    """``inspect_recording.py --json REC | head`` (a reader that stops reading): a BrokenPipeError traceback and
    exit code 1 before; now nothing on stderr and exit code 0."""
    from conftest import require_data

    rec = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    p = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "inspect_recording.py"), "--json", str(rec)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    p.stdout.close()  # closed before the script writes: its print meets a broken pipe
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
