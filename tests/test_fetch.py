"""The downloader against a real local HTTP server serving the real data files.

The server lays the files out like the official sites (``/subjects/35/35_01.amc``,
``/asf/HDM_bd.asf``, ``/cuts/HDM05_cut_amc.zip``) and can refuse ranges, drop
the connection halfway, or answer 404.
"""

import hashlib
import http.server
import re
import subprocess
import sys
import threading
import zipfile
from dataclasses import replace
from pathlib import Path

import pytest

from conftest import ROOT, require_data
from kinect_synth_addon.core import fetch as F
from kinect_synth_addon.core.errors import KinectSynthError
from kinect_synth_addon.core.paths import data_dir

CMU = ("mocap", "cmu", "asfamc")


class Site:
    """State shared with the handler: mode, extra files, request log."""

    def __init__(self):
        self.mode = "normal"  # normal | norange | drop | drop_once | flaky | 404
        self.extra: dict[str, Path] = {}
        self.requests: list[tuple[str, str | None]] = []
        self.dropped: set[str] = set()

    def file_for(self, url_path: str) -> Path | None:
        if url_path in self.extra:
            return self.extra[url_path]
        m = re.fullmatch(r"/subjects/(\d+)/((\d+)(_\d+)?\.(asf|amc))", url_path)
        if m and m.group(1) == m.group(3):
            return data_dir().joinpath(*CMU, m.group(2))
        m = re.fullmatch(r"/asf/(HDM_\w+\.asf)", url_path)
        if m:
            return data_dir() / "mocap" / "hdm05" / m.group(1)
        return None


def make_handler(site: Site):
    class Handler(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args):
            pass

        def do_GET(self):
            rng = self.headers.get("Range")
            site.requests.append((self.path, rng))
            path = site.file_for(self.path)
            if site.mode == "flaky" and self.path not in site.dropped:
                site.dropped.add(self.path)
                self.send_response(503)
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            if site.mode == "404" or path is None or not path.is_file():
                body = b"<html><body>404 Not Found</body></html>"
                self.send_response(404)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            data = path.read_bytes()
            start = 0
            m = re.fullmatch(r"bytes=(\d+)-", rng or "")
            if m and site.mode != "norange":
                start = int(m.group(1))
                if start >= len(data):
                    self.send_response(416)
                    self.send_header("Content-Range", f"bytes */{len(data)}")
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
            else:
                self.send_response(200)
            body = data[start:]
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            drop = (site.mode == "drop" and not rng) or (
                site.mode == "drop_once" and self.path not in site.dropped)
            if drop:
                site.dropped.add(self.path)
                self.wfile.write(body[: len(body) // 2])
                self.wfile.flush()
                self.close_connection = True
                return
            self.wfile.write(body)

    return Handler


@pytest.fixture
def site():
    require_data(*CMU, "35_01.amc")
    state = Site()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), make_handler(state))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    state.url = f"http://127.0.0.1:{server.server_address[1]}"
    yield state
    server.shutdown()
    server.server_close()


def small_set():
    return F.select(F.default_manifest(), ["35_01", "49_18"])


def original(entry: F.Entry) -> bytes:
    return data_dir().joinpath(*entry.dest.split("/")).read_bytes()


def run(entries, dest, site, **kw):
    events = []
    kw.setdefault("backoff", 0.0)
    report = F.fetch(entries, dest, bases={"*": site.url}, progress=events.append, **kw)
    return report, events


def test_manifest_default_set_is_real_cmu_trials():
    index = require_data("meta", "cmu-mocap-index-text.txt").read_text(encoding="utf-8",
                                                                          errors="replace")
    listed = dict(re.findall(r"^(\d+_\d+)\t(.*?)\s*$", index, re.M))
    assert 30 <= len(F.CMU_TRIALS) <= 80
    for trial, description in F.CMU_TRIALS.items():
        assert listed[trial] == description, trial
    entries = F.default_manifest()
    dests = {e.dest for e in entries}
    for e in entries:
        assert set(e.needs) <= dests
        if e.kind == "amc":
            subject = e.name.split("_")[0]
            assert e.path == f"subjects/{subject}/{e.name}"
            assert e.needs == (f"mocap/cmu/asfamc/{subject}.asf",)
    # The pinned checksums are those of the real copies.
    for dest, (size, sha) in F.PINNED.items():
        path = require_data(*dest.split("/"))
        assert path.stat().st_size == size
        assert hashlib.sha256(path.read_bytes()).hexdigest() == sha


