""".oni recordings (OpenNI 1 and 2) in pure Python: reader and writer.

There is no written spec of the format; OpenNI2's own source is the spec
(``Source/Core/OniDataRecords.*``, ``OniRecorder.cpp``,
``Source/Drivers/OniFile/*``, ``Formats/XnStreamCompression.cpp``).  All
integers are little-endian and packed:

* file header (24 bytes): ``"NI10"``, version u8 major, u8 minor,
  u16 maintenance, u32 build, u64 max timestamp, u32 max node id.
* records: header ``magic "NIR\\0", u32 type, u32 node id, u32 fields size
  (header included), u32 payload size, u64 undo position`` (28 bytes; files
  older than version 1.0.1.0, i.e. OpenNI 1, have a u32 undo position and a
  24-byte header), then the fields, then the payload.
* per stream: NODE_ADDED, properties (``xnMapOutputMode``, ``oniPixelFormat``,
  ``xnFOV``, ``xnCropping``...), NODE_STATE_READY, NODE_DATA_BEGIN, then one
  NEW_DATA record per frame (u64 timestamp in microseconds, u32 frame id
  from 1, payload = the frame, raw or compressed); at the end NODE_REMOVED,
  SEEK_TABLE and END.  Files may carry zero padding after END.

Depth codecs: ``NONE`` (raw uint16), ``16zT`` (what OpenNI2 records: a table
of the distinct depth values followed by run/delta coded table indices) and
``16zP`` (OpenNI 1: the same coding on the values themselves).  Colour:
``NONE`` RGB888; ``JPEG`` is decoded when Pillow is installed.

:class:`OniReader` indexes the NEW_DATA records once and then reads any frame
by number.  A damaged file (truncated, bad record) is indexed up to the last
complete frame: ``reader.fault`` holds the :class:`OniFormatError` and
``OniReader(path, strict=True)`` raises it, with the reader that can still
read the good frames attached as ``error.reader``.

:class:`OniWriter` writes depth (and optionally RGB888 colour) incrementally,
one flushed record per frame, and finalises on close (seek tables, frame
counts and timestamps patched into the NODE_ADDED records, END).  A writer
killed mid-session leaves a file whose complete frames this reader reads.
Files it writes play in the real OpenNI2 (they carry ``xnCropping`` and
``xnFOV``, without which OpenNI2 plays zero frames / cannot convert depth
to world coordinates).
"""

from __future__ import annotations

import io
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..core.errors import MotionFileError
from ..core.signal import Intrinsics, SkeletonFrame
from ..core.naming import KINECT_V1_JOINTS

# -- format constants ---------------------------------------------------------

FILE_MAGIC = b"NI10"
RECORD_MAGIC = 0x0052494E  # "NIR\0"

REC_NODE_ADDED_1_0_0_4 = 0x02
REC_INT_PROPERTY = 0x03
REC_REAL_PROPERTY = 0x04
REC_STRING_PROPERTY = 0x05
REC_GENERAL_PROPERTY = 0x06
REC_NODE_REMOVED = 0x07
REC_NODE_DATA_BEGIN = 0x08
REC_NODE_STATE_READY = 0x09
REC_NEW_DATA = 0x0A
REC_END = 0x0B
REC_NODE_ADDED_1_0_0_5 = 0x0C
REC_NODE_ADDED = 0x0D
REC_SEEK_TABLE = 0x0E

RECORD_NAMES = {
    0x02: "NODE_ADDED_1_0_0_4", 0x03: "INT_PROPERTY", 0x04: "REAL_PROPERTY",
    0x05: "STRING_PROPERTY", 0x06: "GENERAL_PROPERTY", 0x07: "NODE_REMOVED",
    0x08: "NODE_DATA_BEGIN", 0x09: "NODE_STATE_READY", 0x0A: "NEW_DATA", 0x0B: "END",
    0x0C: "NODE_ADDED_1_0_0_5", 0x0D: "NODE_ADDED", 0x0E: "SEEK_TABLE",
}

NODE_DEVICE, NODE_DEPTH, NODE_IMAGE, NODE_IR = 1, 2, 3, 5
NODE_KINDS = {NODE_DEVICE: "device", NODE_DEPTH: "depth", NODE_IMAGE: "color", NODE_IR: "ir"}
NODE_NAMES = {NODE_DEPTH: "Depth", NODE_IMAGE: "Image", NODE_IR: "IR"}


def _fourcc(s: str) -> int:
    b = s.encode("ascii")
    return b[0] | (b[1] << 8) | (b[2] << 16) | (b[3] << 24)


CODEC_NONE = _fourcc("NONE")
CODEC_16ZT = _fourcc("16zT")
CODEC_16Z = _fourcc("16zP")
CODEC_8Z = _fourcc("Im8z")
CODEC_JPEG = _fourcc("JPEG")
CODEC_NAMES = {CODEC_NONE: "NONE", CODEC_16ZT: "16zT", CODEC_16Z: "16zP", CODEC_8Z: "Im8z", CODEC_JPEG: "JPEG", 0: "NULL"}

# OniPixelFormat
PF_DEPTH_1_MM, PF_DEPTH_100_UM, PF_SHIFT_9_2, PF_SHIFT_9_3 = 100, 101, 102, 103
PF_RGB888, PF_YUV422, PF_GRAY8, PF_GRAY16, PF_JPEG, PF_YUYV = 200, 201, 202, 203, 204, 205
# OpenNI 1 XnPixelFormat (xnPixelFormat property) -> OniPixelFormat
_XN_TO_ONI_PIXEL_FORMAT = {1: PF_RGB888, 2: PF_YUV422, 3: PF_GRAY8, 4: PF_GRAY16, 5: PF_JPEG}
_ONI_TO_XN_PIXEL_FORMAT = {PF_DEPTH_1_MM: 4, PF_DEPTH_100_UM: 4, PF_RGB888: 1, PF_GRAY8: 3, PF_GRAY16: 4}

# PS1080 field of view, used when a stream carries none.
DEFAULT_FOV = (1.0145, 0.7898)

