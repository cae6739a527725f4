"""Every roslaunch file (and rostest file) passes scripts/check_launch.py with its default args.

The check runs in a subprocess through scripts/env.sh so that rospack sees the workspace
packages (devel/setup.bash) whatever environment pytest itself was started in.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILES = sorted(
    [
        *(ROOT / "launch").glob("*.launch"),
        *(ROOT / "src").glob("*/launch/*.launch"),
        *(ROOT / "tests" / "rostest").glob("*.test"),
    ]
)


def _run_check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            str(ROOT / "scripts" / "env.sh"),
            "python3",
            str(ROOT / "scripts" / "check_launch.py"),
            str(path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_launch_dir_exists() -> None:
    assert (ROOT / "launch").is_dir(), "the workspace's launch/ directory is missing"


@pytest.mark.ros
@pytest.mark.parametrize("path", LAUNCH_FILES, ids=[str(p.relative_to(ROOT)) for p in LAUNCH_FILES])
def test_launch_file_checks(path: Path) -> None:
    proc = _run_check(path)
    assert proc.returncode == 0, f"check_launch failed for {path}:\n{proc.stdout}{proc.stderr}"
