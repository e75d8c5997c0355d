"""The extension package: build with Blender's own tool, validate, install, enable, unregister (bpy module)."""

import json
import os
import platform
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "scripts" / "build_extension.py"


def _need_bpy():
    import importlib.util

    if importlib.util.find_spec("bpy") is None:
        if os.environ.get("CI"):
            pytest.fail("the bpy module is required (pip install bpy==5.0.1)")
        pytest.skip("the bpy module is not installed")


def host_platform():
    sysname, machine = platform.system(), platform.machine().lower()
    arch = "arm64" if machine in ("arm64", "aarch64") else "x64"
    return {"Linux": "linux", "Windows": "windows", "Darwin": "macos"}[sysname] + "-" + arch


def _blender_ext():
    import importlib.util

    origin = Path(importlib.util.find_spec("bpy").origin).parent
    return sorted(origin.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))[-1]


def _manifest():
    import tomllib

    return tomllib.loads((ROOT / "blender_manifest.toml").read_text())


def _zip_manifest(zip_path):
    """The manifest in a zip, with the [build.generated] table --split-platforms adds (what Blender reads)."""
    import tomllib

    m = tomllib.loads(zipfile.ZipFile(zip_path).read("blender_manifest.toml").decode())
    m.update(m.get("build", {}).get("generated", {}))
    return m


def _build_extension_module():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import build_extension
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    return build_extension


@pytest.fixture(scope="module")
def platform_zips(tmp_path_factory):
    """Every platform's zip, as the README's build command makes them (the wheels kept in ./wheels)."""
    _need_bpy()
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, str(BUILD), "--output-dir", str(out)], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    m = _manifest()
    zips = {p: out / f"{m['id']}-{m['version']}-{p.replace('-', '_')}.zip" for p in m["platforms"]}
    assert sorted(out.glob("kinect_synth-*.zip")) == sorted(zips.values())
    return zips


@pytest.fixture(scope="module")
def built_zip(platform_zips):
    return platform_zips[host_platform()]