_HDR_NEW = struct.Struct("<IIIIIQ")  # 28 bytes
_HDR_OLD = struct.Struct("<IIIIII")  # 24 bytes (OpenNI 1, version < 1.0.1.0)
_FILE_HDR = struct.Struct("<4sBBHIQI")  # 24 bytes
_SEEK_ENTRY = struct.Struct("<QIQ")  # 20 bytes


class OniFormatError(MotionFileError):
    """An .oni file that cannot be read (fully).

    ``offset`` is the byte offset of the bad record (or frame), ``frame`` the
    number of complete frames before it (or the frame that failed to decode),
    ``reader`` an :class:`OniReader` that still reads those frames (or None).
    """

    def __init__(self, path, problem: str, offset: Optional[int] = None, frame: Optional[int] = None,
                 reader: "Optional[OniReader]" = None):
        where = []
        if offset is not None:
            where.append(f"byte {offset}")
        if frame is not None:
            where.append(f"frame {frame}")
        text = f"{', '.join(where)}: {problem}" if where else problem
        super().__init__(path, text)
        self.offset = offset
        self.frame = frame
        self.reader = reader


# -- 16z / 16zT codec (vectorised) ---------------------------------------------------


def _token_walk(buf: np.ndarray) -> np.ndarray:
    """Start offsets of the multi-byte tokens of a 16z byte stream.

    A token starting at byte i is 2 or 3 bytes long when byte i is 0xFF or
    has low nibble 0xF (below 0xE0); every other token is one byte.  Only
    positions that *could* start a long token are visited in Python.
    """
    n = buf.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    b = buf
    nxt = np.empty(n, dtype=np.uint8)
    nxt[:-1] = b[1:]
    nxt[-1] = 0x80
    long_ = (b == 0xFF) | ((b < 0xE0) & ((b & 0x0F) == 0x0F))
    lens = np.where(long_, np.where(nxt & 0x80, 2, 3), 1).astype(np.int64)
    cand = np.flatnonzero(long_)
    if cand.size == 0:
        return cand.astype(np.int64)
    cl = cand.tolist()
    ll = lens[cand].tolist()
    starts = []
    p = 0
    append = starts.append
    for q, L in zip(cl, ll):
        if q < p:  # a data byte inside the previous long token
            continue
        append(q)
        p = q + L
    return np.asarray(starts, dtype=np.int64)


