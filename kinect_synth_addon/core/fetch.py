"""Download the default motion database from the official sources.

A user's machine has no ``shared/data`` folder: this module fetches the
default set of CMU ASF/AMC trials (and, on request, HDM05 cut clips) into the
same layout (``mocap/cmu/asfamc/35_01.amc``, ``mocap/hdm05/...``), so
:func:`~kinect_synth_addon.core.paths.data_dir` works the same either way.

Downloads go to ``NAME.part``, resume with an HTTP ``Range`` request when the
server honours it (and start over when it does not), are verified (size and
sha256 when the manifest pins them, a format check always) and are renamed
into place only when complete, so an interrupted run leaves a usable partial
set. A lock file beside the data records the sha256 of every file fetched so
later runs can tell a damaged file from a good one.

Standard library only (``urllib``): it runs inside Blender's Python too.
"""

from __future__ import annotations

import fnmatch
import hashlib
import http.client
import json
import os
import re
import shutil
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from .checks import Number, Whole, shown
from .errors import KinectSynthError
from .paths import data_dir

# --------------------------------------------------------------------- manifest

#: Official base URL of each source; override per source for mirrors and tests.
SOURCES = {
    "cmu": "http://mocap.cs.cmu.edu",
    "hdm05": "http://resources.mpi-inf.mpg.de/HDM05",
}
DEFAULT_SOURCES = ("cmu",)

#: The default CMU set: trial -> description (from CMU's trial index; all 120 fps).
#: Walking (straight, turns, speeds), running, jumping, plus the everyday and
#: sports motions the Kinect action sets contain (wave, punch, kick, throw,
#: sit down / stand up, pick up, squat, balance).
CMU_TRIALS = {
    "02_01": "walk", "02_02": "walk", "02_03": "run/jog", "02_04": "jump, balance",
    "02_05": "punch/strike",
    "07_01": "walk", "07_04": "slow walk", "07_12": "brisk walk",
    "08_01": "walk", "08_02": "walk", "08_07": "walk, exaggerated stride",
    "09_01": "run", "09_02": "run", "09_03": "run",
    "09_12": "navigate - walk forward, backward, sideways",
    "13_01": "sit on high stool, stand up", "13_11": "forward jump", "13_17": "boxing",
    "13_26": "direct traffic, wave",
    "13_29": "jumping jacks, side twists, bend over, squats",
    "16_01": "jump", "16_05": "forward jump", "16_11": "walk, veer left",
    "16_13": "walk, veer right", "16_15": "walk", "16_17": "walk, 90-degree left turn",
    "16_35": "run/jog", "16_37": "run/jog, veer left", "16_55": "run",
    "35_01": "walk", "35_02": "walk", "35_03": "walk", "35_17": "run/jog",
    "35_18": "run/jog", "35_19": "run/jog", "35_27": "navigate around obstacles",
    "49_01": "walk", "49_02": "jump up and down, hop on one foot", "49_04": "run, leap",
    "49_18": "balance on one leg, outstretched arms",
    "49_19": "balance on one leg, outstretched arms",
    "49_20": "balance on one leg, outstretched arms",
    "86_01": "jumps kicks and punches",
    "86_02": "walk, squats, run, stretch, jumps, punches, and drinking",
    "86_08": "walking, squats, stretching, kicking, and punching",
    "111_09": "Get up from chair", "111_17": "Pick up", "111_19": "Punch Kick",
    "111_33": "Throwing", "111_37": "Wave",
    "118_01": "Jump", "118_02": "Jump", "118_03": "Jump",
    "127_03": "Run", "127_04": "Walk to Run", "127_07": "Run", "127_21": "Run Jump Stop Run",
    "143_12": "Walk And Pick up Toolbox", "143_18": "Sit Down And Get Up",
    "143_22": "Catch And Throw Football", "143_23": "Punching", "143_24": "Kicking",
    "143_25": "Waving",
}

