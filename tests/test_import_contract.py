"""The import contract (.importlinter) holds on the tree, and fails on an arrow upward or a circle."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ltr2_core", "ltr2_gtsam", "ltr2_cmr", "ltr2_sim", "ltr2_ros")


def _lint(src_root: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.skip("import-linter is not installed")
    path = ":".join(str(src_root / p / "src") for p in PACKAGES)
    return subprocess.run([exe, "--no-cache", str(ROOT / ".importlinter")], capture_output=True, text=True,
                          timeout=120, env={"PYTHONPATH": path, "PATH": "/usr/bin:/bin"}, cwd=src_root)


def _copy_tree(tmp_path: Path) -> Path:
    dst = tmp_path / "src"
    for p in PACKAGES:
        shutil.copytree(ROOT / "src" / p / "src", dst / p / "src", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def test_the_tree_keeps_the_contract():
    out = _lint(ROOT / "src")
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


@pytest.mark.parametrize(("module", "line", "contract"), [
    ("ltr2_gtsam/src/ltr2_gtsam/route_db.py", "import ltr2_cmr.adapters", "Floors"),
    ("ltr2_ros/src/ltr2_ros/repeat_node.py", "import ltr2_sim.world", "Nothing a robot runs imports the simulator"),
    ("ltr2_core/src/ltr2_core/se3.py", "import ltr2_core.metrics", "No import circles"),
])
def test_an_arrow_upward_or_a_circle_breaks_it(tmp_path, module, line, contract):
    src = _copy_tree(tmp_path)
    f = src / module
    f.write_text(f.read_text() + f"\n{line}  # injected\n")
    out = _lint(src)
    assert out.returncode != 0
    assert f"{contract}" in out.stdout and "BROKEN" in out.stdout


@pytest.mark.parametrize("package", PACKAGES)
def test_each_package_xml_declares_the_workspace_packages_it_imports(package):
    """catkin installs a package with its exec_depends: every ltr2_* it imports must be one."""
    import re
    import xml.etree.ElementTree as ET

    root = ROOT / "src" / package
    declared = {e.text for e in ET.parse(root / "package.xml").getroot().iter("exec_depend")}
    used = set()
    for f in (root / "src").rglob("*.py"):
        used |= set(re.findall(r"^\s*(?:from|import) (ltr2_[a-z]+)", f.read_text(), re.M))
    used.discard(package)
    assert used <= declared, f"{package}/package.xml lacks exec_depend {sorted(used - declared)}"