def decode_16z(data, n_values: int, table: bool = True) -> np.ndarray:
    """Decode a ``16zT`` (``table=True``) or ``16zP`` payload to ``n_values`` uint16.

    Raises ValueError (caught and reported with file and frame by the reader)
    when the payload is corrupt.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    pos = 0
    lut = None
    if table:
        if buf.size < 2:
            raise ValueError("16zT payload shorter than its table size")
        nt = int(buf[0]) | (int(buf[1]) << 8)
        pos = 2 + 2 * nt
        if buf.size < pos + 2:
            raise ValueError(f"16zT payload ({buf.size} bytes) shorter than its {nt}-entry table")
        lut = np.frombuffer(buf[2:pos].tobytes(), dtype="<u2")
    if buf.size < pos + 2:
        raise ValueError("16z payload too short")
    first = int(buf[pos]) | (int(buf[pos + 1]) << 8)
    b = buf[pos + 2:]
    m = b.size
    long_starts = _token_walk(b)
    is_data = np.zeros(m + 3, dtype=bool)
    if long_starts.size:
        if long_starts[-1] + 1 >= m:
            raise ValueError("16z payload ends inside a token")
        second = b[long_starts + 1]
        three = (second & 0x80) == 0
        if three.any() and (long_starts[three] + 2 >= m).any():
            raise ValueError("16z payload ends inside a token")
        is_data[long_starts + 1] = True
        is_data[long_starts[three] + 2] = True
    is_data = is_data[:m]
    tok = np.flatnonzero(~is_data)  # every token start, in order
    tb = b[tok].astype(np.int32)
    hi = tb >> 4
    lo = tb & 0x0F
    is_long = np.zeros(m, dtype=bool)
    if long_starts.size:
        is_long[long_starts] = True
    tl = is_long[tok]
    is_ff = tb == 0xFF
    is_run = (tb >= 0xE0) & ~is_ff
    nib = tb < 0xE0
    # slot A: first nibble (or run); slot B: second nibble / long value
    a_cnt = np.where(nib, 1, np.where(is_run, 2 * (tb - 0xE0), 0))
    a_d = np.where(nib, hi - 6, 0)
    b_cnt = np.where(nib & ~tl & (lo != 0x0D), 1, 0)
    b_cnt = np.where(tl, 1, b_cnt)
    b_d = np.where(nib & ~tl, lo - 6, 0)
    b_abs = np.zeros(tok.size, dtype=bool)
    b_val = np.zeros(tok.size, dtype=np.int64)
    if long_starts.size:
        li = np.flatnonzero(tl)  # token numbers of long tokens
        s = tok[li]
        c = b[s + 1].astype(np.int64)
        small = (c & 0x80) != 0
        b_d[li[small]] = c[small] - 192
        big = li[~small]
        b_abs[big] = True
        sb = s[~small]
        b_val[big] = (c[~small] << 8) | b[sb + 2].astype(np.int64)
    cnt = np.empty(2 * tok.size, dtype=np.int64)
    cnt[0::2] = a_cnt
    cnt[1::2] = b_cnt
    dif = np.empty(2 * tok.size, dtype=np.int64)
    dif[0::2] = a_d
    dif[1::2] = b_d
    isabs = np.zeros(2 * tok.size, dtype=bool)
    isabs[1::2] = b_abs
    absval = np.zeros(2 * tok.size, dtype=np.int64)
    absval[1::2] = b_val
    # prepend the first value as an absolute slot; zero runs repeat the value before them,
    # so values can be accumulated per slot and expanded once at the end
    cnt = np.concatenate(([1], cnt))
    dif = np.concatenate(([0], dif))
    isabs = np.concatenate(([True], isabs))
    absval = np.concatenate(([first], absval))
    total = int(cnt.sum())
    if total != n_values:
        raise ValueError(f"16z payload decodes to {total} values, expected {n_values}")
    keep = cnt > 0
    cnt, dif, isabs, absval = cnt[keep], dif[keep], isabs[keep], absval[keep]
    # a run slot has diff 0, so its value is the value before it
    inc = np.where(isabs, 0, -dif)
    csum = np.cumsum(inc)
    seg = np.cumsum(isabs) - 1
    apos = np.flatnonzero(isabs)
    vals = (absval[apos][seg] + csum - csum[apos][seg]) & 0xFFFF
    if lut is not None:
        if vals.size and int(vals.max()) >= lut.size:
            raise ValueError(f"16zT index {int(vals.max())} outside its {lut.size}-entry table")
        vals = lut[vals]
    return np.repeat(vals.astype(np.uint16), cnt)


def encode_16z(values: np.ndarray, table: bool = True) -> bytes:
    """Encode uint16 values as ``16zT`` (``table=True``) or ``16zP``.

    Produces the bytes OpenNI2's recorder produces (``XnStreamCompress
    Depth16ZWithEmbTable``, when every value is below the stream's maximum)
    except in one corner it gets wrong: a final odd value after a run of
    zero-difference pairs, where it writes the two codes in the wrong order
    (harmless only when that last difference is zero); here the run comes
    first, as its decoder expects, unless the difference is zero.
    """
    v = np.ascontiguousarray(values, dtype=np.uint16).ravel()
    if v.size == 0:
        raise ValueError("cannot encode an empty frame")
    out_head = b""
    if table:
        present = np.bincount(v, minlength=0x10000) > 0
        uniq = np.flatnonzero(present)
        if uniq.size > 0x8000:
            raise ValueError(f"{uniq.size} distinct values: 16zT holds at most 32768")
        lut = np.cumsum(present) - 1
        idx = lut[v].astype(np.int32)
        out_head = struct.pack("<H", uniq.size) + uniq.astype("<u2").tobytes()
    else:
        idx = v.astype(np.int32)
    n = idx.size
    out_head += struct.pack("<H", int(idx[0]))
    if n == 1:
        return out_head
    d = idx[:-1] - idx[1:]  # last - current, for elements 1..n-1
    k = d.size
    small = np.abs(d) <= 6
    # rank of each small element within its run of small elements
    run_start = small & np.concatenate(([True], ~small[:-1]))
    ar = np.arange(k, dtype=np.int32)
    start_idx = np.maximum.accumulate(np.where(run_start, ar, 0))
    rank = ar - start_idx
    nxt_small = np.concatenate((small[1:], [False]))
    even = small & (rank % 2 == 0)
    pair = even & nxt_small  # a full nibble pair: this element and the next
    half = even & ~nxt_small  # odd run tail: pairs with the next large, or ends
    prev_half = np.concatenate(([False], half[:-1]))
    large = ~small
    # token kinds keyed by the element that starts them
    # pair: 1 byte; half+large (prev_half & large): starts at the half; half at end: 1 byte;
    # large after even run: 0xFF + value
    # token arrays indexed by the element that starts each token (L = 0: no token there)
    L = np.zeros(k, dtype=np.int32)
    B0 = np.zeros(k, dtype=np.int32)
    B1 = np.zeros(k, dtype=np.int32)
    dd = d + 6

    def large_bytes(e):
        de = d[e]
        sm = np.abs(de) <= 63
        lb0 = np.where(sm, de + 192, idx[e + 1] >> 8)
        lb1 = np.where(sm, 0, idx[e + 1] & 0xFF)
        return lb0, lb1, np.where(sm, 1, 2)

    p = np.flatnonzero(pair)
    L[p] = 1
    B0[p] = (dd[p] << 4) | dd[p + 1]
    h = np.flatnonzero(half)
    h_end = h[h == k - 1]
    h_mid = h[h < k - 1]
    L[h_end] = 1
    B0[h_end] = (dd[h_end] << 4) | 0x0D
    lb0, lb1, ll = large_bytes(h_mid + 1)
    L[h_mid] = 1 + ll
    B0[h_mid] = (dd[h_mid] << 4) | 0x0F
    B1[h_mid] = lb0
    B2 = np.zeros(k, dtype=np.int32)
    B2[h_mid] = lb1
    lone = np.flatnonzero(large & ~prev_half)
    lb0, lb1, ll = large_bytes(lone)
    L[lone] = 1 + ll
    B0[lone] = 0xFF
    B1[lone] = lb0
    B2[lone] = lb1
    tok = L > 0
    L, B0, B1, B2 = L[tok], B0[tok], B1[tok], B2[tok]
    # zero-difference pairs (0x66) in a row are run-length coded: 0xE0 + count (<= 15)
    z = (B0 == 0x66) & (L == 1)
    if z.any():
        zs = z & np.concatenate(([True], ~z[:-1]))
        zi = np.arange(z.size, dtype=np.int32)
        zstart = np.maximum.accumulate(np.where(zs, zi, 0))
        zr = zi - zstart  # rank within the run
        zend = z & np.concatenate((~z[1:], [True]))
        full = z & ((zr + 1) % 15 == 0)
        tail = zend & ((zr + 1) % 15 != 0)
        B0 = np.where(full, 0xEF, np.where(tail, 0xE0 + (zr + 1) % 15, B0))
        L = np.where(z & ~full & ~tail, 0, L)
        # OpenNI writes a final lone half before the pending run code; when the
        # half is a zero difference (0x6D) both orders decode alike, so match it.
        if z.size >= 2 and tail[-2] and B0[-1] == 0x6D and L[-1] == 1:
            B0[-2], B0[-1] = 0x6D, B0[-2]
    total = int(L.sum())
    out = np.zeros(total, dtype=np.uint8)
    pos = np.cumsum(L) - L
    m1 = L >= 1
    out[pos[m1]] = B0[m1]
    m2 = L >= 2
    out[pos[m2] + 1] = B1[m2]
    m3 = L >= 3
    out[pos[m3] + 2] = B2[m3]
    return out_head + out.tobytes()


# -- reader ----------------------------------------------------------------------


@dataclass
class OniStream:
    """One stream (node) of a recording and the index of its frames."""

    node_id: int
    name: str
    node_type: int
    codec: int
    properties: dict = field(default_factory=dict)
    header_frames: Optional[int] = None  # frame count written in NODE_ADDED (None if unset)
    header_max_timestamp: Optional[int] = None
    seek_table_position: int = 0
    removed: bool = False
    # frame index (filled while scanning)
    _offsets: list = field(default_factory=list, repr=False)  # payload offset
    _sizes: list = field(default_factory=list, repr=False)
    _timestamps: list = field(default_factory=list, repr=False)
    _frame_ids: list = field(default_factory=list, repr=False)
    _modes: list = field(default_factory=list, repr=False)  # (w, h, pixel format) per frame

    @property
    def kind(self) -> str:
        return NODE_KINDS.get(self.node_type, f"type{self.node_type}")

    @property
    def codec_name(self) -> str:
        c = self.codec
        return CODEC_NAMES.get(c, bytes([(c >> s) & 0xFF for s in (0, 8, 16, 24)]).decode("latin-1"))

    @property
    def mode(self) -> tuple:
        """(width, height, fps) from ``xnMapOutputMode`` (cropping applied)."""
        m = self.properties.get("xnMapOutputMode")
        w, h, fps = (0, 0, 0)
        if isinstance(m, bytes) and len(m) >= 12:
            w, h, fps = struct.unpack_from("<III", m)
        crop = self.cropping
        if crop is not None and crop[0]:
            w, h = crop[3], crop[4]
        return int(w), int(h), int(fps)

    @property
    def width(self) -> int:
        return self.mode[0]

    @property
    def height(self) -> int:
        return self.mode[1]

    @property
    def fps(self) -> int:
        return self.mode[2]

    @property
    def pixel_format(self) -> int:
        pf = self.properties.get("oniPixelFormat")
        if isinstance(pf, int):
            return pf
        xn = self.properties.get("xnPixelFormat")
        if self.node_type == NODE_DEPTH:
            return PF_DEPTH_1_MM
        if isinstance(xn, int):
            return _XN_TO_ONI_PIXEL_FORMAT.get(xn, 0)
        return PF_RGB888 if self.node_type == NODE_IMAGE else 0

    @property
    def fov(self) -> Optional[tuple]:
        f = self.properties.get("xnFOV")
        if isinstance(f, bytes) and len(f) >= 16:
            return struct.unpack_from("<dd", f)
        return None

    @property
    def cropping(self) -> Optional[tuple]:
        c = self.properties.get("xnCropping")
        if isinstance(c, bytes) and len(c) >= 12:
            return struct.unpack_from("<iHHHH", c)
        return None

    @property
    def mirror(self) -> Optional[bool]:
        m = self.properties.get("xnMirror")
        return bool(m) if isinstance(m, int) else None

    @property
    def max_depth(self) -> Optional[int]:
        m = self.properties.get("xnDeviceMaxDepth")
        return int(m) if isinstance(m, int) else None

    @property
    def intrinsics(self) -> Intrinsics:
        fh, fv = self.fov or DEFAULT_FOV
        return Intrinsics(self.width, self.height, float(fh), float(fv))

    def __len__(self) -> int:
        return len(self._offsets)

    @property
    def timestamps(self) -> np.ndarray:
        """Frame timestamps in microseconds."""
        return np.asarray(self._timestamps, dtype=np.uint64)

    @property
    def frame_ids(self) -> np.ndarray:
        return np.asarray(self._frame_ids, dtype=np.int64)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame plus one frame period."""
        ts = self._timestamps
        if not ts:
            return 0.0
        period = 1.0 / self.fps if self.fps else 0.0
        return (ts[-1] - ts[0]) / 1e6 + period

    @property
    def measured_rate(self) -> Optional[float]:
        ts = self._timestamps
        if len(ts) < 2 or ts[-1] == ts[0]:
            return None
        return (len(ts) - 1) / ((ts[-1] - ts[0]) / 1e6)