#: (size, sha256) of files whose official bytes are known (checked against
#: byte-for-byte copies of the site's files).  Others are verified by format
#: and recorded in the lock file on first download.
PINNED = {
    "mocap/cmu/asfamc/35.asf":
        (7261, "2a8e2eda3c0d7d828566b2a9a8ab36b2b8b3864110574e8b73c8f069fded416c"),
    "mocap/cmu/asfamc/35_01.amc":
        (286988, "0743f4ea48e7e199cd56b2810b5ce81f8ede08d32ff79aa4e363c44cc4fe33aa"),
    "mocap/cmu/asfamc/49.asf":
        (7256, "2496dbef32b4e2e736699c4ea528499d3c8a1d31012974c68ae23d4a787584cb"),
    "mocap/cmu/asfamc/49_18.amc":
        (882218, "92270c489224b4b16b8de8d2f167ba0a6025312759d46ad60eef5dff7f0b4e10"),
    "mocap/cmu/asfamc/49_19.amc":
        (766938, "d0b1e62eda3b4ba61e2fcf78864ca44dccc599bcb5fba089374bb334c78b0010"),
    "mocap/cmu/asfamc/49_20.amc":
        (720013, "6558836baed3f4d0904c7c36fe85a6bda07dd6f436de74bcc6402559e284f505"),
}

#: HDM05 "cut" clips (one repetition of one motion class per file).  The ASFs
#: are at ``asf/HDM_<actor>.asf``; the cut AMCs come only as one archive,
#: ``cuts/HDM05_cut_amc.zip``, from which the chosen classes are extracted.
#: The archive URL follows the site's layout (``cuts/HDM05_cut_c3d.zip`` is its
#: C3D twin) but could not be checked from here: if it fails, download the
#: archive by hand to ``<data>/.downloads/HDM05_cut_amc.zip`` and run again; a
#: present archive is checked and extracted, not downloaded.
HDM05_ACTORS = ("bd", "bk", "dg", "mm")
HDM05_CLASSES = (
    "depositFloorR", "elbowToKnee1RepsLelbowStart", "grabHighR", "hopBothLegs1hops",
    "jogLeftCircle4StepsRstart", "kickLFront1Reps", "lieDownFloor",
    "rotateArmsBothBackward1Reps", "sneak2StepsLStart", "squat1Reps", "throwBasketball",
)
HDM05_ARCHIVE = "cuts/HDM05_cut_amc.zip"

LOCK_NAME = "fetch-lock.json"
DOWNLOADS = ".downloads"  # archives, under the destination
USER_AGENT = "kinect-synth-fetch/1"
CHUNK = 64 * 1024

#: What the download settings may be (scripts/fetch_data.py checks its arguments by them too).
SETTING_RULES = {"retries": Whole(0, 100), "timeout": Number(0, above=True), "backoff": Number(0)}


def check_settings(**settings) -> None:
    """A KinectSynthError for the first of ``settings`` (:data:`SETTING_RULES`) out of its range."""
    for name, value in settings.items():
        rule = SETTING_RULES[name]
        if rule.accept(value) is None:
            raise KinectSynthError(f"{name} {shown(value)}: must be {rule.wants}")


@dataclass(frozen=True)
class Entry:
    """One file to fetch: where it comes from and where it goes."""

    source: str                  # key of SOURCES
    path: str                    # URL path under the source's base URL
    dest: str                    # "/"-separated path under the data folder
    kind: str                    # "asf" | "amc" | "zip"
    size: int | None = None      # expected bytes, when known
    sha256: str | None = None    # expected digest, when known
    needs: tuple[str, ...] = ()  # dest paths this file is useless without (its ASF)
    description: str = ""
    members: str | None = None   # zip: regex a member's base name must match
    extract_to: str | None = None  # zip: folder (under the data folder) for members

    @property
    def name(self) -> str:
        return self.dest.rsplit("/", 1)[-1]


def _pinned(dest: str) -> dict:
    size, sha = PINNED.get(dest, (None, None))
    return {"size": size, "sha256": sha}


def cmu_entries(trials: Iterable[str] | None = None) -> list[Entry]:
    """ASF per subject, then AMC per trial (``subjects/35/35_01.amc``)."""
    trials = list(CMU_TRIALS if trials is None else trials)
    out: list[Entry] = []
    seen: set[str] = set()
    for trial in trials:
        subject = trial.split("_")[0]
        asf = f"mocap/cmu/asfamc/{subject}.asf"
        if asf not in seen:
            seen.add(asf)
            out.append(Entry("cmu", f"subjects/{subject}/{subject}.asf", asf, "asf",
                             description=f"CMU subject {subject} skeleton", **_pinned(asf)))
        amc = f"mocap/cmu/asfamc/{trial}.amc"
        out.append(Entry("cmu", f"subjects/{subject}/{trial}.amc", amc, "amc", needs=(asf,),
                         description=CMU_TRIALS.get(trial, ""), **_pinned(amc)))
    return out


