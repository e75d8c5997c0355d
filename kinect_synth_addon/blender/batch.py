"""Bake recordings to Actions in a .blend, without the UI (``scripts/batch_bake.py`` in a checkout).

    blender --background --factory-startup --python-exit-code 1 --python scripts/batch_bake.py -- \\
        --input REC [REC ...] --output OUT.blend [--db SRC ...] [--rig RIG.blend] [--action-name NAME]
    python scripts/batch_bake.py --input ... --output OUT.blend      # with the bpy module
    blender --background --factory-startup --python-exit-code 1 --python-expr \\
        "import sys; from bl_ext.user_default.kinect_synth.blender import batch; sys.exit(batch.run())" -- ...
                                                                     # the installed extension only

Each input is a skeleton recording (any format the sources layer reads) or a
folder of them (subfolders too); a mocap clip (.bvh/.amc) stands in for a
performer (its control points by FK, ``--noise-cm`` adds sensor-like jitter) or, with
``--mode clip``, is baked as it is.  Recordings are synthesized over the
motion database (``--db`` sources, default the data folder's CMU + HDM05
clips; cached) and each becomes one Action (fake user; the 29 joints' rotations,
each in its bone's own rotation mode, and the root location: 119 F-curves on
the sample rig) on the rig: the sample rig unless
``--rig`` names a .blend holding an armature with the engine's joint names.

A bad input is reported by name and the others are still processed; the
.blend is saved with every good take, also when Ctrl-C or SIGTERM stops the
batch.  Exit code: 0 all good; 1 some input failed, nothing to save, the output
could not be saved, or a check before any work failed (--db, --db-cache, the
output, the rig or character); 2 a usage error (argparse); 128 + the signal
(130 Ctrl-C, 143 SIGTERM) when one stopped it.
"""

from __future__ import annotations

import argparse
import contextlib
from collections import Counter
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from ..core.cli import arg_type, clock_text, output_problem, script_args
from ..core.control import parse_joint_set
from ..core.database import collect_motion_files
from ..core.deps import require_scipy
from ..core.errors import KinectSynthError
from ..core.evaluation import SETTING_RULES
from ..core.synthesis import BAKE_QUALITIES, check_smooth_strength
from ..sources.recordings import detect_format
from . import bake, pipeline, rig
from .pipeline import MODES, is_mocap
from .prefs import cache_path, default_db_sources
from .retarget_bake import bake_retargeted, foot_locked, has_engine_bones, overridden_keys, plan_target
from .rig import bind_armature

FIXED_COST_GUESS = 1.0  # s a take costs whatever its length (mostly the performer's calibration): the fit's prior

# an installed extension has no data folder: without --db the batch says to give one
DB_HINT = "give the database's sources with --db: folders (or files) of .bvh/.amc clips"


def smooth_strength(text):
    """argparse type: a smoothing strength (0 < s <= 10)."""
    try:
        return check_smooth_strength(text)
    except KinectSynthError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def scene_fps(text):
    """argparse type: a scene frame rate (1-1000 frames a second)."""
    try:
        fps = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 1.0 <= fps <= 1000.0:  # NaN fails too
        raise argparse.ArgumentTypeError(f"{text}: a frame rate is between 1 and 1000 frames a second")
    return fps


def joint_set_arg(text):
    """argparse type of ``--joints``: auto, or a joint set :func:`core.control.parse_joint_set` reads."""
    if text != "auto":
        try:
            parse_joint_set(text)
        except KinectSynthError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    return text


class DatabaseUnavailable(Exception):
    """The motion database could not be loaded: no input that needs it can be baked."""


def check_database_args(sources, cache) -> None:
    """``--db`` names motion files or folders holding some, and ``--db-cache`` can be written (a folder,
    or a file where it has a suffix, as ``MotionDatabase.load_or_build`` reads it): checked before any work,
    not after the database is built."""
    if sources and not collect_motion_files(sources):  # a missing one: "database source X does not exist"
        raise KinectSynthError(f"--db {' '.join(map(str, sources))}: no motion files (.bvh, .amc) there")
    if cache is not None:
        problem = output_problem(cache, folder=cache.is_dir() or cache.suffix == "")
        if problem:
            raise KinectSynthError(f"--db-cache {cache}: {problem}")


