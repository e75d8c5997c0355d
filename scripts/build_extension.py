"""Build the Kinect Synth Blender extension zip(s).

    python scripts/build_extension.py                      # one zip per platform in dist/
    python scripts/build_extension.py --platform linux-x64 # just one platform
    python scripts/build_extension.py --universal          # one zip holding every platform's wheels

Steps:
1. fetch the wheels the extension bundles into ./wheels (git-ignored; kept between runs):
   scipy 1.13.1 for CPython 3.11 per platform, straight from the package index
   (``pip download --only-binary=:all:``), and the OpenNI2 bindings ``openni`` 2.3.0,
   built from the index's pure-Python source release into a ``py3-none-any`` wheel with
   ``pip wheel``: the index's only wheel of it is tagged ``py2-none-any``, which Blender
   does not install on Python 3.  That wheel is downloaded too, to check that the built
   one holds the very same package files (``check_same_code``).  numpy is not bundled:
   Blender ships it.
2. stage the extension in build/extension/: the manifest (its ``platforms`` and
   ``wheels`` narrowed to the platforms asked for), the add-on package
   (``kinect_synth_addon/`` becomes the zip's root, so ``__init__.py`` sits beside the
   manifest) and the wheels;
3. run Blender's own ``blender_ext.py build`` (from the ``bpy`` module, or
   ``--blender BINARY`` to use ``blender --command extension``; ``--split-platforms``
   unless ``--universal``), then ``blender_ext.py validate`` on every zip;
4. check every zip's wheels against its platforms (``check_zip``): Blender's validate
   reads the manifest only, it does not look at the wheels a zip holds.

Prints one line per produced zip; exit code 1 with a message on failure.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "kinect_synth_addon"
MANIFEST = ROOT / "blender_manifest.toml"

SCIPY = "scipy==1.13.1"
OPENNI = "openni==2.3.0"
OPENNI_WHEEL = "openni-2.3.0-py3-none-any.whl"
OPENNI_INDEX_WHEEL = "openni-2.3.0-py2-none-any.whl"  # the index's own build, only for the check

# Blender platform -> (pip --platform tag, wheel file name pip produces).  No scipy release for CPython 3.11
# has an arm64 wheel older than macOS 12 (pip finds none for macosx_11_0_arm64): the README says so.
SCIPY_WHEELS = {
    "linux-x64": ("manylinux_2_17_x86_64", "scipy-1.13.1-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl"),
    "windows-x64": ("win_amd64", "scipy-1.13.1-cp311-cp311-win_amd64.whl"),
    "macos-arm64": ("macosx_12_0_arm64", "scipy-1.13.1-cp311-cp311-macosx_12_0_arm64.whl"),
    "macos-x64": ("macosx_10_9_x86_64", "scipy-1.13.1-cp311-cp311-macosx_10_9_x86_64.whl"),
}
PLATFORMS = tuple(SCIPY_WHEELS)


class BuildError(Exception):
    pass


def _run(cmd, what):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if r.returncode != 0:
        raise BuildError(f"{what} failed (exit {r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return r.stdout


def fetch_wheels(platforms, wheels_dir: Path, log=print) -> list[Path]:
    """Make sure the wheels for ``platforms`` are in ``wheels_dir``; returns their paths."""
    wheels_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for plat in platforms:
        tag, name = SCIPY_WHEELS[plat]
        path = wheels_dir / name
        if not path.is_file():
            log(f"downloading {SCIPY} for {plat} ...")
            _run([sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--no-deps",
                  "--python-version", "3.11", "--implementation", "cp", "--platform", tag, SCIPY,
                  "-d", wheels_dir], f"pip download {SCIPY} ({plat})")
            if not path.is_file():
                raise BuildError(f"pip did not produce {path}")
        out.append(path)
    path = wheels_dir / OPENNI_WHEEL
    if not path.is_file():
        log(f"building the {OPENNI} wheel from its source release ...")
        _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", OPENNI, "-w", wheels_dir],
             f"pip wheel {OPENNI}")
        if not path.is_file():
            raise BuildError(f"pip did not produce {path}")
    index = wheels_dir / OPENNI_INDEX_WHEEL
    if not index.is_file():
        log(f"downloading the index's own {OPENNI} wheel (py2-none-any) to compare ...")
        _run([sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--no-deps",
              "--python-version", "2.7", "--implementation", "py", OPENNI, "-d", wheels_dir],
             f"pip download {OPENNI} (py2-none-any)")
        if not index.is_file():
            raise BuildError(f"pip did not produce {index}")
    check_same_code(path, index)
    out.insert(0, path)
    return out


def check_same_code(built: Path, index: Path) -> None:
    """Raise BuildError unless the two wheels hold the same files with the same bytes, their ``.dist-info``
    (the tag, the generator, the record) aside."""
    def files(whl):
        with zipfile.ZipFile(whl) as zf:
            return {n: zf.read(n) for n in zf.namelist() if not n.endswith("/") and ".dist-info/" not in n}

    a, b = files(built), files(index)
    if a != b:
        differ = sorted(n for n in set(a) | set(b) if a.get(n) != b.get(n))
        raise BuildError(f"{built.name} is not the code of the index's {index.name}: {', '.join(differ)} differ")


def _toml_list(values) -> str:
    return "[\n" + "".join(f'  "{v}",\n' for v in values) + "]"


def staged_manifest(text: str, platforms, wheel_names) -> str:
    """The manifest with ``platforms`` and ``wheels`` replaced by the ones being built."""
    for key, values in (("platforms", list(platforms)), ("wheels", [f"./wheels/{w}" for w in wheel_names])):
        pat = re.compile(rf"^{key}\s*=\s*\[.*?\]", re.S | re.M)
        if not pat.search(text):
            raise BuildError(f"{MANIFEST}: no '{key} = [...]' entry to fill in")
        text = pat.sub(lambda m: f"{key} = {_toml_list(values)}", text, count=1)
    return text


def stage(stage_dir: Path, platforms, wheels) -> Path:
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    shutil.copytree(PACKAGE, stage_dir, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".*"))
    (stage_dir / "wheels").mkdir()
    for w in wheels:
        shutil.copy2(w, stage_dir / "wheels" / w.name)
    text = staged_manifest(MANIFEST.read_text(encoding="utf-8"), platforms, [w.name for w in wheels])
    (stage_dir / "blender_manifest.toml").write_text(text, encoding="utf-8")
    return stage_dir


def blender_ext_command(blender: str | None) -> list[str]:
    """How to call Blender's extension tool: the binary, or blender_ext.py from the bpy module."""
    if blender:
        return [blender, "--factory-startup", "--command", "extension"]
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        raise BuildError("neither --blender nor the bpy module is available to run Blender's extension builder")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError(f"blender_ext.py not found under {Path(spec.origin).parent}")
    return [sys.executable, str(found[-1])]


