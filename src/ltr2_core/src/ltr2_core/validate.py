"""Checks at the door: argparse types and value checks whose errors are one line naming the range.

``argparse`` already prefixes a type's error with the flag (``argument --length: ...``), so
the types here only say what is allowed. Every number is checked finite: ``inf`` and ``nan``
parse as floats in Python and would otherwise switch a bound off silently.

Pure Python: no ROS, no numpy.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path


def number(kind: type = float, *, gt: float | None = None, ge: float | None = None, le: float | None = None,
           lt: float | None = None, off: float | None = None) -> Callable[[str], float | int]:
    """An argparse type: a finite ``kind`` (float or int) inside the given bounds.

    ``off`` is a documented value that means "off" (for example 0 for "no limit"); it is
    accepted outside the bounds.
    """
    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if off is not None and value == off:
            return value
        if not math.isfinite(float(value)):
            raise argparse.ArgumentTypeError(f"{text!r} must be finite")
        problem = out_of_range(float(value), gt=gt, ge=ge, le=le, lt=lt)
        if problem:
            hint = f" ({off:g} means off)" if off is not None else ""
            raise argparse.ArgumentTypeError(f"{text} {problem}{hint}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its "invalid <type> value" fallback
    return parse


def out_of_range(value: float, *, gt: float | None = None, ge: float | None = None, le: float | None = None,
                 lt: float | None = None) -> str:
    """Why ``value`` is outside the bounds ("must be > 0"), or "" when it is inside."""
    if gt is not None and not value > gt:
        return f"must be > {gt:g}"
    if ge is not None and not value >= ge:
        return f"must be >= {ge:g}"
    if lt is not None and not value < lt:
        return f"must be < {lt:g}"
    if le is not None and not value <= le:
        return f"must be <= {le:g}"
    return ""


def existing_file(text: str) -> Path:
    """An argparse type: a path to an existing regular file."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{text}: not a regular file")
    return p