def blend_output(path: Path) -> tuple[Path, str | None]:
    """The file ``--output`` names, as Blender's Save As names it: a name without the ``.blend`` suffix gets it
    (``takes`` is saved as ``takes.blend``), with a note for the log; None when it is as given.  A folder is
    left as it is, for :func:`check_output` to refuse.  The suffixes Blender opens as .blend files are kept."""
    if path.name.lower().endswith((".blend", ".ble", ".blend.gz")) or path.expanduser().is_dir():
        return path, None
    blend = path.with_name(path.name + ".blend")
    return blend, f"--output {path} has no .blend suffix: the takes are saved as {blend}"


def check_output(path: Path, target_rig: Path | None = None) -> None:
    """The .blend can be written where asked: checked before any work, so no bake is lost at the end.
    Not over the ``--target-rig`` file: the output links the character from it, and Blender cannot save
    over a library the file uses."""
    problem = output_problem(path)
    if problem:
        raise KinectSynthError(f"--output {path}: {problem}")
    if target_rig is not None and target_rig.expanduser().resolve() == path.expanduser().resolve():
        raise KinectSynthError(f"--output {path} is the --target-rig file: the takes link the character from it "
                               "and cannot be saved over it; write them to another .blend")


@contextlib.contextmanager
def load_blend(bpy, path: Path, what: str, link: bool):
    """``with bpy.data.libraries.load(...)`` of a .blend given on the command line, with a clear error."""
    if not path.is_file():
        raise KinectSynthError(f"{path}: {what} file does not exist")
    lib = bpy.data.libraries.load(str(path), link=link)
    try:
        data = lib.__enter__()
    except OSError as e:  # Blender opens the file here
        raise KinectSynthError(f"{path}: {what} file is not a .blend Blender can open ({e})") from None
    try:
        yield data
    except BaseException:
        if not lib.__exit__(*sys.exc_info()):
            raise
    else:
        lib.__exit__(None, None, None)


@contextlib.contextmanager
def interruptible():
    """While the takes are baked, Ctrl-C (SIGINT) and SIGTERM raise KeyboardInterrupt (its argument the
    signal) in this process, so the batch stops and saves the takes baked so far.  In Blender too, whose
    own handler only flags a break no script sees and kills Blender at the second Ctrl-C, every take lost.
    A forked child (the engine's second core) ends as it would without this handler."""
    main = os.getpid()

    def handler(signum, frame):
        if os.getpid() != main:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise KeyboardInterrupt(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)


PROGRESS_EVERY_S = 10.0  # a long take or database build says how far it is at most this often


def progress_lines(log, tag):
    """A ``progress(fraction, message)`` callback that logs ``tag: 40% message`` every
    :data:`PROGRESS_EVERY_S` seconds at most (a long take is not silent for minutes)."""
    last = [time.perf_counter()]

    def progress(frac, msg=""):
        now = time.perf_counter()
        if now - last[0] >= PROGRESS_EVERY_S:
            last[0] = now
            log(f"{tag}: {frac:.0%} {msg}".rstrip())

    return progress


def log_warnings(log, tag, warnings, most: int = 10) -> None:
    for w in warnings[:most]:
        log(f"{tag}: warning: {w}")
    if len(warnings) > most:
        log(f"{tag}: ... and {len(warnings) - most} more warning(s)")