def test_format_check_accepts_real_files_and_rejects_swaps(data_root):
    files = sorted(data_root.glob("mocap/**/*.[aA][sSmM][fFcC]"))
    assert len(files) > 100
    for path in files:
        assert F.format_problem(path, path.suffix.lower()[1:]) is None, path
    asf = data_root.joinpath(*CMU, "35.asf")
    amc = data_root.joinpath(*CMU, "35_01.amc")
    assert "not an AMC" in F.format_problem(asf, "amc")
    assert "not an ASF" in F.format_problem(amc, "asf")


def test_fetches_real_files_byte_for_byte(site, tmp_path):
    entries = small_set()
    assert [e.name for e in entries] == ["35.asf", "35_01.amc", "49.asf", "49_18.amc"]
    report, events = run(entries, tmp_path, site)
    assert report.ok and report.fetched == [e.dest for e in entries]
    for e in entries:
        assert (tmp_path / e.dest).read_bytes() == original(e)
    assert not list(tmp_path.rglob("*.part"))
    lock = F.load_lock(tmp_path / F.LOCK_NAME)
    for e in entries:
        assert lock[e.dest]["sha256"] == hashlib.sha256(original(e)).hexdigest()
        assert lock[e.dest]["url"] == f"{site.url}/{e.path}"
    done = [(p.index, p.count) for p in events if p.state == "done"]
    assert done == [(1, 4), (2, 4), (3, 4), (4, 4)]
    amc_bytes = [p.done for p in events if p.state == "bytes" and p.entry.name == "49_18.amc"]
    assert amc_bytes == sorted(amc_bytes) and amc_bytes[-1] == len(original(entries[3]))


def test_second_run_skips_verified_files_and_flags_damaged_ones(site, tmp_path):
    entries = small_set()
    run(entries, tmp_path, site)
    site.requests.clear()
    report, _ = run(entries, tmp_path, site)
    assert report.ok and report.present == [e.dest for e in entries] and not site.requests

    damaged = tmp_path / "mocap/cmu/asfamc/35_01.amc"
    damaged.write_bytes(damaged.read_bytes()[:-10] + b"0 0 0 0 0\n")
    report, _ = run(entries, tmp_path, site)
    assert [d for d, _ in report.failed] == ["mocap/cmu/asfamc/35_01.amc"]
    assert "35_01.amc" in str(report.failed[0][1]) and "sha256" in str(report.failed[0][1])
    assert not site.requests  # not overwritten behind the user's back

    report, _ = run(entries, tmp_path, site, refetch=True)
    assert report.ok and report.fetched == ["mocap/cmu/asfamc/35_01.amc"]
    assert damaged.read_bytes() == original(entries[1])


def test_lock_file_verifies_files_the_manifest_does_not_pin(site, tmp_path):
    unpinned = [replace(e, size=None, sha256=None) for e in small_set()]
    report, _ = run(unpinned, tmp_path, site)
    assert report.ok
    target = tmp_path / unpinned[3].dest
    data = bytearray(target.read_bytes())
    data[-20] = ord("7") if data[-20] != ord("7") else ord("8")  # still a valid-looking AMC
    target.write_bytes(bytes(data))
    report, _ = run(unpinned, tmp_path, site)
    assert [d for d, _ in report.failed] == [unpinned[3].dest]
    assert "49_18.amc" in str(report.failed[0][1])


def test_interrupted_download_resumes_with_range(site, tmp_path):
    entry = small_set()[3]  # 49_18.amc, 882 kB
    full = original(entry)
    site.mode = "drop"
    report, _ = run([entry], tmp_path, site, retries=0)
    (dest, err), = report.failed
    assert f"{site.url}/subjects/49/49_18.amc" in str(err) and "49_18.amc.part" in str(err)
    part = tmp_path / (entry.dest + ".part")
    assert 0 < part.stat().st_size < len(full)
    assert not (tmp_path / entry.dest).exists()
    assert full.startswith(part.read_bytes())

    have = part.stat().st_size
    site.mode = "normal"
    site.requests.clear()
    report, _ = run([entry], tmp_path, site)
    assert report.ok
    assert site.requests == [("/subjects/49/49_18.amc", f"bytes={have}-")]
    assert (tmp_path / entry.dest).read_bytes() == full and not part.exists()


