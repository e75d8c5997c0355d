"""What a setting a user gives may be: a whole number, a number or a flag within its range.

One rule per setting (the synthesis options of :data:`synthesis.OPTION_RULES`, the
evaluation's and the downloader's arguments), so a bad value is refused where it comes
in, with the setting's name and what it must be, never deep inside numpy.  ``accept``
gives the value as the setting's type (``3.0`` as ``3``, a list as a tuple) or None;
``parse`` does the same from a command line's text; ``wants`` says what is accepted.

Standard library only: the downloader (core/fetch.py) runs without numpy.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass


def _scalar(value):
    """A numpy scalar or 0-d array as the Python value it holds; anything else as it is."""
    if type(value).__module__ == "numpy" and getattr(value, "ndim", None) == 0:
        return value.item()
    return value


def _real(value):
    """``value`` as a finite float, or None: bools and strings are not numbers here."""
    value = _scalar(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    v = float(value)
    return v if math.isfinite(v) else None


def _text_number(text):
    try:
        return float(str(text).strip())
    except ValueError:
        return None


@dataclass(frozen=True)
class Whole:
    """A whole number from ``lo`` (to ``hi`` when given)."""

    lo: int = 0
    hi: int | None = None

    @property
    def wants(self) -> str:
        return f"a whole number from {self.lo} to {self.hi}" if self.hi is not None else \
            f"a whole number >= {self.lo}"

    def accept(self, value):
        v = _real(value)
        if v is None or v != int(v) or v < self.lo or (self.hi is not None and v > self.hi):
            return None
        return int(v)

    def parse(self, text):
        v = _text_number(text)
        return None if v is None else self.accept(v)


@dataclass(frozen=True)
class Number:
    """A finite number from ``lo`` (``lo`` itself excluded when ``above``) to ``hi``."""

    lo: float | None = None
    hi: float | None = None
    above: bool = False

    @property
    def wants(self) -> str:
        return "a number" + self.range_text()

    def range_text(self) -> str:
        low = "" if self.lo is None else f" {'>' if self.above else '>='} {self.lo:g}"
        if self.hi is None:
            return low
        if self.lo is not None and not self.above:
            return f" from {self.lo:g} to {self.hi:g}"
        return f"{low} and <= {self.hi:g}" if low else f" <= {self.hi:g}"

    def accept(self, value):
        v = _real(value)
        if v is None or (self.lo is not None and (v <= self.lo if self.above else v < self.lo)) \
                or (self.hi is not None and v > self.hi):
            return None
        return v

    def parse(self, text):
        v = _text_number(text)
        return None if v is None else self.accept(v)


@dataclass(frozen=True)
class Flag:
    """True or False (not 0 / 1, not a string)."""

    wants = "true or false"

    def accept(self, value):
        value = _scalar(value)
        return value if isinstance(value, bool) else None

    def parse(self, text):
        return {"true": True, "false": False}.get(str(text).strip().lower())


@dataclass(frozen=True)
class Numbers:
    """A list of numbers, each as ``each`` says (empty allowed), as a tuple."""

    each: Number

    @property
    def wants(self) -> str:
        return f"a list of numbers{self.each.range_text()} (or an empty list)"

    def accept(self, value):
        if getattr(value, "ndim", None) == 1 and hasattr(value, "tolist"):  # a numpy vector
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            return None
        out = tuple(self.each.accept(v) for v in value)
        return None if any(v is None for v in out) else out

    def parse(self, text):
        return self.accept([_text_number(t) for t in str(text).split(",") if t.strip()])


def shown(value) -> str:
    """A value as a message quotes it: ``0``, ``1.5``, ``'abc'``, ``nan`` (numpy scalars as plain numbers)."""
    value = _scalar(value)
    if type(value).__module__ == "numpy" and hasattr(value, "tolist"):  # an array
        value = value.tolist()
    return repr(value)