def parse(argv):
    ap = argparse.ArgumentParser(prog="batch_bake.py", description="Bake recordings to Actions in a .blend.")
    ap.add_argument("--input", "-i", nargs="+", required=True, type=Path,
                    help="recordings or folders of them (searched through their subfolders)")
    ap.add_argument("--output", "-o", required=True, type=Path,
                    help="the .blend to write (a name without the .blend suffix gets it)")
    ap.add_argument("--db", nargs="+", type=Path, default=None,
                    help="motion database sources: .bvh/.amc files or folders (default: the data folder's CMU + HDM05 "
                         "clips, mocap/cmu/asfamc and mocap/hdm05)")
    ap.add_argument("--db-cache", type=Path, default=None, help="database cache file or folder (default: user cache)")
    ap.add_argument("--rig", type=Path, default=None, help="a .blend holding the target armature (default: sample rig)")
    ap.add_argument("--rig-object", default=None, help="armature object name in --rig (default: the first armature)")
    ap.add_argument("--action-name", default=None,
                    help="Action name; '{name}' is replaced by the input's name (default: the input's name); a "
                         "name without it is used as it is for one input, as NAME_<input's name> for several")
    ap.add_argument("--mode", choices=MODES, default="auto",
                    help="mocap inputs: synthesize from their control points (auto/synth) or bake them as is (clip)")
    ap.add_argument("--method", choices=("local", "lwr", "nn"), default="local")
    ap.add_argument("--joints", type=joint_set_arg, default="auto",
                    help="control joints: auto (all 20 for a recording, the paper's six for a mocap clip), "
                         "six, all, or a comma list of Kinect joints")
    ap.add_argument("--fps", type=scene_fps, default=30.0, help="scene frame rate; takes are resampled to it")
    ap.add_argument("--noise-cm", type=arg_type(SETTING_RULES["noise_cm"]), default=0.0,
                    help="stand-in performer: sensor noise (cm)")
    ap.add_argument("--frame-start", type=int, default=1, help="the first frame of every Action (default 1)")
    ap.add_argument("--no-smooth", action="store_true",
                    help="no zero-phase smoothing of the take (exactly the poses the live view would show)")
    ap.add_argument("--quality", choices=tuple(BAKE_QUALITIES), default="final",
                    help="final: the engine as measured (a posture pass, then the take forwards and backwards); "
                         "draft: one pass, forwards, the bake in about half the time, less accurate (previews)")
    ap.add_argument("--smooth-strength", type=smooth_strength, default=None, metavar="S",
                    help="how much per-frame wobble the smoothing removes: 1 the measured default, 2 smoother, "
                         "0.5 crisper")
    ap.add_argument("--foot-lock", action="store_true",
                    help="also bake each take with planted feet pinned (<name>_footlock; the raw take is kept)")
    ap.add_argument("--target-rig", type=Path, default=None,
                    help="retarget onto your own character: a .blend holding its armature (linked, with a library "
                         "override; keys go on its bones through a bone map)")
    ap.add_argument("--target-object", default=None, help="armature object name in --target-rig (default: the first)")
    ap.add_argument("--bone-map", default=None,
                    help="bone map preset (rigify, mixamo, unreal), a bone map .json, or auto (detect from bone names)")
    ap.add_argument("--root-motion", choices=("auto", "none", "ground"), default=None,
                    help="with --target-rig: 'ground' puts the ground-plane translation and heading on the rig's "
                         "root bone (game root motion), 'none' leaves it on the pelvis; auto: the bone map's "
                         "default (ground for the Unreal mannequin with its root bone)")
    ap.add_argument("--bake-onto", choices=("auto", "bones", "controls"), default=None,
                    help="with --target-rig: 'controls' keys a generated Rigify rig's FK controls (IK/FK switches "
                         "keyed to FK), 'bones' the mapped bones; auto: controls on a generated Rigify rig")
    args = ap.parse_args(argv)
    # options of one rig that mean nothing without it: said, not ignored (the take would go on the sample rig),
    # even given as their default value ("--bone-map auto": given, so meant for a character)
    for opt, value, needs in (("--rig-object", args.rig_object, "rig"),
                              ("--target-object", args.target_object, "target_rig"),
                              ("--bone-map", args.bone_map, "target_rig"),
                              ("--root-motion", args.root_motion, "target_rig"),
                              ("--bake-onto", args.bake_onto, "target_rig")):
        if value is not None and getattr(args, needs) is None:
            ap.error(f"{opt} needs --{needs.replace('_', '-')}")
    for name in ("bone_map", "root_motion", "bake_onto"):
        if getattr(args, name) is None:
            setattr(args, name, "auto")
    if args.no_smooth and args.smooth_strength is not None:  # one or the other: the strength would be ignored
        ap.error("--no-smooth and --smooth-strength: give one (--no-smooth: no smoothing at all; "
                 "--smooth-strength: how much of it)")
    if args.smooth_strength is None:
        args.smooth_strength = 1.0
    if args.rig is not None and args.target_rig is not None:
        ap.error("--rig and --target-rig: give one (--rig: an armature with the engine's joint names; "
                 "--target-rig: your character, keyed through a bone map)")
    return args