def test_dropped_connection_is_retried_within_one_run(site, tmp_path):
    entries = small_set()
    site.mode = "drop_once"
    report, _ = run(entries, tmp_path, site, retries=2)
    assert report.ok
    for e in entries:
        assert (tmp_path / e.dest).read_bytes() == original(e)
    assert sum(rng is not None for _, rng in site.requests) == len(entries)


def test_server_errors_are_retried(site, tmp_path):
    entries = small_set()[:2]
    site.mode = "flaky"  # 503 on the first request for each file
    report, _ = run(entries, tmp_path, site, retries=1)
    assert report.ok and len(site.requests) == 4
    assert (tmp_path / entries[1].dest).read_bytes() == original(entries[1])


def test_complete_part_file_refused_range_starts_over(site, tmp_path):
    entry = small_set()[1]
    part = tmp_path / (entry.dest + ".part")
    part.parent.mkdir(parents=True)
    part.write_bytes(original(entry))  # complete, but never renamed
    report, _ = run([entry], tmp_path, site, retries=0)
    assert report.ok
    assert [rng for _, rng in site.requests] == [f"bytes={len(original(entry))}-", None]
    assert (tmp_path / entry.dest).read_bytes() == original(entry)


def test_run_with_nothing_to_fetch_writes_nothing(site, tmp_path):
    entries = small_set()
    run(entries, tmp_path, site)
    (tmp_path / F.LOCK_NAME).unlink()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    report, _ = run(entries, tmp_path, site)
    assert report.ok and len(report.present) == 4
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_server_without_range_support_restarts(site, tmp_path):
    entry = small_set()[1]
    part = tmp_path / (entry.dest + ".part")
    part.parent.mkdir(parents=True)
    part.write_bytes(b"garbage that is not a prefix of the file")
    site.mode = "norange"
    report, _ = run([entry], tmp_path, site)
    assert report.ok
    assert site.requests[0][1] is not None  # it asked to resume ...
    assert (tmp_path / entry.dest).read_bytes() == original(entry)  # ... and started over


def test_checksum_mismatch_is_reported_by_name(site, tmp_path):
    entry = replace(small_set()[1], sha256="0" * 64)
    report, _ = run([entry], tmp_path, site)
    (dest, err), = report.failed
    assert isinstance(err, F.ChecksumError) and isinstance(err, KinectSynthError)
    assert "35_01.amc" in str(err) and "sha256" in str(err) and err.url.endswith("35_01.amc")
    assert not (tmp_path / entry.dest).exists()
    assert not (tmp_path / (entry.dest + ".part")).exists()
    with pytest.raises(F.FetchError, match="35_01.amc"):
        report.raise_on_failure()


def test_wrong_content_fails_the_format_check(site, tmp_path):
    # A URL that serves an ASF where an AMC is expected (the unpinned case).
    entry = F.Entry("cmu", "subjects/35/35.asf", "mocap/cmu/asfamc/35_99.amc", "amc")
    report, _ = run([entry], tmp_path, site)
    (dest, err), = report.failed
    assert "35_99.amc" in str(err) and "not an AMC" in str(err)


def test_404_names_the_url_and_the_rest_is_still_fetched(site, tmp_path):
    missing = F.Entry("cmu", "subjects/35/35_77.amc", "mocap/cmu/asfamc/35_77.amc", "amc")
    entries = small_set()[:2] + [missing]
    report, events = run(entries, tmp_path, site, retries=3)
    (dest, err), = report.failed
    assert dest == missing.dest
    assert f"{site.url}/subjects/35/35_77.amc" in str(err) and "404" in str(err)
    assert sum(p == "/subjects/35/35_77.amc" for p, _ in site.requests) == 1  # no retries
    assert report.fetched == [e.dest for e in entries[:2]]
    assert [p.state for p in events if p.state in ("done", "failed")] == ["done", "done", "failed"]


