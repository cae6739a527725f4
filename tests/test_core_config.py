"""ltr2_core.config and ltr2_core.sensors: the config dir, the sensor description the robot
reads, and the simulator's config built on it (same files, same values)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ltr2_core.config import apply_overrides, default_config_dir, flatten_overrides
from ltr2_core.se3 import invert
from ltr2_core.sensors import SensorConfig, load_sensor_config
from ltr2_sim.config import load_sim_config

REPO_CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_default_config_dir_is_the_repository_config(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("LTR2_CONFIG_DIR", raising=False)
    assert default_config_dir() == REPO_CONFIG
    monkeypatch.setenv("LTR2_CONFIG_DIR", "/somewhere/else")
    assert default_config_dir() == Path("/somewhere/else")


def test_sensor_config_is_the_simulators_sensors() -> None:
    sensors = load_sensor_config()
    sim = load_sim_config()
    assert isinstance(sensors, SensorConfig)
    for name in ("lidar", "radar", "base"):
        assert getattr(sensors, name).model_dump() == getattr(sim, name).model_dump()
    assert not hasattr(sensors, "pilot") and not hasattr(sensors, "world")


def test_sensor_overrides_and_extrinsics() -> None:
    sensors = load_sensor_config(REPO_CONFIG, flatten_overrides({"radar": {"doppler_sign": -1}}))
    assert sensors.radar.doppler_sign == -1.0
    ext = sensors.base.extrinsics
    T_lr = invert(ext.lidar.matrix()) @ ext.radar.matrix()
    np.testing.assert_allclose(T_lr @ invert(T_lr), np.eye(4), atol=1e-12)
    with pytest.raises(KeyError, match="unknown config key 'radar.no_such_key'"):
        load_sensor_config(overrides={"radar.no_such_key": 1})
    with pytest.raises(KeyError, match="unknown config key 'pilot.cruise_speed_mps'"):
        load_sensor_config(overrides={"pilot.cruise_speed_mps": 1.0})  # the simulator's, not a sensor's


def test_apply_overrides_with_prefix() -> None:
    tree = {"a": {"b": 1}, "c": 2}
    apply_overrides(tree, {"teach.a.b": 3, "c": 4}, prefix="teach")
    assert tree == {"a": {"b": 3}, "c": 4}
