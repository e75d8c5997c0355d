"""Seeded damage to real input files for the fuzz tests of the readers: truncations, flipped bytes,
garbage lines, absurd numbers, wrong column counts, and the encodings and line endings users' tools
leave (empty files, BOMs, CRLF, Latin-1, UTF-16).  Each mutation is ``(kind, bytes)``."""

import numpy as np

from kinect_synth_addon.core.errors import KinectSynthError

GARBAGE_LINES = (b"garbage here", b"1 2 3", b"1,2,3", b",,,,", b"\xff\xfe\x00junk", b"nan", b"#", b"]", b"{}",
                 b"null", b"[1, 2]", b'{"t": oops', b"9" * 5000, b"[" * 5000, b"1e999 " * 61)
NUMBERS = (b"nan", b"NaN", b"inf", b"-inf", b"Infinity", b"1e308", b"1e400", b"-1e400", b"9" * 30, b"9" * 400,
           b"9" * 5000, b"-0", b"1e-320", b"0x10", b"1_000")


def _numbers_at(data: bytes):
    """(start, end) of every number-looking token."""
    out, i, n = [], 0, len(data)
    while i < n:
        c = data[i:i + 1]
        if c.isdigit() or (c == b"-" and data[i + 1:i + 2].isdigit()):
            j = i + 1
            while j < n and (data[j:j + 1].isdigit() or data[j:j + 1] in b".eE+-"):
                j += 1
            out.append((i, j))
            i = j
        else:
            i += 1
    return out


def mutations(data: bytes, seed: int, rounds: int = 4):
    """Damaged copies of ``data``: ``rounds`` of each random kind, then the fixed ones."""
    rng = np.random.default_rng(seed)
    lines = data.split(b"\n")
    spans = _numbers_at(data)
    out = []
    for _ in range(rounds):
        out.append(("truncated", data[:int(rng.integers(1, len(data)))]))
        b = bytearray(data)
        for pos in rng.integers(0, len(b), 3):
            b[pos] = int(rng.integers(0, 256))
        out.append(("bytes flipped", bytes(b)))
        b = bytearray(data)
        for pos in rng.integers(0, len(b), 3):
            b[pos] = int(rng.choice(list(b'{}[]-.eE+0,:" \n\tx')))
        out.append(("characters flipped", bytes(b)))
        ls = list(lines)
        ls.insert(int(rng.integers(0, len(ls))), GARBAGE_LINES[int(rng.integers(0, len(GARBAGE_LINES)))])
        out.append(("garbage line", b"\n".join(ls)))
        b, last = [], 0
        picks = sorted(rng.choice(len(spans), size=min(3, len(spans)), replace=False)) if spans else []
        for k in picks:
            s, e = spans[k]
            b += [data[last:s], NUMBERS[int(rng.integers(0, len(NUMBERS)))]]
            last = e
        out.append(("absurd numbers", b"".join(b) + data[last:]))
        ls = list(lines)
        i = int(rng.integers(0, len(ls)))
        sep = b"," if b"," in ls[i] else b" "
        ls[i] = ls[i] + sep + b"1.0" if rng.random() < 0.5 else ls[i].rsplit(sep, 1)[0]
        out.append(("column count", b"\n".join(ls)))
    mid = len(data) // 2
    out += [("empty", b""), ("blank", b"  \n\n \t\r\n"), ("BOM", b"\xef\xbb\xbf" + data),
            ("CRLF", data.replace(b"\n", b"\r\n")), ("CR", data.replace(b"\n", b"\r")),
            ("Latin-1 bytes", data[:mid] + b"\xe9\xff" + data[mid:]), ("NUL byte", data[:100] + b"\x00" + data[100:]),
            ("UTF-16", data.decode("latin-1").encode("utf-16"))]
    return out


