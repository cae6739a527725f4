"""benchmarks/cmr_stage_times.py: every stage it times exists, and its timer counts a frame's
stages only inside ``register`` and refuses a table with a stage that never ran."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location(
        "cmr_stage_times", Path(__file__).resolve().parents[1] / "benchmarks" / "cmr_stage_times.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_timed_stage_is_a_function_the_pipeline_has(bench):
    for name, (module, attr) in bench.STAGES.items():
        owner = importlib.import_module(module)
        for part in attr.split("."):
            owner = getattr(owner, part, None)
            assert owner is not None, f"stage {name!r}: {module}.{attr} does not exist"
        assert callable(owner), name


def test_stages_count_only_inside_register_and_a_silent_stage_is_refused(bench, monkeypatch):
    timer = bench.StageTimer()
    stage = timer.wrap("yaw_search", lambda x: x + 1)
    register = timer.wrap_register(lambda x: stage(stage(x)))
    assert stage(0) == 1 and not timer.seconds  # outside a frame: not a frame's cost
    assert register(0) == 2 and register(5) == 7
    assert timer.frames == 2 and len(timer.seconds["yaw_search"]) == 4
    stages = dict(bench.STAGES)
    monkeypatch.setattr(bench, "STAGES", {"yaw_search": stages["yaw_search"]})
    table = bench.summarize(timer)
    assert table["yaw_search"]["calls_per_frame"] == 2
    assert table["yaw_search"]["ms_per_frame_mean"] <= table["register (whole frame)"]["ms_per_frame_mean"]
    monkeypatch.setattr(bench, "STAGES", {"yaw_search": stages["yaw_search"], "plane steps": stages["plane steps"]})
    with pytest.raises(SystemExit, match="never ran.*plane steps"):
        bench.summarize(timer)
