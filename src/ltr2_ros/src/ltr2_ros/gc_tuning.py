"""Garbage-collector tuning for a process that runs one repeat.

Beyond the paper: a full collection with torch, a route and a simulator loaded walks ~300 k
objects and takes 35-120 ms inside whichever radar frame triggers it (measured), so the
start-up's objects are frozen out of the collector once start-up is over
(``repeat.freeze_gc_at_start``).
"""

from __future__ import annotations

import gc

__all__ = ["freeze_startup_objects"]


def freeze_startup_objects() -> int:
    """Collect, then move every object alive to the collector's permanent generation.

    Python's full (generation-2) collections walk every tracked object; with torch, a route
    and a simulator loaded that is ~300 k objects and 35-120 ms, spent inside whichever radar
    frame triggers it. Frozen objects are still freed by reference counting; only a cycle
    among them is never collected, so freeze once, when start-up is over. Returns the number
    frozen.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