def build(platforms=PLATFORMS, output_dir: Path = ROOT / "dist", universal: bool = False,
          blender: str | None = None, wheels_dir: Path = ROOT / "wheels", log=print) -> list[Path]:
    """Build and validate; returns the zip paths."""
    platforms = list(platforms)
    for p in platforms:
        if p not in SCIPY_WHEELS:
            raise BuildError(f"unknown platform {p!r}; known: {', '.join(PLATFORMS)}")
    wheels = fetch_wheels(platforms, wheels_dir, log)
    src = stage(ROOT / "build" / "extension", platforms, wheels)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    tool = blender_ext_command(blender)
    import tomllib

    m = tomllib.loads((src / "blender_manifest.toml").read_text(encoding="utf-8"))
    stem = f"{m['id']}-{m['version']}"
    if universal:
        zips = [output_dir / f"{stem}.zip"]
        cmd = tool + ["build", "--source-dir", src, "--output-filepath", zips[0]]
    else:
        zips = [output_dir / f"{stem}-{p.replace('-', '_')}.zip" for p in platforms]
        cmd = tool + ["build", "--source-dir", src, "--output-dir", output_dir, "--split-platforms"]
    for z in zips:
        z.unlink(missing_ok=True)
    log(_run(cmd, "blender_ext build").strip())
    missing = [z.name for z in zips if not z.is_file()]
    if missing:
        raise BuildError(f"blender_ext build did not produce {', '.join(missing)} in {output_dir}")
    for z, p in zip(zips, [platforms] if universal else [[p] for p in platforms]):
        _run(tool + ["validate", z], f"blender_ext validate {z.name}")
        check_zip(z, p)
    return zips