def test_zip_layout_and_validation(built_zip):
    names = zipfile.ZipFile(built_zip).namelist()
    assert "blender_manifest.toml" in names
    assert "__init__.py" in names  # the add-on package is the zip's root
    assert "blender/__init__.py" in names and "core/skeleton.py" in names and "sources/base.py" in names
    wheels = [n for n in names if n.startswith("wheels/")]
    assert any(n.startswith("wheels/scipy-1.13.1-cp311") for n in wheels), wheels
    assert "wheels/openni-2.3.0-py3-none-any.whl" in wheels
    assert not any("numpy" in n for n in wheels)  # Blender ships numpy
    assert not any("__pycache__" in n or n.endswith(".pyc") or n.startswith("tests/") for n in names)
    m = _zip_manifest(built_zip)
    assert m["id"] == "kinect_synth" and m["type"] == "add-on" and m["blender_version_min"] == "4.2.0"
    assert m["license"] == ["SPDX:GPL-3.0-or-later"]
    assert set(m["permissions"]) == {"files", "camera"}  # live capture reads a depth sensor
    assert m["platforms"] == [host_platform()]
    assert sorted(m["wheels"]) == sorted("./" + w for w in wheels)
    # Blender's validator, run again on the zip as it will be distributed
    r = subprocess.run([sys.executable, str(_blender_ext()), "validate", str(built_zip)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


# the scipy wheel's platform tag each Blender platform needs (CPython 3.11)
PLATFORM_TAGS = {
    "linux-x64": r"manylinux[_0-9]*_x86_64(\.manylinux[_0-9]*_x86_64)*",
    "windows-x64": r"win_amd64",
    "macos-arm64": r"macosx_\d+_\d+_arm64",
    "macos-x64": r"macosx_\d+_\d+_x86_64",
}


def test_every_platforms_zip_holds_its_own_wheels(platform_zips):
    """One zip per platform the manifest claims, each with the pure-Python openni wheel and the scipy wheel of its
    own platform only, listed in its manifest as the only platform, and Blender's validator passes it."""
    import re

    assert sorted(platform_zips) == sorted(PLATFORM_TAGS)
    claimed = {w.rpartition("/")[2] for w in _manifest()["wheels"]}
    bundled = set()
    for plat, z in platform_zips.items():
        wheels = sorted(n[len("wheels/"):] for n in zipfile.ZipFile(z).namelist() if n.startswith("wheels/"))
        assert len(wheels) == 2 and wheels[0] == "openni-2.3.0-py3-none-any.whl", (plat, wheels)
        assert re.fullmatch(rf"scipy-1\.13\.1-cp311-cp311-{PLATFORM_TAGS[plat]}\.whl", wheels[1]), (plat, wheels)
        m = _zip_manifest(z)
        assert m["platforms"] == [plat], (plat, m["platforms"])
        assert sorted(m["wheels"]) == ["./wheels/" + w for w in wheels], (plat, m["wheels"])
        bundled.update(wheels)
        r = subprocess.run([sys.executable, str(_blender_ext()), "validate", str(z)], capture_output=True, text=True)
        assert r.returncode == 0, plat + ": " + r.stdout + r.stderr
    assert bundled == claimed  # every wheel the manifest lists is in one zip or another


def _fake_zip(path, platforms, listed, held):
    text = (ROOT / "blender_manifest.toml").read_text()
    text += (f"\n[build.generated]\nplatforms = {json.dumps(platforms)}\n"
             f"wheels = {json.dumps(['./wheels/' + w for w in listed])}\n")
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("blender_manifest.toml", text)
        zf.writestr("__init__.py", "")
        for w in held:
            zf.writestr("wheels/" + w, b"")
    return path


def test_a_zip_with_the_wrong_wheels_is_refused(tmp_path):
    """Blender's validator reads the manifest only: the build checks each zip's wheels against its platform."""
    be = _build_extension_module()
    oni, lin, win = ("openni-2.3.0-py3-none-any.whl", be.SCIPY_WHEELS["linux-x64"][1],
                     be.SCIPY_WHEELS["windows-x64"][1])
    be.check_zip(_fake_zip(tmp_path / "ok.zip", ["linux-x64"], [oni, lin], [oni, lin]), ["linux-x64"])
    be.check_zip(_fake_zip(tmp_path / "all.zip", sorted(be.PLATFORMS), [oni] + [n for _, n in be.SCIPY_WHEELS.values()],
                           [oni] + [n for _, n in be.SCIPY_WHEELS.values()]), be.PLATFORMS)  # --universal
    for what, platforms, listed, held in (
            ("another platform's wheel", ["linux-x64"], [oni, win], [oni, win]),
            ("a wheel too many", ["linux-x64"], [oni, lin, win], [oni, lin, win]),
            ("no scipy", ["linux-x64"], [oni], [oni]),
            ("a listed wheel missing", ["linux-x64"], [oni, lin], [oni]),
            ("a wheel not listed", ["linux-x64"], [oni], [oni, lin]),
            ("for another platform", ["windows-x64"], [oni, win], [oni, win])):
        with pytest.raises(be.BuildError):
            be.check_zip(_fake_zip(tmp_path / "bad.zip", platforms, listed, held), ["linux-x64"])
            pytest.fail(what)


BLENDER_MIN_MACOS = (11, 2)  # Blender 4.2's, on Intel and on Apple Silicon


def test_a_newer_macos_a_wheel_needs_is_said():
    """A macOS wheel's tag names the oldest macOS it runs on.  Where that is newer than the macOS the oldest
    Blender the manifest claims runs on, the README and the manifest's comments say so."""
    import re

    readme = " ".join((ROOT / "README.md").read_text().split())
    comments = " ".join(ln.lstrip("#").strip() for ln in (ROOT / "blender_manifest.toml").read_text().splitlines()
                        if ln.startswith("#"))
    assert _manifest()["blender_version_min"] == "4.2.0"
    seen = set()
    for w in _manifest()["wheels"]:
        m = re.search(r"macosx_(\d+)_(\d+)_(arm64|x86_64)", w)
        if m is None:
            continue
        need, mac = (int(m[1]), int(m[2])), "Apple Silicon" if m[3] == "arm64" else "Intel Macs"
        seen.add(mac)
        if need > BLENDER_MIN_MACOS:
            said = f"needs macOS {need[0]}{'' if need[1] == 0 else f'.{need[1]}'} or later on {mac}"
            assert said in readme, (w, said)
            assert said in comments, (w, said)
    assert seen == {"Apple Silicon", "Intel Macs"}


def test_the_openni_wheel_holds_the_index_releases_code(tmp_path):
    """openni 2.3.0's only wheel on the index is tagged py2-none-any (Blender skips it on Python 3): the build
    makes a py3 one from the release's source, and checks it holds the index wheel's files byte for byte."""
    be = _build_extension_module()
    be.fetch_wheels([], ROOT / "wheels", log=lambda msg: None)  # the openni wheels only (cached in ./wheels)
    built, index = ROOT / "wheels" / be.OPENNI_WHEEL, ROOT / "wheels" / be.OPENNI_INDEX_WHEEL
    tags = [zipfile.ZipFile(w).read("openni-2.3.0.dist-info/WHEEL").decode() for w in (built, index)]
    assert "Tag: py3-none-any" in tags[0] and "Tag: py2-none-any" in tags[1], tags
    be.check_same_code(built, index)
    for name, change in (("changed.whl", lambda n, data: data + b"\n" if n.endswith("_openni2.py") else data),
                         ("dropped.whl", lambda n, data: None if n.endswith("nite2.py") else data)):
        with zipfile.ZipFile(built) as src, zipfile.ZipFile(tmp_path / name, "w") as dst:
            for n in src.namelist():
                data = change(n, src.read(n))
                if data is not None:
                    dst.writestr(n, data)
        with pytest.raises(be.BuildError):
            be.check_same_code(tmp_path / name, index)


def test_broken_manifest_is_refused(tmp_path):
    _need_bpy()
    src = tmp_path / "ext"
    src.mkdir()
    text = (ROOT / "blender_manifest.toml").read_text().replace('type = "add-on"', 'type = "plugin"')
    (src / "blender_manifest.toml").write_text(text)
    (src / "__init__.py").write_text("")
    r = subprocess.run([sys.executable, str(_blender_ext()), "validate", str(src)], capture_output=True, text=True)
    assert r.returncode != 0


def _run_in_profile(script_text, tmp_path, *args):
    """Run a script in a fresh Blender user profile (a temporary HOME); returns its RESULT dict."""
    home = tmp_path / "home"
    home.mkdir(exist_ok=True)
    script = tmp_path / "script.py"
    script.write_text(script_text)
    env = dict(os.environ, HOME=str(home))
    env.pop("BLENDER_USER_RESOURCES", None)
    for var in ("KINECT_SYNTH_CACHE", "KINECT_SYNTH_DATA", "KINECT_SYNTH_RECORDINGS", "XDG_DATA_HOME"):
        env.pop(var, None)  # an installed-only user has none of Kinect Synth's; XDG's default
    r = subprocess.run([sys.executable, str(script), *map(str, args)], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return home, json.loads(line[len("RESULT "):])


INSTALL = r"""
import json, sys, os
import bpy
zip_path = sys.argv[-1]
out = {}
r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
out["install"] = sorted(r)
mod = "bl_ext.user_default.kinect_synth"
out["enabled"] = mod in bpy.context.preferences.addons.keys()
out["panels"] = [n for n in ("KSYNTH_PT_main", "KSYNTH_PT_source", "KSYNTH_PT_database", "KSYNTH_PT_target",
                             "KSYNTH_PT_live", "KSYNTH_PT_bake") if hasattr(bpy.types, n)]
out["scene_prop"] = hasattr(bpy.types.Scene, "kinect_synth")
prefs = bpy.context.preferences.addons[mod].preferences
out["prefs"] = type(prefs).__name__
site = bpy.utils.user_resource("EXTENSIONS", path=".local")
out["wheels_installed"] = sorted(n for dp, dn, fn in os.walk(site) for n in dn if n in ("scipy", "openni"))
import importlib
m = importlib.import_module(mod)
out["module_file"] = m.__file__
from bl_ext.user_default.kinect_synth.blender.prefs import cache_path
out["cache"] = str(cache_path(bpy.context))
try:  # no Mocap Folder yet, no data folder: the error says what to set in Blender
    bpy.ops.ksynth.build_database()
    out["no_sources"] = None
except RuntimeError as e:
    out["no_sources"] = str(e)
r = bpy.ops.ksynth.add_rig()
out["add_rig"] = sorted(r)
arm = bpy.context.scene.kinect_synth.target
out["bones"] = len(arm.data.bones)
r = bpy.ops.preferences.addon_disable(module=mod)
out["disabled"] = mod not in bpy.context.preferences.addons.keys()
out["panels_after"] = [n for n in ("KSYNTH_PT_main", "KSYNTH_PT_bake") if hasattr(bpy.types, n)]
out["scene_prop_after"] = hasattr(bpy.types.Scene, "kinect_synth")
print("RESULT " + json.dumps(out))
"""


def test_install_enable_unregister(built_zip, tmp_path):
    home, out = _run_in_profile(INSTALL, tmp_path, built_zip)
    assert out["install"] == ["FINISHED"]
    assert out["enabled"]
    assert len(out["panels"]) == 6
    assert out["scene_prop"] and out["prefs"] == "KSYNTH_AP_preferences"
    assert out["wheels_installed"] == ["openni", "scipy"]
    assert out["module_file"].startswith(str(home))  # installed into the temporary profile only
    assert out["cache"].startswith(str(home)) and "kinect_synth" in out["cache"]
    msg = out["no_sources"]  # what an installed-only user can act on, nothing from the repository
    assert msg and "set Mocap Folder in the add-on's Preferences" in msg, msg
    assert "scripts/" not in msg and "KINECT_SYNTH_DATA" not in msg and "extensions" not in msg, msg
    assert out["add_rig"] == ["FINISHED"] and out["bones"] == 29
    assert out["disabled"] and out["panels_after"] == [] and not out["scene_prop_after"]


def test_unregister_stops_the_workers_and_frees_the_database(bpy, tmp_path):
    """Disabling the add-on cancels a database build and a bake that are running (their threads end before
    unregister returns) and drops the databases kept in memory."""
    import time

    import kinect_synth_addon
    from conftest import require_data
    from kinect_synth_addon.blender import operators, pipeline

    bpy.ops.wm.read_factory_settings(use_empty=True)
    kinect_synth_addon.register()
    registered = True
    try:
        cmu = require_data("mocap", "cmu", "asfamc")
        db = pipeline.load_database([cmu], tmp_path / "cache")
        assert pipeline.loaded_database([cmu], tmp_path / "cache") is db
        operators.DB_JOB.start([cmu], tmp_path / "cache2", True)  # a rebuild: many seconds of work
        bpy.ops.ksynth.add_rig()
        s = bpy.context.scene.kinect_synth
        s.source_path, s.clip_mode = str(require_data("mocap", "cmu", "asfamc", "49_18.amc")), "synth"
        s.db_sources = str(cmu)
        req = operators.bake_request(bpy.context)
        req["cache"] = tmp_path / "cache"
        operators.BAKE_JOB.start(lambda cb, cancelled: operators.bake_motion(req, progress=cb, cancel=cancelled))
        time.sleep(0.5)
        assert operators.DB_JOB.running and operators.BAKE_JOB.running
        t0 = time.perf_counter()
        kinect_synth_addon.unregister()
        registered = False
        assert time.perf_counter() - t0 < 10.0
        assert not operators.DB_JOB.running and not operators.BAKE_JOB.running
        assert "cancelled" in operators.DB_JOB.error and "cancelled" in operators.BAKE_JOB.error
        assert operators.DB_JOB.db is None and operators.BAKE_JOB.result is None
        assert pipeline.loaded_database([cmu], tmp_path / "cache") is None and not pipeline._DB_CACHE
    finally:
        if registered:
            kinect_synth_addon.unregister()


UNINSTALL = r"""
import json, sys
import bpy
zip_path = sys.argv[-1]
out = {}
bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
mod = "bl_ext.user_default.kinect_synth"
from bl_ext.user_default.kinect_synth.blender.prefs import cache_path, recordings_path
out["user_folder"] = bpy.utils.extension_path_user(mod)
rec = recordings_path(bpy.context)
rec.mkdir(parents=True, exist_ok=True)  # what Live's take writer does with its first sensor frame
take = rec / "KinectSynthLive_20250101-120000.csv"
take.write_text("time,HipCenter_x,HipCenter_y,HipCenter_z,HipCenter_c\n0.0,0,2,1,1\n")
out["take"] = str(take)
out["cache"] = str(cache_path(bpy.context))
repo = [i for i, r in enumerate(bpy.context.preferences.extensions.repos) if r.module == "user_default"][0]
out["uninstall"] = sorted(bpy.ops.extensions.package_uninstall(repo_index=repo, pkg_id="kinect_synth"))
out["take_kept"] = take.is_file()
print("RESULT " + json.dumps(out))
"""


def test_uninstall_keeps_the_live_recordings(built_zip, tmp_path):
    """Blender deletes an extension's user folder when it is uninstalled: the sensor takes Live records by default
    are the user's own and must not be in it (the database cache, which can be rebuilt, is), nor in a cache
    folder (~/.cache, which cleaners empty): they go in the user's data folder (XDG's on Linux)."""
    home, out = _run_in_profile(UNINSTALL, tmp_path, built_zip)
    assert out["uninstall"] == ["FINISHED"]
    assert out["cache"].startswith(out["user_folder"])
    assert not out["take"].startswith(out["user_folder"])
    assert Path(out["take"]).parent == home / ".local" / "share" / "kinect_synth" / "recordings"
    assert out["take_kept"]


# README, "Batch": the batch of an installed extension, without the repository's scripts/
BATCH_EXPR = "import sys; from bl_ext.user_default.kinect_synth.blender import batch; sys.exit(batch.run())"
AS_BLENDER_EXPR = r"""
import sys
import bpy
expr = sys.argv[1]
sys.argv = ["blender", "--background", "--factory-startup", "--python-expr", expr, "--"] + sys.argv[2:]
sys.path = [p for p in sys.path if p not in ("", ".")]
import bl_ext.user_default.kinect_synth as ext
print("MODULE " + ext.__file__, flush=True)
exec(compile(expr, "<string>", "exec"), {"__name__": "__main__"})
"""


def test_batch_from_the_installed_extension(built_zip, tmp_path):
    """An installed-only user has no scripts/batch_bake.py: the README's batch command runs the extension's own
    batch (its scipy from the extension's wheels, its cache in the extension's user folder)."""
    from conftest import require_data

    assert BATCH_EXPR in (ROOT / "README.md").read_text()
    take = require_data("kinect", "utkinect", "joints_s01_e01.txt")
    mocap = require_data("mocap", "cmu", "asfamc")
    home, _ = _run_in_profile(INSTALL, tmp_path, built_zip)
    script = tmp_path / "as_blender.py"
    script.write_text(AS_BLENDER_EXPR)
    out = tmp_path / "out" / "takes.blend"
    env = dict(os.environ, HOME=str(home))
    for var in ("BLENDER_USER_RESOURCES", "KINECT_SYNTH_CACHE", "KINECT_SYNTH_DATA"):
        env.pop(var, None)

    def batch(*args):
        r = subprocess.run([sys.executable, str(script), BATCH_EXPR, "--input", str(take), "--output", str(out),
                            *args], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
        return r.returncode, r.stdout + r.stderr

    code, log = batch()  # no --db, and no data folder: what to give, nothing from the repository
    assert code == 1 and ("the motion database could not be loaded: no motion database sources: give the "
                          "database's sources with --db") in log, log
    assert "scripts/" not in log and "KINECT_SYNTH_DATA" not in log and not out.exists(), log
    code, log = batch("--db", str(mocap), "--quality", "draft", "--action-name", "take_{name}")
    assert code == 0, log
    assert f"MODULE {home}" in log  # the installed copy, not the checkout
    assert "[1/1] joints_s01_e01.txt: Action 'take_joints_s01_e01', frames 1-2101, 119 curves" in log, log
    assert out.is_file()
    caches = [p for p in home.rglob("motiondb-*.npz")]
    assert len(caches) == 1 and ".user" in caches[0].parts, caches


BLAS = r"""
import ctypes, glob, json, os, sys
import bpy
mocap, cache = sys.argv[-2], sys.argv[-1]
bpy.ops.preferences.addon_enable(module="bl_ext.user_default.kinect_synth")  # installed by an earlier session
from bl_ext.user_default.kinect_synth.core.database import MotionDatabase
from bl_ext.user_default.kinect_synth.core.synthesis import Synthesizer
import scipy
import scipy.linalg.lapack  # the solve's dposv: scipy's own OpenBLAS

def threads():
    base = os.path.dirname(os.path.dirname(scipy.__file__))
    out = {}
    for path in glob.glob(os.path.join(base, "scipy.libs", "*openblas*")) + glob.glob(
            os.path.join(base, "scipy", ".dylibs", "*openblas*")):
        lib = ctypes.CDLL(path)  # the library scipy loaded (same file)
        for sym in ("openblas_get_num_threads", "scipy_openblas_get_num_threads64_"):
            if hasattr(lib, sym):
                out[os.path.basename(path)] = getattr(lib, sym)()
    return out

out = {"scipy": scipy.__file__, "before": threads()}
Synthesizer(MotionDatabase.load_or_build([mocap], cache=cache))  # what a bake or a live take makes first
out["after"] = threads()
print("RESULT " + json.dumps(out))
"""


def test_the_extensions_scipy_blas_gets_one_thread(built_zip, tmp_path):
    """In Blender numpy is Blender's and scipy the extension's wheel, in another folder: the solve's LAPACK
    (scipy's OpenBLAS) must be limited to one thread too (a bake took 2-4x longer on two cores without)."""
    from conftest import require_data

    mocap = require_data("mocap", "cmu", "asfamc")
    env_threads = {v: os.environ.pop(v, None) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    os.environ["OPENBLAS_NUM_THREADS"] = "2"  # as on any multi-core machine, where Blender sets nothing
    try:
        _run_in_profile(INSTALL, tmp_path, built_zip)
        home, out = _run_in_profile(BLAS, tmp_path, mocap, tmp_path / "cache")  # Blender started again
    finally:
        os.environ.pop("OPENBLAS_NUM_THREADS")
        os.environ.update({k: v for k, v in env_threads.items() if v is not None})
    assert out["scipy"].startswith(str(home))  # the bundled wheel, first on the path as in Blender
    assert out["before"] and set(out["before"].values()) == {2}, out
    assert set(out["after"].values()) == {1}, out