def load_target_rig(bpy, args):
    """Link the character's armature from --target-rig and make a library override to key."""
    with load_blend(bpy, args.target_rig, "target rig", link=True) as (src, dst):
        dst.objects = [n for n in src.objects if args.target_object in (None, n)]
    arms = [o for o in dst.objects if o is not None and o.type == "ARMATURE"]
    if not arms:
        raise KinectSynthError(f"{args.target_rig}: no armature"
                               f"{' named ' + args.target_object if args.target_object else ''}")
    bpy.context.scene.collection.objects.link(arms[0])
    return arms[0].override_create(remap_local_usages=True)


def _not_a_take(path: Path) -> str | None:
    """Why a file found in an input folder is no recording to bake, or None."""
    if path.stat().st_size == 0:
        return "an empty file"
    try:
        spec = detect_format(path)
    except KinectSynthError:
        spec = None
    if spec is None:
        return "not a recognised recording"
    if spec.load is None:  # an .oni: depth, no skeleton to bake
        return f"{spec.description}: no skeleton frames to bake"
    return None


def collect_inputs(paths, log):
    """Files to bake, each with the name the log shows it by: explicit files as given (shown by their
    name); in folders, searched recursively as ``--db`` folders are (hidden files and folders left out),
    the recognised recordings and mocap clips, shown by their path in the folder (``day2/take.txt``:
    two takes of one name in different folders are told apart); where two would still be shown alike,
    by their whole paths.  A file given twice is baked once."""
    out, seen = [], set()
    for p in paths:
        if p.is_dir():
            found = []
            for f in sorted(x for x in p.rglob("*") if x.is_file()):
                rel = f.relative_to(p)
                if any(part.startswith(".") for part in rel.parts):
                    continue
                if not is_mocap(f):
                    why = _not_a_take(f)
                    if why:
                        log(f"skipped {f}: {why}")
                        continue
                found.append((f, rel.as_posix()))
        else:
            found = [(p, p.name)]
        for f, shown in found:
            key = f.resolve()
            if key not in seen:
                seen.add(key)
                out.append((f, shown))
    counts = Counter(shown for _, shown in out)  # two inputs of one shown name: shown by their paths
    return [(f, str(f) if counts[shown] > 1 else shown) for f, shown in out]


def take_lengths(files) -> list:
    """How much work each input is, for the time-left estimate: its take's length in seconds, read cheaply
    (:func:`pipeline.take_seconds`: a BVH's header, a recording's first and last times; a take's work is its
    frames on the engine's 30 fps timeline, not its file's size: a 120 fps BVH is large and quick).  An input
    whose length cannot be read so is weighed by its size, at the seconds per byte of those whose length was
    read (by its size alone when none was)."""
    seconds = [pipeline.take_seconds(f) for f, _ in files]
    sizes = [f.stat().st_size if f.is_file() else 0 for f, _ in files]
    known = [(s, b) for s, b in zip(seconds, sizes) if s is not None]
    per_byte = sum(s for s, _ in known) / max(sum(b for _, b in known), 1) if known else 1.0
    return [s if s is not None else b * per_byte for s, b in zip(seconds, sizes)]


