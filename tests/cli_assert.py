"""Assertions shared by the CLI tests: a refused command ends with one ``ltr2: error:`` line."""

from __future__ import annotations

import subprocess


def one_line_error(out: subprocess.CompletedProcess, *needles: str, code: int = 2) -> str:
    """A refused command: exit status ``code`` (2: the CLI's, see ltr2_sim.cli.report_error) and a
    single ``ltr2: error:`` line on stderr holding every needle; returns that line."""
    assert out.returncode == code, (out.returncode, out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("ltr2: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]
