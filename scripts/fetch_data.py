"""Download the default motion database (CMU ASF/AMC; HDM05 on request).

    python scripts/fetch_data.py                      # CMU set into the data folder
    python scripts/fetch_data.py --dest ~/mocap --source cmu --source hdm05
    python scripts/fetch_data.py --only 35_01,49_* --dry-run
    python scripts/fetch_data.py --base-url http://mirror/cmu   # or cmu=URL, hdm05=URL

Re-running resumes partial downloads and skips verified files.  Exit code 0
when every file is in place, 1 when some failed (the rest are usable), 2 on
bad arguments.  Point KINECT_SYNTH_DATA at --dest if it is not the default.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from _common import arg_type, script_args  # noqa: E402  (sets the import path)

from kinect_synth_addon.core import fetch as F  # noqa: E402
from kinect_synth_addon.core.errors import KinectSynthError  # noqa: E402
from kinect_synth_addon.core.paths import ENV_DATA, data_dir  # noqa: E402


def _size(n) -> str:
    return "?" if n is None else f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.1f} kB"


class Printer:
    """Progress lines: one per file, plus quarter marks for large files."""

    def __init__(self, out=sys.stdout):
        self.out = out
        self.mark = 0

    def __call__(self, p: F.Progress) -> None:
        tag = f"[{p.index:>{len(str(p.count))}}/{p.count}]"
        if p.state == "start":
            self.mark = 0
        elif p.state == "bytes" and p.total and p.total > 1_000_000:
            quarter = 4 * p.done // p.total
            if quarter > self.mark and p.done < p.total:
                self.mark = quarter
                print(f"{tag} {p.entry.dest}: {_size(p.done)} of {_size(p.total)}",
                      file=self.out, flush=True)
        elif p.state == "done":
            print(f"{tag} fetched {p.entry.dest} ({_size(p.done)})", file=self.out, flush=True)
        elif p.state == "present":
            print(f"{tag} present {p.entry.dest}", file=self.out, flush=True)
        elif p.state == "failed":
            print(f"{tag} FAILED {p.entry.dest}: {p.message}", file=self.out, flush=True)


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dest", type=Path, default=None,
                    help=f"data folder to fill (default: {ENV_DATA} or ../shared/data)")
    ap.add_argument("--source", action="append", choices=sorted(F.SOURCES) + ["all"],
                    help="source to fetch, repeatable (default: cmu)")
    ap.add_argument("--only", action="append", default=[], metavar="PATTERN",
                    help="only files whose name matches (35_01, 49_*, *.asf; comma list); "
                         "an AMC brings its ASF")
    ap.add_argument("--base-url", action="append", default=[], metavar="[SOURCE=]URL",
                    help="replace the official URL of one source (cmu=URL) or of all (URL)")
    ap.add_argument("--dry-run", action="store_true", help="list what would be fetched")
    ap.add_argument("--refetch", action="store_true",
                    help="download again files that fail verification")
    ap.add_argument("--lock", type=Path, default=None,
                    help=f"checksum lock file (default: DEST/{F.LOCK_NAME})")
    ap.add_argument("--retries", type=arg_type(F.SETTING_RULES["retries"]), default=3,
                    help="retries of a file after a network error (0-100)")
    ap.add_argument("--timeout", type=arg_type(F.SETTING_RULES["timeout"]), default=30.0,
                    help="seconds per request")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(script_args(argv))
    sources = args.source or list(F.DEFAULT_SOURCES)
    if "all" in sources:
        sources = list(F.SOURCES)
    try:
        bases = F.parse_base_urls(args.base_url)
        entries = F.select(F.default_manifest(dict.fromkeys(sources)), args.only)
        dest = args.dest if args.dest is not None else data_dir()
        report = F.fetch(entries, dest, bases=bases, progress=Printer(), lock_path=args.lock,
                         dry_run=args.dry_run, refetch=args.refetch, retries=args.retries,
                         timeout=args.timeout)
    except KinectSynthError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.dry_run:
        for entry, url, status in report.planned:
            size = f" {_size(entry.size)}" if entry.size else ""
            print(f"{status:>8}  {entry.dest}  <- {url}{size}")
        todo = sum(status != "present" for _, _, status in report.planned)
        print(f"{todo} of {len(report.planned)} file(s) to fetch into {dest}")
        return 0
    for warning in report.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    print(f"fetched {len(report.fetched)}, present {len(report.present)}, "
          f"failed {len(report.failed)}; data in {dest}")
    if Path(dest).resolve() != data_dir().resolve() and (report.fetched or report.present):
        print(f"use it with: export {ENV_DATA}={Path(dest).resolve()}")
    if report.failed:
        for _, err in report.failed:
            print(f"error: {err}", file=sys.stderr)
        print("re-run to resume; the files fetched so far are usable", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