def time_left(done, lengths_left) -> float | None:
    """About how long the takes left will take, or None before any take is done.

    ``done``: ``(length s, time s)`` of each take baked; ``lengths_left``: the lengths of the takes left
    (:func:`take_lengths`).  A take's time is fitted as a fixed cost per take (the performer's calibration,
    about a second, whatever the take's length) plus a cost per second of take, ``a + b * length``, by least
    squares over the takes done.  The fit also leans on a fixed cost of :data:`FIXED_COST_GUESS` (at most half
    the quickest take's time) as much as on one take: one take done, or takes of about one length, cannot tell
    the two costs apart, and scaled by length alone, short takes made the long ones after them look far
    longer than they are.  Neither cost is below zero."""
    if not done:
        return None
    lengths = [float(n) for n, _ in done]
    times = [float(t) for _, t in done]
    prior = min(FIXED_COST_GUESS, 0.5 * min(times))
    # least squares of [1, L] (a, b) = t over the takes, plus the row [1, 0] (a, b) = prior: the normal equations
    n, sl, sll = len(done) + 1, sum(lengths), sum(x * x for x in lengths)
    st, slt = sum(times) + prior, sum(x * t for x, t in zip(lengths, times))
    det = n * sll - sl * sl  # > 0 but when every take done is of length 0 (the prior row makes it regular)
    a, b = ((st * sll - sl * slt) / det, (n * slt - sl * st) / det) if det > 0 else (0.0, -1.0)
    if b < 0:  # longer takes were quicker (noise), or no length to go by: the fixed cost alone
        a, b = st / n, 0.0
    elif a < 0:  # longer takes cost more than in proportion: the length alone
        a, b = 0.0, slt / sll
    return a * len(lengths_left) + b * sum(lengths_left)


def action_name_for(template, path: Path, n_inputs: int) -> str:
    if not template:
        return path.stem
    if "{name}" in template:
        return template.replace("{name}", path.stem)
    return template if n_inputs == 1 else f"{template}_{path.stem}"


def load_rig(bpy, args):
    if args.rig is None:
        return rig.build_rig(bpy.context)
    with load_blend(bpy, args.rig, "rig", link=False) as (src, dst):
        dst.objects = list(src.objects)
    arms = [o for o in dst.objects if o is not None and o.type == "ARMATURE"]
    if args.rig_object:
        arms = [o for o in arms if o.name == args.rig_object]
    if not arms:
        raise KinectSynthError(f"{args.rig}: no armature{' named ' + args.rig_object if args.rig_object else ''}")
    for o in dst.objects:
        if o is not None and o.name not in bpy.context.scene.collection.objects:
            bpy.context.scene.collection.objects.link(o)
    return arms[0]


def renamed(asked: str, got: str) -> str:
    """Why Blender named an Action ``got``, not ``asked``: a second Action of one name is "X.001" (two takes
    of one name in different folders); a name longer than Blender keeps (63 bytes before 5.0, 255 since) is
    cut short."""
    if got.startswith(asked):
        return f"another take is named {asked!r} already: this one is {got!r}"
    return f"the name {asked!r} is longer than Blender keeps: the Action is {got!r}"


def bake_input(f, args, db, obj, binding, plan, fps, n_inputs, progress=None):
    """One input's take, baked as an Action (and its foot-locked copy with ``--foot-lock``, locked on the
    character's own legs: ``plan`` is the target's, None for the Kinect Synth rig): the take, the (name,
    take) pairs asked for and their bake results."""
    motion = pipeline.take_from_file(f, mode=args.mode, db=db, joints=args.joints, method=args.method,
                                     noise_cm=args.noise_cm, smooth=not args.no_smooth,
                                     smooth_strength=args.smooth_strength, quality=args.quality,
                                     progress=progress)
    name = action_name_for(args.action_name, f, n_inputs)
    takes = [(name, motion)]
    if args.foot_lock:  # a cleaned take beside the raw one, locked on the character's own legs

        takes.append((name + "_footlock", foot_locked(obj, motion, plan)))
    results = []
    for take_name, take in takes:
        if binding is None:  # retarget onto the user's character

            results.append(bake_retargeted(obj, take, take_name, args.bone_map, args.frame_start, fps=fps,
                                           root_motion=args.root_motion, onto=args.bake_onto))
        else:
            results.append(bake.bake_motion(obj, take, take_name, args.frame_start, fps=fps, binding=binding))
    return motion, takes, results