class OniReader:
    """Random access to the frames of an .oni file.

    ``OniReader(path)`` indexes the file; ``reader.depth`` / ``reader.color``
    are the first depth / colour :class:`OniStream`; ``read_depth(i)`` /
    ``read_color(i)`` decode frame i.  With ``strict=False`` (default) a
    damaged file is readable up to its last complete frame and ``fault``
    tells what is wrong; with ``strict=True`` the fault is raised (the
    exception's ``reader`` still reads the good frames).
    """

    def __init__(self, path, strict: bool = False):
        self.path = Path(path)
        self.fault: Optional[OniFormatError] = None
        self.streams: list = []
        self.version = (0, 0, 0, 0)
        self.ended = False  # an END record was found
        self.old_header = False
        try:
            self._f = open(self.path, "rb")
        except OSError as e:
            raise OniFormatError(self.path, f"cannot open: {e.strerror or e}") from None
        try:
            self._size = os.fstat(self._f.fileno()).st_size
            self._index()
        except OniFormatError:
            self._f.close()
            raise
        if strict and self.fault is not None:
            err = self.fault
            err.reader = self
            raise err

    # -- indexing --
    def _fail(self, problem, offset=None, frame=None, fatal=False):
        frames = sum(len(s) for s in self.streams if s.kind in ("depth", "color", "ir"))
        err = OniFormatError(self.path, problem, offset=offset, frame=frames if frame is None else frame)
        if fatal:
            raise err
        self.fault = err

    def _index(self) -> None:
        f = self._f
        head = f.read(_FILE_HDR.size)
        if len(head) == 0:
            raise OniFormatError(self.path, "empty file (not an .oni recording)", offset=0)
        if len(head) < 4 or head[:4] != FILE_MAGIC:
            raise OniFormatError(self.path, f"not an .oni recording (file starts with {head[:4]!r}, expected b'NI10')",
                                 offset=0)
        if len(head) < _FILE_HDR.size:
            raise OniFormatError(self.path, "file header truncated", offset=0)
        _, ma, mi, maint, build, self.max_timestamp, self.max_node_id = _FILE_HDR.unpack(head)
        self.version = (ma, mi, maint, build)
        if (ma, mi, maint, build) < (1, 0, 0, 4):
            raise OniFormatError(self.path, f"file format version {ma}.{mi}.{maint}.{build} is older than 1.0.0.4",
                                 offset=4)
        self.old_header = (ma, mi, maint, build) < (1, 0, 1, 0)
        hdr = _HDR_OLD if self.old_header else _HDR_NEW
        hsize = hdr.size
        by_id: dict = {}
        pos = _FILE_HDR.size
        size = self._size
        while True:
            if pos >= size:
                if not self.ended:
                    self._fail("file ends without an END record (recording interrupted?)", offset=pos)
                return
            f.seek(pos)
            raw = f.read(hsize)
            if len(raw) < hsize:
                if raw.strip(b"\0") == b"":
                    self._fail("file ends without an END record (recording interrupted?)", offset=pos)
                else:
                    self._fail(f"truncated record header ({len(raw)} of {hsize} bytes)", offset=pos)
                return
            magic, rtype, node_id, fields_size, payload_size, _undo = hdr.unpack(raw)
            if magic != RECORD_MAGIC:
                if raw.strip(b"\0") == b"" and self.ended:
                    return  # zero padding after END
                if raw.strip(b"\0") == b"":
                    rest = f.read(1 << 16)
                    if rest.strip(b"\0") == b"":
                        self._fail("zero bytes where a record should start (recording interrupted?)", offset=pos)
                        return
                self._fail(f"bad record magic 0x{magic:08X} (expected 'NIR\\0')", offset=pos)
                return
            if fields_size < hsize:
                self._fail(f"record fields size {fields_size} smaller than its header", offset=pos)
                return
            end = pos + fields_size + payload_size
            if end > size:
                self._fail(f"{RECORD_NAMES.get(rtype, hex(rtype))} record truncated: needs {end - pos} bytes, "
                           f"file has {size - pos}", offset=pos)
                return
            fields = f.read(fields_size - hsize) if fields_size > hsize else b""
            try:
                self._handle(rtype, node_id, fields, pos + fields_size, payload_size, by_id)
            except (struct.error, ValueError, UnicodeDecodeError, IndexError) as e:
                self._fail(f"malformed {RECORD_NAMES.get(rtype, hex(rtype))} record: {e}", offset=pos)
                return
            if rtype == REC_END:
                self.ended = True
                # anything after END is padding (or ignored)
                return
            pos = end

    @staticmethod
    def _string(fields: bytes, off: int):
        (n,) = struct.unpack_from("<I", fields, off)
        off += 4
        if off + n > len(fields):
            raise ValueError(f"string of {n} bytes overruns the record")
        s = fields[off:off + n].split(b"\0", 1)[0].decode("latin-1")
        return s, off + n

    def _handle(self, rtype, node_id, fields, payload_off, payload_size, by_id):
        if rtype in (REC_NODE_ADDED, REC_NODE_ADDED_1_0_0_5, REC_NODE_ADDED_1_0_0_4):
            name, off = self._string(fields, 0)
            ntype, codec = struct.unpack_from("<II", fields, off)
            off += 8
            st = OniStream(node_id=node_id, name=name, node_type=ntype, codec=codec)
            if rtype in (REC_NODE_ADDED, REC_NODE_ADDED_1_0_0_5):
                nf, mn, mx = struct.unpack_from("<IQQ", fields, off)
                off += 20
                st.header_frames = None if nf == 0xFFFFFFFF else nf
                st.header_max_timestamp = None if mx == 0xFFFFFFFFFFFFFFFF else mx
            if rtype == REC_NODE_ADDED:
                (st.seek_table_position,) = struct.unpack_from("<Q", fields, off)
            old = by_id.get(node_id)
            if old is not None and len(old):
                raise ValueError(f"node {node_id} added twice")
            by_id[node_id] = st
            if old is not None:
                self.streams.remove(old)
            self.streams.append(st)
        elif rtype in (REC_INT_PROPERTY, REC_REAL_PROPERTY, REC_STRING_PROPERTY, REC_GENERAL_PROPERTY):
            st = by_id.get(node_id)
            name, off = self._string(fields, 0)
            (n,) = struct.unpack_from("<I", fields, off)
            off += 4
            data = fields[off:off + n]
            if len(data) < n:
                raise ValueError(f"property {name!r} data overruns the record")
            if rtype == REC_INT_PROPERTY:
                value = struct.unpack_from("<q", data)[0] if n >= 8 else int.from_bytes(data, "little", signed=True)
            elif rtype == REC_REAL_PROPERTY:
                value = struct.unpack_from("<d", data)[0]
            elif rtype == REC_STRING_PROPERTY:
                value = data.split(b"\0", 1)[0].decode("latin-1")
            else:
                value = bytes(data)
            if st is not None:
                st.properties[name] = value
        elif rtype == REC_NEW_DATA:
            st = by_id.get(node_id)
            if st is None:
                raise ValueError(f"frame for unknown node {node_id}")
            ts, fid = struct.unpack_from("<QI", fields, 0)
            st._offsets.append(payload_off)
            st._sizes.append(payload_size)
            st._timestamps.append(ts)
            st._frame_ids.append(fid)
            w, h, _ = st.mode
            st._modes.append((w, h, st.pixel_format, st.codec))
        elif rtype == REC_NODE_REMOVED:
            st = by_id.get(node_id)
            if st is not None:
                st.removed = True
        # NODE_STATE_READY, NODE_DATA_BEGIN, SEEK_TABLE, END: nothing to index

    # -- access --
    def _first(self, kind) -> Optional[OniStream]:
        for s in self.streams:
            if s.kind == kind:
                return s
        return None

    @property
    def depth(self) -> Optional[OniStream]:
        return self._first("depth")

    @property
    def color(self) -> Optional[OniStream]:
        return self._first("color")

    def stream(self, kind_or_stream) -> OniStream:
        if isinstance(kind_or_stream, OniStream):
            return kind_or_stream
        s = self._first(kind_or_stream)
        if s is None:
            raise OniFormatError(self.path, f"recording has no {kind_or_stream} stream "
                                            f"(streams: {', '.join(x.name for x in self.streams) or 'none'})")
        return s

    def __len__(self) -> int:
        d = self.depth
        return len(d) if d is not None else 0

    def payload(self, stream, i: int) -> bytes:
        st = self.stream(stream)
        n = len(st)
        if not -n <= i < n:
            raise OniFormatError(self.path, f"{st.name} frame {i} out of range (recording has {n} frames)")
        i %= n
        self._f.seek(st._offsets[i])
        data = self._f.read(st._sizes[i])
        if len(data) != st._sizes[i]:
            raise OniFormatError(self.path, f"{st.name} frame data truncated", offset=st._offsets[i], frame=i)
        return data

    def read(self, stream, i: int) -> np.ndarray:
        """Frame i of a stream: (H, W) uint16 for depth/IR/gray16, (H, W, 3) uint8 for RGB."""
        st = self.stream(stream)
        data = self.payload(st, i)
        i %= len(st)
        w, h, pf, codec = st._modes[i]
        try:
            return self._decode(data, w, h, pf, codec)
        except ValueError as e:
            raise OniFormatError(self.path, f"{st.name} frame cannot be decoded: {e}",
                                 offset=st._offsets[i], frame=i) from None

    @staticmethod
    def _decode(data, w, h, pf, codec):
        if w <= 0 or h <= 0:
            raise ValueError("stream has no resolution (no xnMapOutputMode property)")
        if pf in (PF_DEPTH_1_MM, PF_DEPTH_100_UM, PF_SHIFT_9_2, PF_SHIFT_9_3, PF_GRAY16):
            n = w * h
            if codec == CODEC_NONE:
                if len(data) < 2 * n:
                    raise ValueError(f"{len(data)} bytes for a {w}x{h} uint16 frame")
                return np.frombuffer(data, dtype="<u2", count=n).reshape(h, w).astype(np.uint16)
            if codec in (CODEC_16ZT, CODEC_16Z):
                return decode_16z(data, n, table=codec == CODEC_16ZT).reshape(h, w)
            raise ValueError(f"unsupported depth codec {CODEC_NAMES.get(codec, hex(codec))}")
        if pf in (PF_RGB888, PF_GRAY8, PF_JPEG):
            ch = 1 if pf == PF_GRAY8 else 3
            if codec == CODEC_NONE:
                if len(data) < ch * w * h:
                    raise ValueError(f"{len(data)} bytes for a {w}x{h}x{ch} frame")
                a = np.frombuffer(data, dtype=np.uint8, count=ch * w * h)
                return a.reshape(h, w, ch) if ch == 3 else a.reshape(h, w)
            if codec == CODEC_JPEG or pf == PF_JPEG:
                try:
                    from PIL import Image  # optional
                except ImportError:
                    raise ValueError("JPEG colour frames need Pillow (pip install pillow)") from None
                img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
                return img
            raise ValueError(f"unsupported colour codec {CODEC_NAMES.get(codec, hex(codec))}")
        raise ValueError(f"unsupported pixel format {pf}")

    def read_depth(self, i: int) -> np.ndarray:
        return self.read("depth", i)

    def read_color(self, i: int) -> np.ndarray:
        return self.read("color", i)

    def skeleton_frame(self, i: int) -> SkeletonFrame:
        """Depth frame i as a SkeletonFrame (no skeleton: NaN positions, confidence 0)."""
        st = self.stream("depth")
        depth = self.read(st, i)
        j = len(KINECT_V1_JOINTS)
        ts = st._timestamps[i % len(st)]
        intr = st.intrinsics
        intr = Intrinsics(depth.shape[1], depth.shape[0], intr.fov_h, intr.fov_v)
        return SkeletonFrame(timestamp=ts / 1e6, positions=np.full((j, 3), np.nan), confidence=np.zeros(j),
                             frame_index=i % len(st), depth=depth, intrinsics=intr)

    def frames(self) -> Iterator[SkeletonFrame]:
        for i in range(len(self)):
            yield self.skeleton_frame(i)

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def read_oni_depth(path, strict: bool = True):
    """All depth frames of a recording: (frames (T, H, W) uint16, timestamps (T,) us, stream)."""
    with OniReader(path, strict=strict) as r:
        st = r.stream("depth")
        frames = np.stack([r.read(st, i) for i in range(len(st))]) if len(st) else np.zeros((0, st.height, st.width),
                                                                                               np.uint16)
        return frames, st.timestamps, st