def test_unreachable_server_fails_after_retries(tmp_path):
    import socket
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    entry = small_set()[0]
    report = F.fetch([entry], tmp_path, bases={"cmu": f"http://127.0.0.1:{port}"},
                     retries=2, backoff=0.0)
    (dest, err), = report.failed
    assert "3 attempt(s)" in str(err) and f"127.0.0.1:{port}/subjects/35/35.asf" in str(err)


def test_dry_run_lists_without_fetching(site, tmp_path):
    entries = small_set()
    run(entries[:2], tmp_path, site)
    site.requests.clear()
    report, _ = run(entries, tmp_path, site, dry_run=True)
    assert not site.requests and not report.fetched
    assert [status for _, _, status in report.planned] == ["present", "present", "missing",
                                                           "missing"]
    assert report.planned[3][1] == f"{site.url}/subjects/49/49_18.amc"


def test_hdm05_archive_is_extracted_into_the_data_layout(site, tmp_path):
    hdm = require_data("mocap", "hdm05")
    squats = sorted(hdm.glob("HDM_bd_squat1Reps_*_120.amc"))[:2]
    kick = sorted(hdm.glob("HDM_bd_kickLFront1Reps_*_120.amc"))[0]
    archive = tmp_path / "served" / "HDM05_cut_amc.zip"
    archive.parent.mkdir()
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as z:
        for p in squats + [kick]:
            cls = p.name.split("_")[2]
            z.write(p, f"HDM05_cut_amc/{cls}/{p.name}")
    site.extra["/" + F.HDM05_ARCHIVE] = archive
    entries = F.hdm05_entries(actors=("bd",), classes=("squat1Reps",))
    out = tmp_path / "data"
    report, _ = run(entries, out, site)
    assert report.ok, report.failed
    assert (out / "mocap/hdm05/HDM_bd.asf").read_bytes() == (hdm / "HDM_bd.asf").read_bytes()
    got = sorted(p.name for p in (out / "mocap/hdm05").glob("*.amc"))
    assert got == [p.name for p in squats]  # the kick is another class
    for p in squats:
        assert (out / "mocap/hdm05" / p.name).read_bytes() == p.read_bytes()
    # Extracted members stay known even after the archive is deleted.
    (out / entries[-1].dest).unlink()
    site.requests.clear()
    report, _ = run(entries, out, site)
    assert report.ok and not site.requests

    # The archive not on the site: the failure says where to put it by hand (the manual route below).
    del site.extra["/" + F.HDM05_ARCHIVE]
    report, _ = run(entries, tmp_path / "none", site)
    (dest, err), = report.failed
    assert dest == entries[-1].dest and "HTTP 404" in str(err)
    assert str(err).endswith(f"[download HDM05_cut_amc.zip by hand into {tmp_path / 'none' / '.downloads'} and "
                             f"run again: an archive there is checked and extracted, not downloaded]"), err
    site.extra["/" + F.HDM05_ARCHIVE] = archive

    # The manual route: an archive put in .downloads by hand is extracted, not fetched.
    manual = tmp_path / "manual"
    (manual / ".downloads").mkdir(parents=True)
    (manual / ".downloads" / archive.name).write_bytes(archive.read_bytes())
    del site.extra["/" + F.HDM05_ARCHIVE]
    site.requests.clear()
    report, _ = run(entries, manual, site)
    assert report.ok, report.failed
    assert [p for p, _ in site.requests] == ["/asf/HDM_bd.asf"]
    assert sorted(p.name for p in (manual / "mocap/hdm05").glob("*.amc")) == got


def test_fetched_files_load_with_the_engine_parser(site, tmp_path):
    try:
        from kinect_synth_addon.core.asfamc import load_amc
    except ImportError:
        pytest.skip("core/asfamc.py not written yet")
    entries = small_set()[:2]
    assert run(entries, tmp_path, site)[0].ok
    motion = load_amc(tmp_path / entries[1].dest, tmp_path / entries[0].dest)
    assert motion.root_pos.shape[0] > 100


def _cli(*args, env=None):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "fetch_data.py"), *args],
                          capture_output=True, text=True, timeout=120, env=env)