def hdm05_entries(actors=HDM05_ACTORS, classes=HDM05_CLASSES) -> list[Entry]:
    """The actors' ASFs plus the cut archive, filtered to ``classes``."""
    out = [Entry("hdm05", f"asf/HDM_{a}.asf", f"mocap/hdm05/HDM_{a}.asf", "asf",
                 description=f"HDM05 actor {a} skeleton") for a in actors]
    pattern = (r"HDM_(%s)_(%s)_\d+_120\.amc" %
               ("|".join(map(re.escape, actors)), "|".join(map(re.escape, classes))))
    out.append(Entry("hdm05", HDM05_ARCHIVE, f"{DOWNLOADS}/HDM05_cut_amc.zip", "zip",
                     needs=tuple(e.dest for e in out), members=pattern,
                     extract_to="mocap/hdm05",
                     description=f"HDM05 cut AMCs: {len(classes)} classes, actors "
                                 + ", ".join(actors)))
    return out


def default_manifest(sources: Iterable[str] = DEFAULT_SOURCES) -> list[Entry]:
    builders = {"cmu": cmu_entries, "hdm05": hdm05_entries}
    out: list[Entry] = []
    for source in sources:
        if source not in builders:
            raise KinectSynthError(f"unknown source {source!r}: choose from {', '.join(builders)}")
        out += builders[source]()
    return out


def select(entries: list[Entry], patterns: Iterable[str]) -> list[Entry]:
    """Entries whose file name or stem matches a glob (``35_01``, ``49_*``,
    ``*.asf``), plus the files they need.  No patterns: everything."""
    patterns = [p for pat in patterns for p in pat.split(",") if p]
    if not patterns:
        return list(entries)

    def hit(e: Entry) -> bool:
        stem = e.name.rsplit(".", 1)[0]
        return any(fnmatch.fnmatch(e.name, p) or fnmatch.fnmatch(stem, p) for p in patterns)

    wanted = {e.dest for e in entries if hit(e)}
    if not wanted:
        raise KinectSynthError(f"--only {','.join(patterns)} matches nothing in the manifest")
    wanted |= {n for e in entries if e.dest in wanted for n in e.needs}
    return [e for e in entries if e.dest in wanted]


def base_urls(overrides: dict[str, str] | None = None) -> dict[str, str]:
    """SOURCES with overrides; key ``"*"`` overrides every source.  Each must be an http(s) URL."""
    bases = dict(SOURCES)
    overrides = dict(overrides or {})
    for key, url in overrides.items():
        if key != "*" and key not in SOURCES:
            raise KinectSynthError(f"unknown source {key!r} in base URL: "
                                   f"choose from {', '.join(SOURCES)} (or give the URL alone, for every source)")
        _check_url(url, key)
    if "*" in overrides:
        every = overrides.pop("*")
        bases = dict.fromkeys(bases, every)
    bases.update(overrides)
    return bases


def parse_base_urls(items: Iterable[str]) -> dict[str, str]:
    """``--base-url`` values (``URL`` for every source, ``SOURCE=URL`` for one) as :func:`base_urls`
    overrides, checked: a ``NAME=`` prefix that is no source is refused, not taken for a URL."""
    out = {}
    for item in items:
        key, sep, url = str(item).partition("=")
        if sep and re.fullmatch(r"[A-Za-z][\w-]*", key):  # a URL's own "=" comes after its "://"
            out[key] = url
        else:
            out["*"] = item
    base_urls(out)
    return out


def _check_url(url, key: str) -> None:
    parts = urllib.parse.urlsplit(str(url))
    if parts.scheme not in ("http", "https") or not parts.netloc:
        what = "base URL" if key == "*" else f"base URL of {key}"
        raise KinectSynthError(f"{what} {url!r}: give an http:// or https:// URL (e.g. http://mirror/cmu)")


def url_for(entry: Entry, bases: dict[str, str]) -> str:
    return bases[entry.source].rstrip("/") + "/" + entry.path


# ----------------------------------------------------------------------- errors


class FetchError(KinectSynthError):
    """A download that failed or produced a bad file; names URL and file."""

    def __init__(self, message: str, url: str | None = None, path=None):
        self.url = url
        self.path = os.fspath(path) if path is not None else None
        super().__init__(message)


class ChecksumError(FetchError):
    """A file whose size, sha256 or format is not what it should be."""


# ------------------------------------------------------------------ verification


