#!/usr/bin/env python3
"""Static check of roslaunch files (``.launch``) and rostest files (``.test``).

For every file, with the default values of its ``<arg>``s (plus any ``name:=value`` given
on the command line), it checks what ``roslaunch`` itself would reject before starting:

- the XML parses and its root is ``<launch>``;
- roslaunch's own loader accepts it: every ``<arg>`` used has a value, substitutions
  (``$(find pkg)``, ``$(arg x)``, ``$(dirname)``, ``$(env X)``...) resolve, every
  ``<include>``d file exists and gets only args it declares, every ``<rosparam file=...>``
  and ``<param textfile=...>`` exists, node names are unique;
- every ``<node>``/``<test>`` names a package that rospack finds and a type that resolves
  to an executable file in it (the one roslaunch would start), whose ``#!`` interpreter
  exists.

Branches switched off by ``if``/``unless`` with the default args are not checked; pass
``name:=value`` to check them (e.g. ``rviz:=true``).

Usage: check_launch.py [PATH...] [name:=value...]
PATHs are files or directories (searched for *.launch and *.test); the default is the
workspace's launch/, src/*/launch/ and tests/rostest/. Run it in the workspace
environment (scripts/env.sh) so that rospack finds the workspace packages.
Exit status: 0 when every file passes, 1 otherwise, 2 on bad usage.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path
from xml.dom import minidom
from xml.parsers.expat import ExpatError

ROOT = Path(__file__).resolve().parent.parent


def default_paths() -> list[Path]:
    paths = [ROOT / "launch", *sorted((ROOT / "src").glob("*/launch")), ROOT / "tests" / "rostest"]
    return [p for p in paths if p.is_dir()]


def collect(paths: list[Path]) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            files.extend(sorted(q for q in p.rglob("*") if q.suffix in (".launch", ".test")))
        else:
            files.append(p)
    return files


def _interpreter_error(path: str) -> str | None:
    """Return why the ``#!`` line of an executable cannot run, or None when it can."""
    try:
        with open(path, "rb") as fh:
            head = fh.readline(512)
    except OSError as e:
        return f"cannot read {path}: {e}"
    if not head.startswith(b"#!"):
        return None  # a binary, or a script exec'd by the kernel's default
    parts = head[2:].decode(errors="replace").split()
    if not parts:
        return f"{path}: empty #! line"
    interp, rest = parts[0], parts[1:]
    if os.path.basename(interp) == "env" and rest:
        prog = [r for r in rest if not r.startswith("-")]
        if prog and shutil.which(prog[0]) is None:
            return f"{path}: #! interpreter '{prog[0]}' is not on PATH"
        return None
    if not os.access(interp, os.X_OK):
        return f"{path}: #! interpreter '{interp}' does not exist or is not executable"
    return None


def check_file(path: Path, cli_args: list[str]) -> list[str]:
    """Return the list of problems found in one launch/test file (empty when it passes)."""
    import roslaunch.config
    import roslaunch.core
    import rospkg
    from roslib.packages import find_node

    if not path.is_file():
        return [f"{path}: no such file"]
    try:
        dom = minidom.parse(str(path))
    except ExpatError as e:
        return [f"{path}: invalid XML: {e}"]
    if dom.documentElement.tagName != "launch":
        return [f"{path}: root element is <{dom.documentElement.tagName}>, not <launch>"]

    try:
        # The same loader roslaunch and rostest use (it also loads roscore.xml and assigns
        # machines); args come from the tuple, not from sys.argv.
        config = roslaunch.config.load_config_default(
            [(str(path), ["check_launch", *cli_args])], None, verbose=False
        )
    except roslaunch.core.RLException as e:
        return [f"{path}: {e}"]
    except Exception as e:  # noqa: BLE001 - roslaunch raises a zoo of exceptions
        return [f"{path}: {type(e).__name__}: {e}"]

    errors = [f"{path}: {err}" for err in config.config_errors]
    rospack = rospkg.RosPack()
    for node in [*config.nodes, *config.tests]:
        what = "test" if node in config.tests else "node"
        label = f"<{what} pkg={node.package!r} type={node.type!r} name={node.name!r}>"
        try:
            rospack.get_path(node.package)
        except rospkg.ResourceNotFound:
            errors.append(f"{path}: {label}: package '{node.package}' not found by rospack")
            continue
        try:
            matches = find_node(node.package, node.type, rospack=rospack)
        except Exception as e:  # noqa: BLE001
            errors.append(f"{path}: {label}: {e}")
            continue
        if not matches:
            errors.append(
                f"{path}: {label}: no executable '{node.type}' in package '{node.package}' "
                "(missing, not chmod +x, or catkin_make not re-run)"
            )
            continue
        bad = _interpreter_error(matches[0])
        if bad:
            errors.append(f"{path}: {label}: {bad}")
    return errors


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Extra name:=value arguments are passed to every file as roslaunch args.",
    )
    parser.add_argument("paths", nargs="*", help="launch/test files or directories")
    parser.add_argument("-q", "--quiet", action="store_true", help="print failures only")
    ns, rest = parser.parse_known_args(argv)
    cli_args = [a for a in [*ns.paths, *rest] if ":=" in a]
    bad_opts = [a for a in rest if ":=" not in a]
    if bad_opts:
        parser.error(f"unknown arguments: {' '.join(bad_opts)}")
    paths = [Path(p) for p in ns.paths if ":=" not in p] or default_paths()

    files = collect(paths)
    if not files:
        print(
            "check_launch: no .launch or .test files found in " + ", ".join(str(p) for p in paths),
            file=sys.stderr,
        )
        return 0

    failed = 0
    for f in files:
        errors = check_file(f, cli_args)
        if errors:
            failed += 1
            print(f"FAIL {f}")
            for e in errors:
                print("    " + e.replace("\n", "\n    "))
        elif not ns.quiet:
            print(f"ok   {f}")
    print(f"check_launch: {len(files) - failed} of {len(files)} files ok")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
