"""benchmarks/cmr_stage_times.py: every stage it times exists, and its timer counts a frame's
stages only inside ``register``, lists a switched-off stage with no calls and refuses a table
without a stage every frame runs."""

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


def test_stages_count_only_inside_register_and_a_missing_required_stage_is_refused(bench):
    timer = bench.StageTimer()
    search = timer.wrap("yaw_search", lambda x: x + 1)
    register = timer.wrap_register(lambda x: search(search(x)))
    assert search(0) == 1 and not timer.seconds  # outside a frame: not a frame's cost
    assert register(0) == 2 and register(5) == 7
    assert timer.frames == 2 and len(timer.seconds["yaw_search"]) == 4
    with pytest.raises(SystemExit, match="never ran: network call"):
        bench.summarize(timer)
    for name in bench.REQUIRED[1:]:  # as if the network had run once per frame
        timer.seconds[name] = [0.001, 0.002]
    table = bench.summarize(timer)
    assert table["yaw_search"]["calls_per_frame"] == 2
    assert table["yaw_search"]["ms_per_frame_mean"] <= table["register (whole frame)"]["ms_per_frame_mean"]
    assert table["forward_radar"]["ms_per_frame_mean"] == pytest.approx(1.5)
    assert table["plane steps"] == {"ms_per_frame_mean": 0.0, "ms_per_call_median": 0.0, "calls_per_frame": 0.0}