def sha256_of(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def format_problem(path, kind: str) -> str | None:
    """Why ``path`` is not a plausible ``kind`` file, or None if it looks right.

    Catches the usual bad downloads: an HTML error page, a truncated or
    wrong file.  Not a parser; the engine's loaders do the real checking.
    """
    path = Path(path)
    if kind == "zip":
        return None if zipfile.is_zipfile(path) else "not a zip archive"
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    lines = [ln.strip() for ln in head.splitlines() if ln.strip()]
    if not lines:
        return "file is empty"
    if lines[0].startswith(b"<"):
        return "looks like an HTML page, not motion data (an error page from the server?)"
    if kind == "asf":
        if not (lines[0].startswith(b"#") or lines[0].lower().startswith(b":version")):
            return "not an ASF file (no '#' or ':version' header)"
        if b":bonedata" not in head.lower():
            return "not an ASF file (no ':bonedata' section)"
        return None
    if kind == "amc":
        body = [ln for ln in lines if not ln.startswith((b"#", b":"))]
        headers = [ln for ln in lines if ln.startswith(b":")]
        if not body or not body[0].isdigit():
            return "not an AMC file (no frame number after the header)"
        if headers and not any(h.upper() in (b":DEGREES", b":RADIANS") for h in headers):
            return "not an AMC file (no :DEGREES or :RADIANS line)"
        if len(body) < 2 or not body[1].lower().startswith(b"root"):
            return "not an AMC file (frame does not start with the root)"
        return None
    return None


def _verify(path: Path, kind: str, size, sha256, url) -> str:
    """sha256 of ``path`` after checking size, digest and format."""
    actual = path.stat().st_size
    if size is not None and actual != size:
        raise ChecksumError(f"{path.name}: {actual} bytes, expected {size} (from {url})", url, path)
    digest = sha256_of(path)
    if sha256 is not None and digest != sha256:
        raise ChecksumError(f"{path.name}: sha256 {digest} does not match the expected "
                            f"{sha256} (from {url})", url, path)
    problem = format_problem(path, kind)
    if problem:
        raise ChecksumError(f"{path.name}: {problem} (from {url})", url, path)
    return digest


# --------------------------------------------------------------------- download


class _Short(Exception):
    """The connection ended before the announced length."""


_RETRYABLE = (urllib.error.URLError, ConnectionError, TimeoutError,
              http.client.HTTPException, _Short)


def _transfer(url: str, part: Path, timeout: float, on_bytes) -> None:
    """One request: append to ``part`` from where it ends, or start over."""
    have = part.stat().st_size if part.exists() else 0
    request = urllib.request.Request(url, headers={"User-Agent": USER_AGENT})
    if have:
        request.add_header("Range", f"bytes={have}-")
    try:
        response = urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as e:
        if e.code == 416 and have:  # nothing past our end: the part is bad or complete
            part.unlink()
            return _transfer(url, part, timeout, on_bytes)
        raise
    with response:
        length = response.headers.get("Content-Length")
        length = int(length) if length and length.isdigit() else None
        start = 0
        if have and response.status == 206:
            m = re.match(r"bytes (\d+)-\d+/(\d+|\*)", response.headers.get("Content-Range", ""))
            start = int(m.group(1)) if m else -1
            if not 0 <= start <= have:
                part.unlink()
                raise _Short("server answered a different range; starting over")
        total = start + length if length is not None else None
        with open(part, "r+b" if start else "wb") as f:
            f.truncate(start)
            f.seek(start)
            done = start
            on_bytes(done, total)
            while True:
                chunk = response.read(CHUNK)
                if not chunk:
                    break
                f.write(chunk)
                done += len(chunk)
                on_bytes(done, total)
        if total is not None and done < total:
            raise _Short(f"connection closed after {done} of {total} bytes")


def download(url: str, target, *, kind: str, size: int | None = None,
             sha256: str | None = None, retries: int = 3, backoff: float = 1.0,
             timeout: float = 30.0, on_bytes: Callable[[int, int | None], None] | None = None
             ) -> str:
    """Fetch ``url`` to ``target`` through ``target.part``; returns its sha256.

    Network errors and short reads are retried ``retries`` times (waiting
    ``backoff``, then twice as long, ...), resuming the partial file.  HTTP
    4xx errors are not retried.  A file that fails verification is deleted.
    """
    check_settings(retries=retries, timeout=timeout, backoff=backoff)
    target = Path(target)
    part = target.with_name(target.name + ".part")
    on_bytes = on_bytes or (lambda done, total: None)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FetchError(f"cannot create {target.parent}: {e.strerror}", url, target) from None
    last = ""
    for attempt in range(retries + 1):
        if attempt:
            time.sleep(backoff * 2 ** (attempt - 1))
        try:
            _transfer(url, part, timeout, on_bytes)
            break
        except urllib.error.HTTPError as e:
            if 400 <= e.code < 500 and e.code not in (408, 429):
                raise FetchError(f"{url}: HTTP {e.code} {e.reason} (for {target.name})",
                                 url, target) from None
            last = f"HTTP {e.code} {e.reason}"
        except _RETRYABLE as e:
            last = str(getattr(e, "reason", None) or e) or type(e).__name__
        except OSError as e:
            raise FetchError(f"{target.name}: cannot write {part}: {e.strerror or e}",
                             url, target) from None
    else:
        kept = (f"; {part.name} ({part.stat().st_size} bytes) is kept and the next run "
                f"resumes it") if part.exists() and part.stat().st_size else ""
        raise FetchError(f"{url}: download of {target.name} failed after {retries + 1} "
                         f"attempt(s): {last}{kept}", url, target)
    try:
        digest = _verify(part, kind, size, sha256, url)
    except ChecksumError:
        part.unlink()
        raise
    os.replace(part, target)
    return digest


# --------------------------------------------------------------------- lock file


def load_lock(path) -> dict:
    path = Path(path)
    _check_lock_path(path)
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return dict(data["files"])
    except OSError as e:
        raise KinectSynthError(f"{path}: cannot read the lock file ({e.strerror or e})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise KinectSynthError(f"{path}: not a fetch lock file ({e}); delete it to start afresh")


def _check_lock_path(path: Path) -> None:
    if path.is_dir():
        raise KinectSynthError(f"lock file {path} is a folder: give a file (e.g. {path / LOCK_NAME})")


def save_lock(path, files: dict) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"version": 1, "files": dict(sorted(files.items()))}, indent=1)
                   + "\n", encoding="utf-8")
    os.replace(tmp, path)


