"""Provenance saved beside every result: which code made it.

Pure Python (git through a subprocess); no ROS, no numpy.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """Short git revision of the workspace (``-dirty`` with uncommitted changes to tracked
    files), or 'unknown' outside a checkout. Cached: the first call names the code a
    long-running process imported, not what the tree holds when it writes its results."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=5)
        rev = out.stdout.strip()
        if not rev:
            return "unknown"
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                capture_output=True, text=True, timeout=10)
        return rev + ("-dirty" if status.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