# -- writer ----------------------------------------------------------------------


class _WStream:
    def __init__(self, node_id, node_type, codec, width, height, fps, pixel_format):
        self.node_id = node_id
        self.node_type = node_type
        self.codec = codec
        self.width, self.height, self.fps = width, height, fps
        self.pixel_format = pixel_format
        self.node_added_pos = 0
        self.node_added_len = 0
        self.frames = 0
        self.last_data_pos = 0
        self.last_ts = 0
        self.index: list = []  # (timestamp, seek pos)
        self.prop_pos: dict = {}


class OniWriter:
    """Write an .oni recording incrementally.

    ``OniWriter(path, width, height, fps, depth_codec="16zT",
    color=(w, h, fps) or None, fov=(h, v) radians, mirror=False)``; then
    ``write_depth(frame, timestamp_us)`` / ``write_color(rgb, timestamp_us)``
    and ``close()`` (or use it as a context manager).  Timestamps default to
    ``frame_number * 1e6 / fps``.  Every frame is one record written and
    flushed in one go, so a killed writer leaves a file readable up to its
    last complete frame.
    """

    def __init__(self, path, width: int, height: int, fps: int = 30, depth_codec: str = "16zT",
                 color: Optional[tuple] = None, fov: Optional[tuple] = None, mirror: bool = False,
                 max_depth: int = 10000, device_name: str = "Kinect Synth", color_fov: Optional[tuple] = None):
        codecs = {"NONE": CODEC_NONE, "16zT": CODEC_16ZT}
        if depth_codec not in codecs:
            raise MotionFileError(path, f"depth codec must be one of {sorted(codecs)}, got {depth_codec!r}")
        self.path = Path(path)
        self.fov = tuple(fov) if fov is not None else DEFAULT_FOV
        self.color_fov = tuple(color_fov) if color_fov is not None else self.fov
        self.mirror = bool(mirror)
        self.max_depth = int(max_depth)
        self.device_name = device_name
        try:
            self._f = open(self.path, "wb")
        except OSError as e:
            raise MotionFileError(self.path, f"cannot write: {e.strerror or e}") from None
        self._closed = False
        self._pos = 0
        self._write(_FILE_HDR.pack(FILE_MAGIC, 1, 0, 1, 0, 0xFFFFFFFFFFFFFFFF, 0))
        self.depth = _WStream(1, NODE_DEPTH, codecs[depth_codec], int(width), int(height), int(fps), PF_DEPTH_1_MM)
        self._streams = [self.depth]
        self.color = None
        if color is not None:
            cw, ch, cf = color
            self.color = _WStream(2, NODE_IMAGE, CODEC_NONE, int(cw), int(ch), int(cf), PF_RGB888)
            self._streams.append(self.color)
        for s in self._streams:
            self._emit_node(s)
        for s in self._streams:
            self._write(self._record(REC_NODE_STATE_READY, s.node_id))
            self._write(self._record(REC_NODE_DATA_BEGIN, s.node_id, struct.pack("<IQ", 0xFFFFFFFF,
                                                                                 0xFFFFFFFFFFFFFFFF)))
        self._f.flush()

    # -- low level --
    def _write(self, data: bytes) -> int:
        pos = self._pos
        self._f.write(data)
        self._pos += len(data)
        return pos

    @staticmethod
    def _record(rtype, node_id, fields=b"", payload=b"", undo=0) -> bytes:
        head = _HDR_NEW.pack(RECORD_MAGIC, rtype, node_id, _HDR_NEW.size + len(fields), len(payload), undo)
        return head + fields + payload

    @staticmethod
    def _str(s: str) -> bytes:
        b = s.encode("latin-1") + b"\0"
        return struct.pack("<I", len(b)) + b

    def _node_added(self, s: _WStream, frames, max_ts, seek_pos) -> bytes:
        fields = (self._str(NODE_NAMES[s.node_type]) + struct.pack("<IIIQQQ", s.node_type, s.codec, frames, 0, max_ts,
                                                                      seek_pos))
        return self._record(REC_NODE_ADDED, s.node_id, fields)

    def _prop(self, s: _WStream, name: str, data: bytes, rtype=REC_GENERAL_PROPERTY):
        fields = self._str(name) + struct.pack("<I", len(data)) + data
        undo = s.prop_pos.get(name, 0)
        s.prop_pos[name] = self._write(self._record(rtype, s.node_id, fields, undo=undo))

    def _int(self, s, name, value):
        self._prop(s, name, struct.pack("<q", int(value)), REC_INT_PROPERTY)

    def _emit_node(self, s: _WStream):
        rec = self._node_added(s, 0xFFFFFFFF, 0xFFFFFFFFFFFFFFFF, 0)
        s.node_added_pos = self._write(rec)
        s.node_added_len = len(rec)
        name = self.device_name.encode("latin-1")[:255]
        self._prop(s, "oniOriginalDevice", name + b"\0" * (256 - len(name)))
        bpp = 2 if s.pixel_format == PF_DEPTH_1_MM else 3
        self._int(s, "oniRequiredFrameSize", s.width * s.height * bpp)
        self._int(s, "xnIsGenerating", 1)
        if s.node_type == NODE_DEPTH:
            self._int(s, "xnDeviceMaxDepth", self.max_depth)
        self._int(s, "xnSupportedMapOutputModesCount", 1)
        mode = struct.pack("<III", s.width, s.height, s.fps)
        self._prop(s, "xnSupportedMapOutputModes", mode)
        self._prop(s, "xnMapOutputMode", mode)
        xn_pf = _ONI_TO_XN_PIXEL_FORMAT[s.pixel_format]
        self._prop(s, "xnSupportedPixelFormats", struct.pack("<I", 1 << (xn_pf - 1)))
        self._int(s, "xnPixelFormat", xn_pf)
        self._int(s, "oniPixelFormat", s.pixel_format)
        fov = self.fov if s.node_type == NODE_DEPTH else self.color_fov
        self._prop(s, "xnFOV", struct.pack("<dd", float(fov[0]), float(fov[1])))
        self._int(s, "Cropping", 1)
        self._prop(s, "xnCropping", struct.pack("<iHHHH", 0, 0, 0, 0, 0))
        self._int(s, "Mirror", 1)
        self._int(s, "xnMirror", 1 if self.mirror else 0)

    def _frame(self, s: _WStream, payload: bytes, timestamp_us):
        if self._closed:
            raise MotionFileError(self.path, "write after close")
        if timestamp_us is None:
            timestamp_us = int(round(s.frames * 1e6 / (s.fps or 30)))
        timestamp_us = int(timestamp_us)
        s.frames += 1
        fields = struct.pack("<QI", timestamp_us, s.frames)
        rec = self._record(REC_NEW_DATA, s.node_id, fields, payload, undo=s.last_data_pos)
        pos = self._write(rec)
        self._f.flush()
        s.last_data_pos = pos
        s.last_ts = timestamp_us
        s.index.append((timestamp_us, pos))

    def write_depth(self, depth, timestamp_us=None) -> None:
        """Append a depth frame ((H, W) uint16 millimetres)."""
        d = np.asarray(depth)
        if d.shape != (self.depth.height, self.depth.width):
            raise MotionFileError(self.path, f"depth frame {self.depth.frames}: shape {d.shape}, stream is "
                                             f"{self.depth.height}x{self.depth.width}")
        d = np.ascontiguousarray(d, dtype=np.uint16)
        if self.depth.codec == CODEC_16ZT:
            payload = encode_16z(d, table=True)
        else:
            payload = d.astype("<u2").tobytes()
        self._frame(self.depth, payload, timestamp_us)

    def write_color(self, rgb, timestamp_us=None) -> None:
        """Append a colour frame ((H, W, 3) uint8 RGB)."""
        if self.color is None:
            raise MotionFileError(self.path, "writer has no colour stream (pass color=(w, h, fps))")
        c = np.asarray(rgb)
        if c.shape != (self.color.height, self.color.width, 3):
            raise MotionFileError(self.path, f"colour frame {self.color.frames}: shape {c.shape}, stream is "
                                             f"{self.color.height}x{self.color.width}x3")
        self._frame(self.color, np.ascontiguousarray(c, dtype=np.uint8).tobytes(), timestamp_us)

    @property
    def frames_written(self) -> int:
        return self.depth.frames

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            for s in self._streams:
                self._write(self._record(REC_NODE_REMOVED, s.node_id, undo=s.node_added_pos))
                table = _SEEK_ENTRY.pack(0, 0, 0) + b"".join(_SEEK_ENTRY.pack(ts, 0, p) for ts, p in s.index)
                s.seek_pos = self._write(self._record(REC_SEEK_TABLE, s.node_id, payload=table))
            self._write(self._record(REC_END, 0))
            for s in self._streams:
                rec = self._node_added(s, s.frames, s.last_ts, s.seek_pos)
                assert len(rec) == s.node_added_len
                self._f.seek(s.node_added_pos)
                self._f.write(rec)
            self._f.seek(0)
            self._f.write(_FILE_HDR.pack(FILE_MAGIC, 1, 0, 1, 0, 0xFFFFFFFFFFFFFFFF, len(self._streams)))
        finally:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            if not self._closed:
                self._f.flush()  # leave a readable (unfinalised) file
        except Exception:
            pass


