"""Shared pytest setup: make every package's pure-Python core importable from the tree."""

from __future__ import annotations

import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
for _src in sorted((_ROOT / "src").glob("*/src"), reverse=True):
    if str(_src) not in sys.path:
        sys.path.insert(0, str(_src))


import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _unfreeze_the_collector():
    """A repeat freezes the garbage collector's view at its first localization (``repeat.
    freeze_gc_at_start``), which suits a process that runs one repeat. A test session runs
    hundreds: hand the frozen objects back after each test, so the session's cycles are
    collected as usual."""
    yield
    if gc.get_freeze_count():
        gc.unfreeze()