def run(argv=None) -> int:
    def log(msg):
        print(msg, flush=True)

    try:
        args = parse(script_args(argv))
    except SystemExit as e:
        return 2 if e.code else 0

    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    fps = float(args.fps)
    scene.render.fps = max(1, int(round(fps)))
    scene.render.fps_base = scene.render.fps / fps
    args.output, note = blend_output(args.output)  # before the checks: they are of the file to be written
    if note:
        log(f"batch_bake: note: {note}")
    try:
        require_scipy()  # the engine's (macOS 11 on Apple Silicon has none that loads): said before any work
        check_output(args.output, args.target_rig)
        check_database_args(args.db, args.db_cache)
        if args.target_rig is not None:
            obj, binding = load_target_rig(bpy, args), None
            if has_engine_bones(obj) and args.bone_map in (None, "auto", "engine"):
                # the engine's or CMU BVH names (Blender's BVH import of a CMU file): keyed directly, as the
                # panel's Bake does and as --rig would, in the armature's own units
                binding, plan = bind_armature(obj), None
                log(f"target: {obj.name!r}: the engine's joint names (or CMU BVH names), keyed directly")
            else:
                # the bone map, root motion and keying checked once, before any take is solved
                plan = plan_target(obj, args.bone_map, args.root_motion, args.bake_onto)
                log("target: " + plan.describe(obj))
        else:
            obj = load_rig(bpy, args)
            binding, plan = bind_armature(obj), None
    except KinectSynthError as e:
        log(f"batch_bake: error: {e}")
        return 1
    # the same for every take (one armature): said before any work, and again with the summary at the end
    overridden = overridden_keys(obj, plan)
    if overridden:
        log(f"batch_bake: warning: on {obj.name!r}, {overridden}")
    files = collect_inputs(args.input, log)
    if not files:
        log("batch_bake: error: no recordings to bake in " + ", ".join(map(str, args.input)))
        return 1
    out = args.output.expanduser().resolve()
    backup = out.with_name(out.name + "1")  # where Blender keeps the file a save replaces (Save Versions 1)
    replaces = out.exists()
    if replaces:
        log(f"batch_bake: note: {args.output} exists: this batch's takes will replace it (they are not added to "
            f"it); the file there now will be kept as {backup.name}")

    db = None
    failed, baked, warned = [], [], []
    t_all = time.perf_counter()
    stopped, done = None, 0  # done: the inputs baked or failed
    lengths = take_lengths(files)  # what is left to do: the takes' lengths
    work = []  # each take baked: its length and the seconds spent baking it (no database load)
    with interruptible():
        try:
            for i, (f, shown) in enumerate(files, 1):
                tag = f"[{i}/{len(files)}] {shown}"
                t0 = time.perf_counter()
                try:
                    pipeline.check_input(f, args.mode)  # before the database: a wrong input is said at once
                    if db is None and not (args.mode == "clip" and pipeline.is_mocap(f)):
                        log("loading the motion database ...")
                        try:
                            db = pipeline.load_database(args.db or default_db_sources(DB_HINT),
                                                        args.db_cache or cache_path(bpy.context),
                                                        progress=progress_lines(log, "loading the motion database"))
                        except KinectSynthError as e:
                            raise DatabaseUnavailable(str(e)) from None
                        except Exception as e:  # e.g. a cache that cannot be written: the same for every take
                            raise DatabaseUnavailable(f"{type(e).__name__}: {e}") from None
                        log(f"database: {db.summary()}")
                        log_warnings(log, "database", db.meta.get("warnings", []))
                        t0 = time.perf_counter()  # the take's own time
                    motion, takes, results = bake_input(f, args, db, obj, binding, plan, fps, len(files),
                                                        progress_lines(log, tag))
                except DatabaseUnavailable as e:  # said once, not again for every take that needs it
                    failed += [(n, str(e)) for _, n in files[i - 1:]]
                    done = len(files)
                    log(f"batch_bake: error: the motion database could not be loaded: {e}; "
                        f"the {len(files) - i + 1} input(s) from [{i}/{len(files)}] {shown} on are not baked")
                    break
                except KinectSynthError as e:
                    failed.append((shown, str(e)))
                    done = i
                    log(f"{tag}: FAILED: {e}")
                    continue
                except Exception as e:  # a bug, not bad input: still go on with the other takes
                    failed.append((shown, f"{type(e).__name__}: {e}"))
                    done = i
                    log(f"{tag}: FAILED (internal error): {type(e).__name__}: {e}")
                    continue
                dt = time.perf_counter() - t0
                dur = motion.duration
                baked.extend(results)
                done = i
                res = results[-1]
                names = " and ".join(repr(r.action.name) for r in results)
                work.append((lengths[i - 1], dt))
                left = time_left(work, lengths[i:])  # a fixed cost per take plus one per second of take
                log(f"{tag}: Action {names}, frames {res.frame_start}-{res.frame_end}, "
                    f"{res.n_curves} curves, {dt:.2f} s ({dur / dt if dt > 0 else float('inf'):.1f}x real time); "
                    f"elapsed {clock_text(time.perf_counter() - t_all)}"
                    + (f", about {clock_text(left)} left" if i < len(files) and left is not None else ""))
                warnings = [renamed(take_name, r.action.name) for (take_name, _), r in zip(takes, results)
                            if r.action.name != take_name]
                warnings += motion.meta.get("warnings", [])
                if warnings:  # e.g. a bad frame: the take holds what came before it
                    warned.append(shown)
                    log_warnings(log, tag, warnings)
        except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: what is baked is saved, the rest is said
            stopped = signal.Signals(e.args[0] if e.args else signal.SIGINT)
            rest = f", from [{done + 1}/{len(files)}] {files[done][1]} on" if done < len(files) else ""
            log(f"batch_bake: interrupted ({stopped.name}): {len(files) - done} of {len(files)} input(s) not baked"
                + rest)

    unsaved = False
    if baked:
        scene.frame_start = min(r.frame_start for r in baked)
        scene.frame_end = max(r.frame_end for r in baked)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            bpy.ops.wm.save_as_mainfile(filepath=str(out), compress=True)
        except (OSError, RuntimeError) as e:  # e.g. the disk filled up during the batch: keep the takes elsewhere
            why = str(e).removeprefix("Error: ").strip()
            spare = Path(tempfile.gettempdir()) / f"{out.stem}-unsaved-{os.getpid()}.blend"
            bpy.ops.wm.save_as_mainfile(filepath=str(spare), compress=True)
            log(f"batch_bake: error: {args.output} could not be saved ({why}); the {len(baked)} Action(s) are "
                f"saved in {spare} instead")
            unsaved = True
        else:
            kept = f"; the file it replaced is kept as {backup.name}" if replaces and backup.is_file() else ""
            log(f"saved {args.output} with {len(baked)} Action(s) in {time.perf_counter() - t_all:.1f} s{kept}")
    else:
        log("batch_bake: nothing baked, no file written")
    if warned:
        log(f"batch_bake: {len(warned)} take(s) baked with warnings (see above): " + ", ".join(warned))
    if overridden and baked:
        log(f"batch_bake: warning: the {len(baked)} Action(s) on {obj.name!r} do not play as baked: {overridden}")
    if failed:
        log(f"batch_bake: {len(failed)} of {len(files)} input(s) failed: " + ", ".join(n for n, _ in failed))
    if stopped is not None:
        return 128 + int(stopped)  # as a shell reports a process its signal ended: 130 for Ctrl-C
    return 1 if failed or unsaved else 0