def expect_clear(fn, path, kind):
    """``fn()``'s result, or None when it raised a KinectSynthError naming ``path``; any other exception (a
    raw IndexError, ValueError, UnicodeDecodeError ... from deep inside) fails, naming the mutation."""
    try:
        return fn()
    except KinectSynthError as e:
        assert str(path) in str(e), f"{kind}: the error does not name the file: {e}"
        return None
    except Exception as e:  # noqa: BLE001 - exactly what must not escape
        raise AssertionError(f"{kind}: {type(e).__name__} escaped: {e}") from e


def _sane(seq, kind):
    """A sequence a reader returned: increasing times, confidences in [0, 1], a position for every joint
    tracked (finite) and none for one not tracked (NaN)."""
    ts = np.asarray(seq.timestamps)
    assert np.isfinite(ts).all() and (np.diff(ts) > 0).all(), f"{kind}: times"
    c = np.asarray(seq.confidence)
    assert ((c >= 0) & (c <= 1)).all(), f"{kind}: confidence"
    tracked = np.isfinite(seq.positions).all(-1)
    assert np.array_equal(tracked, c > 0), f"{kind}: tracked joints without a position or the reverse"


def fuzz_recording(loader, src, tmp_path, seed, rounds=3):
    """Every mutation of the real recording ``src`` read by ``loader`` (raise and keep), by
    ``load_recording``'s detection, by ``pipeline.load_signal`` and ``take_seconds``: a sane take or an error
    naming the file, nothing else.  Returns the outcome counts."""
    from kinect_synth_addon.blender.pipeline import load_signal
    from kinect_synth_addon.sources.recordings import inspect_recording, load_recording, take_seconds

    p = tmp_path / src.name
    outcomes = {"loaded": 0, "error": 0}
    for kind, data in mutations(src.read_bytes(), seed, rounds):
        p.write_bytes(data)
        seq = expect_clear(lambda: loader(p), p, kind)
        kept = expect_clear(lambda: loader(p, on_error="keep"), p, kind)
        for s in (seq, kept):
            if s is not None:
                _sane(s, kind)
        if seq is not None:
            assert kept is not None and len(kept) == len(seq), kind
        expect_clear(lambda: load_recording(p, on_error="keep"), p, kind)
        expect_clear(lambda: inspect_recording(p), p, kind)
        expect_clear(lambda: load_signal(p), p, kind)
        seconds = expect_clear(lambda: take_seconds(p), p, kind)
        assert seconds is None or 0 <= seconds < np.inf, (kind, seconds)
        outcomes["loaded" if seq is not None else "error"] += 1
    return outcomes


def garbage_line_keeps_frames_before(loader, src, tmp_path, seed, n=6, frame_lines=1):
    """A garbage line in the middle of the real recording ``src`` is an error naming its line, and with
    ``on_error="keep"`` (what the Bake uses) every frame before it is kept, as read from the intact file."""
    from kinect_synth_addon.blender.pipeline import load_signal
    from kinect_synth_addon.sources._common import RecordingError

    rng = np.random.default_rng(seed)
    whole = loader(src)
    lines = src.read_bytes().split(b"\n")
    p = tmp_path / src.name
    for i in rng.integers(3 * frame_lines, len(lines) - 3 * frame_lines, n):
        ls = list(lines)
        ls.insert(int(i), b"garbage here")
        p.write_bytes(b"\n".join(ls))
        try:
            loader(p)
            raise AssertionError(f"a garbage line at line {i + 1} was read")
        except RecordingError as e:
            assert e.path == str(p) and e.line == i + 1, str(e)
        kept = loader(p, on_error="keep")
        assert kept.meta["faulty"] and f"{p}:{i + 1}:" in kept.meta["warnings"][-1]
        before = int((np.asarray(whole.meta["lines"]) < i + 1).sum())  # the frames starting before it
        assert before - 1 <= len(kept) <= before, (len(kept), before)  # (one of them may be cut by it)
        assert np.array_equal(kept.positions, whole.positions[:len(kept)], equal_nan=True)
        assert np.array_equal(kept.timestamps - kept.timestamps[0],
                              whole.timestamps[:len(kept)] - whole.timestamps[0])
        assert len(load_signal(p)) > 0  # the bake goes on with them