def write_oni(path, depth_frames, timestamps_us=None, fps: int = 30, depth_codec: str = "16zT",
              color_frames=None, fov=None, mirror: bool = False) -> Path:
    """Write whole arrays of frames ((T, H, W) uint16, optional (T, H, W, 3) uint8) to an .oni file."""
    depth_frames = np.asarray(depth_frames)
    t, h, w = depth_frames.shape
    color = None
    if color_frames is not None:
        color_frames = np.asarray(color_frames)
        color = (color_frames.shape[2], color_frames.shape[1], fps)
    with OniWriter(path, w, h, fps, depth_codec=depth_codec, color=color, fov=fov, mirror=mirror) as wr:
        for i in range(t):
            ts = None if timestamps_us is None else int(timestamps_us[i])
            wr.write_depth(depth_frames[i], ts)
            if color_frames is not None:
                wr.write_color(color_frames[i], ts)
    return Path(path)


def describe(path) -> dict:
    """Summary of a recording for ``scripts/inspect_recording.py``."""
    with OniReader(path) as r:
        out = {"path": str(r.path), "version": ".".join(map(str, r.version)), "ended": r.ended,
               "fault": str(r.fault) if r.fault else None, "streams": []}
        for s in r.streams:
            if s.kind == "device":
                continue
            out["streams"].append({
                "name": s.name, "kind": s.kind, "codec": s.codec_name, "frames": len(s),
                "header_frames": s.header_frames, "width": s.width, "height": s.height, "fps": s.fps,
                "pixel_format": s.pixel_format, "fov": s.fov, "mirror": s.mirror,
                "duration": s.duration, "measured_rate": s.measured_rate,
            })
        return out


