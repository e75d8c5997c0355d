"""JSON text from users' files (map files, takes), parsed so that every fault is a ``json.JSONDecodeError``.

``json.loads`` has two faults of its own besides: an integer of more than
``sys.get_int_max_str_digits()`` digits (4300) is a ``ValueError`` and arrays
or objects nested thousands deep a ``RecursionError``, neither with a line.
:func:`loads` reads such an integer as the float it is (``inf`` when beyond
float range: an absurd number, as ``1e999`` is) and reports the nesting as a
``JSONDecodeError`` at the line where it gets too deep, so that a reader's
one ``except json.JSONDecodeError`` gives its file and line.
"""

from __future__ import annotations

import json

MAX_DEPTH = 500  # nesting reported at this depth (Python's JSON decoder stops near 1000)


def _int(text: str):
    try:
        return int(text)
    except ValueError:  # too many digits for Python to convert
        return float(text)


def _too_deep_at(text: str) -> int:
    """Where the nesting of ``text`` first goes past :data:`MAX_DEPTH` (outside strings), else 0."""
    depth, in_string, escaped = 0, False, False
    for i, ch in enumerate(text):
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return i
        elif ch in "]}":
            depth -= 1
    return 0


def loads(text: str, **kw):
    """``json.loads(text, **kw)`` whose every fault is a ``json.JSONDecodeError`` (see the module docstring)."""
    kw.setdefault("parse_int", _int)
    try:
        return json.loads(text, **kw)
    except RecursionError:
        raise json.JSONDecodeError(f"arrays or objects nested more than {MAX_DEPTH} deep", text,
                                   _too_deep_at(text)) from None