def test_cli_fetches_with_progress(site, tmp_path):
    proc = _cli("--base-url", site.url, "--dest", str(tmp_path), "--only", "49_18")
    assert proc.returncode == 0, proc.stderr
    assert "[1/2] fetched mocap/cmu/asfamc/49.asf" in proc.stdout
    assert "[2/2] fetched mocap/cmu/asfamc/49_18.amc" in proc.stdout
    assert "fetched 2, present 0, failed 0" in proc.stdout
    assert (tmp_path / "mocap/cmu/asfamc/49_18.amc").read_bytes() == \
        data_dir().joinpath(*CMU, "49_18.amc").read_bytes()

    proc = _cli("--base-url", f"cmu={site.url}", "--dest", str(tmp_path), "--only", "49_18",
                "--dry-run")
    assert proc.returncode == 0 and "0 of 2 file(s) to fetch" in proc.stdout


def test_cli_failure_exit_code_and_message(site, tmp_path):
    site.mode = "404"
    proc = _cli("--base-url", site.url, "--dest", str(tmp_path), "--only", "35.asf",
                "--retries", "0")
    assert proc.returncode == 1
    assert f"{site.url}/subjects/35/35.asf" in proc.stderr and "404" in proc.stderr
    proc = _cli("--dest", str(tmp_path), "--only", "no_such_trial")
    assert proc.returncode == 2 and "matches nothing" in proc.stderr


def test_bad_settings_are_refused_before_any_request(tmp_path):
    """Once a ValueError from urllib (a timeout below 0, a base URL that is none), an
    IsADirectoryError (a lock that is a folder), or taken silently (no attempt at all for
    retries -1; a misspelt source's URL used for every source)."""
    entries = small_set()[:1]
    for kw, message in ((dict(retries=-1), "retries -1: must be a whole number from 0 to 100"),
                        (dict(retries=1.5), "retries 1.5: must be a whole number"),
                        (dict(timeout=-1), "timeout -1: must be a number > 0"),
                        (dict(timeout=0), "timeout 0: must be a number > 0"),
                        (dict(bases={"*": "::notaurl"}), "base URL '::notaurl': give an http:// or https:// URL"),
                        (dict(bases={"cmu": "mirror/cmu"}), "base URL of cmu 'mirror/cmu': give an http://"),
                        (dict(bases={"bogus": "http://x"}), "unknown source 'bogus' in base URL"),
                        (dict(lock_path=tmp_path), f"lock file {tmp_path} is a folder: give a file")):
        for dry_run in (False, True):
            with pytest.raises(KinectSynthError) as err:
                F.fetch(entries, tmp_path / "data", dry_run=dry_run, **kw)
            assert message in str(err.value), kw
    assert not (tmp_path / "data").exists()
    with pytest.raises(KinectSynthError, match="retries -1"):
        F.download("http://127.0.0.1:9/x.amc", tmp_path / "x.amc", kind="amc", retries=-1)
    with pytest.raises(KinectSynthError, match="is a folder"):
        F.load_lock(tmp_path)
    assert F.parse_base_urls(["http://h/p?a=b", "hdm05=https://m/hdm05"]) == {"*": "http://h/p?a=b",
                                                                             "hdm05": "https://m/hdm05"}
    with pytest.raises(KinectSynthError, match="unknown source 'bogus'"):
        F.parse_base_urls(["bogus=http://x"])


def test_cli_bad_arguments_exit_2_with_one_line(tmp_path):
    cases = [(["--lock", str(tmp_path)], f"error: lock file {tmp_path} is a folder"),
             (["--base-url", "::notaurl"], "error: base URL '::notaurl': give an http:// or https:// URL"),
             (["--base-url", "bogus=http://127.0.0.1:9"], "error: unknown source 'bogus' in base URL"),
             (["--timeout", "-1"], "error: argument --timeout: '-1' is not a number > 0"),
             (["--retries", "-1"], "error: argument --retries: '-1' is not a whole number from 0 to 100")]
    for args, message in cases:
        proc = _cli("--dest", str(tmp_path / "data"), "--only", "35_01", "--dry-run", *args)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        assert message in proc.stderr.splitlines()[-1], (args, proc.stderr)
        assert "Traceback" not in proc.stderr and "to fetch" not in proc.stdout, args