# -- recording registry hook (scripts/inspect_recording.py) ----------------------------


def _inspect_options(parser) -> None:
    g = parser.add_argument_group(".oni recordings")
    g.add_argument("--checksums", action="store_true",
                   help=".oni: print the sum of the uint16 depth values of every frame")
    g.add_argument("--bench", action="store_true", help=".oni: measure depth decoding speed (frames/s)")


def inspect_oni(path, options: Optional[dict] = None) -> dict:
    """Facts about an .oni file for ``inspect_recording``: streams, frames, duration, rate, resolution, FOV."""
    options = options or {}
    import math
    import time

    with OniReader(path) as r:
        streams = {}
        for s in r.streams:
            if s.kind == "device":
                continue
            fov = s.fov
            rate = s.measured_rate
            streams[f"{s.name} (node {s.node_id})"] = {
                "kind": s.kind,
                "codec": s.codec_name,
                "frames": len(s),
                "frames in header": s.header_frames if s.header_frames is not None else "not finalised",
                "resolution": f"{s.width}x{s.height}",
                "nominal rate": f"{s.fps} fps",
                "measured rate": f"{rate:.3f} fps" if rate else "n/a",
                "duration": f"{s.duration:.3f} s",
                "field of view": (f"{math.degrees(fov[0]):.2f} x {math.degrees(fov[1]):.2f} deg" if fov
                                  else f"none in file (default {math.degrees(DEFAULT_FOV[0]):.1f} x "
                                       f"{math.degrees(DEFAULT_FOV[1]):.1f} deg used)"),
                "mirror": s.mirror,
            }
        out = {"oni version": ".".join(map(str, r.version)) + (" (OpenNI 1 record headers)" if r.old_header else ""),
               "streams": streams,
               "status": "complete" if r.fault is None else f"damaged: {r.fault}"}
        d = r.depth
        if options.get("checksums") and d is not None:
            out["depth checksums"] = {f"frame {i} (t={int(d._timestamps[i])} us)": int(r.read(d, i).sum(dtype=np.uint64))
                                      for i in range(len(d))}
        if options.get("bench") and d is not None and len(d):
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < 2.0:
                r.read(d, n % len(d))
                n += 1
            dt = time.perf_counter() - t0
            out["depth decode speed"] = f"{n / dt:.1f} frames/s ({d.codec_name}, {d.width}x{d.height})"
        return out


def _sniff(path, head: bytes) -> bool:
    return head[:4] == FILE_MAGIC


def register_formats(register) -> None:
    """Called by :mod:`.recordings`: the real .oni inspector (depth streams; no skeletons to load)."""
    from .recordings import FormatSpec, RecordingError

    def _inspect(path, options):
        try:
            return inspect_oni(path, options)
        except OniFormatError:
            raise
        except MotionFileError as e:  # pragma: no cover - other reader errors
            raise RecordingError(path, str(e)) from None

    register(FormatSpec("oni", "OpenNI .oni recording (depth/colour streams; skeletons need the OpenNI2 source "
                               "with NiTE2)", _sniff, None, (".oni",), inspect=_inspect,
                        add_arguments=_inspect_options, priority=40), replace=True)
