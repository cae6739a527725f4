"""The typed results of the closed and open loops: ``to_json`` is ``results.json``'s content,
its keys in the file's order, so a run writes the same bytes whatever reads its attributes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from ltr2_ros.closed_loop import ClosedLoopResult
from ltr2_ros.openloop import OpenLoopResult

CLOSED_LOOP_KEYS = [
    "benchmark", "scenario", "seed", "length_m", "method", "mode", "route", "route_nodes", "success", "failure",
    "route_length_m", "max_run_distance_m", "end_distance_m", "ate_m", "ate_std_m", "yae_deg", "yae_std_deg",
    "ate_max_m", "localization_error_m", "registration_hz", "registration_accept_rate", "max_weak_axis_m",
    "latency_ms_median", "latency_ms_p95", "latency_ms_max", "frames", "sim_seconds", "wall_seconds", "states",
    "rejected_frames", "dropped_points", "resets", "checkpoint", "recorded_run", "config", "registration",
    "closed_loop", "git_revision",
]
OPENLOOP_KEYS = [
    "benchmark", "scenario", "seed", "length_m", "pairs", "teach_lidar_frames_used", "methods", "results",
    "doppler", "bound", "wall_seconds", "checkpoints", "bags", "git_revision", "config",
]


def _filled(cls: type) -> object:
    """An instance with every required field set to a distinct value (its name)."""
    return cls(**{f.name: f.name for f in dataclasses.fields(cls)
                  if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING})


def test_closed_loop_result_json_has_todays_keys_in_order():
    r = _filled(ClosedLoopResult)
    data = r.to_json()
    assert list(data) == CLOSED_LOOP_KEYS
    assert data["benchmark"] == "closed_loop_repeat"
    assert all(data[k] == k for k in CLOSED_LOOP_KEYS[1:])  # the values as held, none converted


def test_closed_loop_result_shares_the_config_dict_it_was_given():
    cfg = {"route": "r.db", "overrides": {"tracking.speed_mps": 0.5}}
    r = dataclasses.replace(_filled(ClosedLoopResult), closed_loop=cfg)
    assert r.to_json()["closed_loop"] is cfg  # what results.json held before: the config's own dict


def test_openloop_result_json_has_todays_keys_in_order_and_no_arrays():
    r = dataclasses.replace(_filled(OpenLoopResult), bound={"rte_xy_m": 0.01}, raw={}, T_true=np.eye(4)[None],
                            bound_rows=np.zeros((1, 3)))
    data = r.to_json()
    assert list(data) == OPENLOOP_KEYS
    assert data["benchmark"] == "openloop" and data["bound"] == {"rte_xy_m": 0.01}


def test_openloop_result_without_the_bound_leaves_its_key_out():
    r = dataclasses.replace(_filled(OpenLoopResult), raw={}, T_true=np.eye(4)[None], bound_rows=np.zeros((0, 3)))
    assert r.bound is None
    assert list(r.to_json()) == [k for k in OPENLOOP_KEYS if k != "bound"]
    json.dumps(r.to_json())  # the per-pair arrays stay out of the JSON