def wheel_platforms(wheel_name: str) -> set[str]:
    """The Blender platforms a wheel file name's platform tag is for (every one for ``any``; none for an
    architecture Blender has no platform for, such as ``win32``)."""
    out = set()
    for tag in wheel_name[:-len(".whl")].split("-")[-1].split("."):
        if tag == "any":
            return set(PLATFORMS)
        system = ("windows" if tag.startswith("win") else "macos" if tag.startswith("macosx")
                  else "linux" if tag.startswith(("manylinux", "musllinux", "linux")) else tag)
        for arch, suffixes in (("x64", ("_x86_64", "_amd64", "_universal2")),
                               ("arm64", ("_arm64", "_aarch64", "_universal2"))):
            if tag.endswith(suffixes):
                out.add(f"{system}-{arch}")
    return out


def zip_manifest(zip_path: Path) -> dict:
    """A zip's manifest as Blender reads it: ``[build.generated]`` (``--split-platforms``) replaces
    ``platforms`` and ``wheels``."""
    import tomllib

    m = tomllib.loads(zipfile.ZipFile(zip_path).read("blender_manifest.toml").decode("utf-8"))
    m.update(m.get("build", {}).get("generated", {}))
    return m


def check_zip(zip_path: Path, platforms) -> None:
    """Raise BuildError unless the zip is for exactly ``platforms`` and holds the wheels it lists, each for one
    of them, with one CPython 3.11 scipy wheel for every platform."""
    platforms = sorted(platforms)
    m = zip_manifest(zip_path)
    name = Path(zip_path).name
    if sorted(m.get("platforms", [])) != platforms:
        raise BuildError(f"{name}: for {m.get('platforms')}, not {platforms}")
    held = sorted(n[len("wheels/"):] for n in zipfile.ZipFile(zip_path).namelist()
                  if n.startswith("wheels/") and n.endswith(".whl"))
    listed = sorted(w.rpartition("/")[2] for w in m.get("wheels", []))
    if held != listed:
        raise BuildError(f"{name}: holds the wheels {held}, its manifest lists {listed}")
    for w in held:
        if not wheel_platforms(w) & set(platforms):
            raise BuildError(f"{name}: {w} is for {sorted(wheel_platforms(w))}, not for {platforms}")
    for p in platforms:
        scipy = [w for w in held if w.startswith("scipy-") and "-cp311-cp311-" in w and p in wheel_platforms(w)]
        if len(scipy) != 1:
            raise BuildError(f"{name}: {len(scipy)} CPython 3.11 scipy wheels for {p} ({scipy}), not one")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--platform", action="append", choices=PLATFORMS,
                    help="platform to build for (repeatable; default: all)")
    ap.add_argument("--universal", action="store_true", help="one zip for every platform instead of one per platform")
    ap.add_argument("--output-dir", type=Path, default=ROOT / "dist")
    ap.add_argument("--wheels-dir", type=Path, default=ROOT / "wheels")
    ap.add_argument("--blender", help="a Blender binary to build with (default: the bpy module's blender_ext.py)")
    args = ap.parse_args(argv)
    try:
        zips = build(args.platform or PLATFORMS, args.output_dir, args.universal, args.blender, args.wheels_dir)
    except BuildError as e:
        print(f"build_extension: error: {e}", file=sys.stderr)
        return 1
    for z in zips:
        print(f"built and validated {z} ({z.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