# ------------------------------------------------------------------------ driver


@dataclass
class Progress:
    """What the driver reports: ``state`` is start, bytes, done, present or
    failed; ``index`` of ``count`` is 1-based."""

    index: int
    count: int
    entry: Entry
    state: str
    done: int = 0
    total: int | None = None
    message: str = ""


@dataclass
class FetchReport:
    dest: Path
    fetched: list[str] = field(default_factory=list)   # dest paths downloaded now
    present: list[str] = field(default_factory=list)   # already there and verified
    failed: list[tuple[str, FetchError]] = field(default_factory=list)
    planned: list[tuple[Entry, str, str]] = field(default_factory=list)  # dry run
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed

    def raise_on_failure(self) -> None:
        if self.failed:
            lines = "\n".join(f"  {err}" for _, err in self.failed)
            raise FetchError(f"{len(self.failed)} file(s) failed:\n{lines}")


def _status(entry: Entry, dest: Path) -> str:
    target = dest / entry.dest
    part = target.with_name(target.name + ".part")
    if target.exists():
        return "present"
    if part.exists():
        return f"partial ({part.stat().st_size} bytes, will resume)"
    return "missing"


def fetch(entries: list[Entry], dest=None, *, bases: dict[str, str] | None = None,
          progress: Callable[[Progress], None] | None = None, lock_path=None,
          dry_run: bool = False, refetch: bool = False, retries: int = 3,
          backoff: float = 1.0, timeout: float = 30.0) -> FetchReport:
    """Fetch every entry into ``dest`` (default: the data folder).

    Keeps going after a failure so the rest of the set is still usable; the
    report lists what failed.  Files already present are verified against the
    manifest or the lock file (``dest/fetch-lock.json``) and skipped; a file
    that fails is reported and left alone unless ``refetch``.
    """
    check_settings(retries=retries, timeout=timeout, backoff=backoff)
    dest = Path(dest) if dest is not None else data_dir()
    bases = base_urls(bases)
    lock_path = Path(lock_path) if lock_path is not None else dest / LOCK_NAME
    _check_lock_path(lock_path)
    report = FetchReport(dest)
    if dry_run:
        report.planned = [(e, url_for(e, bases), _status(e, dest)) for e in entries]
        return report
    lock = load_lock(lock_path)
    changed = False
    emit = progress or (lambda p: None)
    count = len(entries)
    for index, entry in enumerate(entries, 1):
        url = url_for(entry, bases)
        target = dest / entry.dest
        known = lock.get(entry.dest, {})
        size = entry.size if entry.size is not None else known.get("size")
        sha = entry.sha256 or known.get("sha256")
        emit(Progress(index, count, entry, "start", total=size))
        try:
            if target.exists():
                try:
                    _verify(target, entry.kind, size, sha, url)
                except ChecksumError as e:
                    if not refetch:
                        raise ChecksumError(
                            f"{e} [existing {target}; delete it or fetch with refetch/--refetch "
                            f"to download it again]", url, target) from None
                    target.unlink()
                else:
                    # Present files are only read: a run with nothing to fetch
                    # writes nothing (the data folder may be shared).
                    if entry.kind == "zip":
                        changed |= _extract(entry, target, dest, lock, url)
                    report.present.append(entry.dest)
                    emit(Progress(index, count, entry, "present", target.stat().st_size,
                                  target.stat().st_size))
                    continue
            elif entry.kind == "zip" and _extracted(entry, dest, lock):
                report.present.append(entry.dest)
                emit(Progress(index, count, entry, "present", message="already extracted"))
                continue

            def on_bytes(done, total, _i=index, _e=entry):
                emit(Progress(_i, count, _e, "bytes", done, total if total is not None else size))

            try:
                digest = download(url, target, kind=entry.kind, size=size, sha256=sha,
                                  retries=retries, backoff=backoff, timeout=timeout,
                                  on_bytes=on_bytes)
            except FetchError as e:
                if entry.kind != "zip":
                    raise
                # an archive's URL could not be checked from here (HDM05_ARCHIVE): the manual route
                raise type(e)(f"{e} [download {Path(entry.path).name} by hand into {target.parent} and run "
                              f"again: an archive there is checked and extracted, not downloaded]",
                              e.url, e.path) from None
            lock[entry.dest] = {"url": url, "size": target.stat().st_size, "sha256": digest}
            changed = True
            if entry.kind == "zip":
                _extract(entry, target, dest, lock, url)
            report.fetched.append(entry.dest)
            emit(Progress(index, count, entry, "done", target.stat().st_size,
                          target.stat().st_size))
        except FetchError as e:
            report.failed.append((entry.dest, e))
            emit(Progress(index, count, entry, "failed", message=str(e)))
        finally:
            if changed:
                try:
                    save_lock(lock_path, lock)
                    changed = False
                except OSError as e:
                    report.warnings.append(f"cannot write lock file {lock_path}: {e.strerror}")
                    changed = False
    return report


def _extracted(entry: Entry, dest: Path, lock: dict) -> bool:
    """Whether the lock says this archive's members are all in place."""
    members = lock.get(entry.dest, {}).get("extracted")
    return bool(members) and all((dest / m).exists() for m in members)


def _extract(entry: Entry, archive: Path, dest: Path, lock: dict, url: str) -> bool:
    """Copy the wanted members of ``archive`` flat into ``entry.extract_to``."""
    wanted = re.compile(entry.members or ".*", re.IGNORECASE)
    out_dir = dest / entry.extract_to
    out_dir.mkdir(parents=True, exist_ok=True)
    extracted = []
    try:
        with zipfile.ZipFile(archive) as z:
            for info in z.infolist():
                base = info.filename.rsplit("/", 1)[-1]
                if info.is_dir() or not wanted.fullmatch(base):
                    continue
                target = out_dir / base
                rel = f"{entry.extract_to}/{base}"
                if not (target.exists() and target.stat().st_size == info.file_size):
                    part = target.with_name(base + ".part")
                    with z.open(info) as src, open(part, "wb") as dst:
                        shutil.copyfileobj(src, dst, CHUNK)
                    os.replace(part, target)
                extracted.append(rel)
    except (zipfile.BadZipFile, OSError) as e:
        raise FetchError(f"{archive.name}: cannot extract ({e}) (from {url})",
                         url, archive) from None
    if not extracted:
        raise FetchError(f"{archive.name}: no member matches {entry.members} (from {url})",
                         url, archive)
    record = lock.setdefault(entry.dest, {})
    if record.get("extracted") == extracted:
        return False
    record["extracted"] = extracted
    return True


__all__ = [
    "SOURCES", "CMU_TRIALS", "PINNED", "HDM05_CLASSES", "Entry", "Progress", "FetchReport",
    "FetchError", "ChecksumError", "cmu_entries", "hdm05_entries", "default_manifest",
    "select", "base_urls", "parse_base_urls", "url_for", "download", "fetch", "format_problem", "sha256_of",
    "load_lock", "save_lock",
]
