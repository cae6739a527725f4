"""Configuration schema of the simulator, loaded from ``config/*.yaml``.

The sensors and the base are the robot's own description (:mod:`ltr2_core.sensors`); this
module adds what only the simulator has (its pilot, its world, its clocks). ``load_sim_config``
reads ``config/sim.yaml`` and the sensor files it names, and applies dotted-key overrides
(``{"radar.fading_sigma_db": 6}``) from the CLI or launch arguments.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from ltr2_core.config import build_model, default_config_dir, read_yaml
from ltr2_core.sensors import BaseConfig, LidarConfig, RadarConfig, read_sensor_files

#: the shortest and the longest route the simulator drives (``--length``): the scenarios'
#: paths need 10 m; 100 km is twenty times the large-scale scenario, and a bag of it with the
#: LiDAR would take over a terabyte
MIN_ROUTE_LENGTH_M = 10.0
MAX_ROUTE_LENGTH_M = 100_000.0


class _Model(BaseModel):
    """Every simulator setting refuses unknown keys, NaN and infinities."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class PilotConfig(_Model):
    cruise_speed_mps: float = Field(1.2, gt=0.0)
    speed_variation_mps: float = Field(0.15, ge=0.0)
    lateral_wobble_m: float = Field(0.12, ge=0.0)
    wobble_wavelength_m: float = Field(14.0, gt=0.0)
    lookahead_m: float = Field(1.6, gt=0.0)
    max_lateral_accel_mps2: float = Field(0.6, gt=0.0)
    stops_per_100m: float = Field(0.6, ge=0.0)
    stop_duration_s: tuple[float, float] = (1.5, 4.0)  #: (shortest, longest) stop, drawn uniformly
    end_tolerance_m: float = Field(0.5, gt=0.0)

    @field_validator("stop_duration_s")
    @classmethod
    def _durations(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= v[0] <= v[1]:
            raise ValueError(f"stop_duration_s must be (shortest, longest) with 0 <= shortest <= longest, got {v}")
        return v


class WorldConfig(_Model):
    terrain_cell_m: float = Field(2.0, gt=0.0)
    terrain_margin_m: float = Field(60.0, ge=0.0)
    path_clearance_m: float = Field(1.4, ge=0.0)


class SimConfig(_Model):
    physics_dt_s: float = Field(0.01, gt=0.0)  #: the base's integration step
    ground_truth_rate_hz: float = Field(50.0, gt=0.0)
    lidar: LidarConfig
    radar: RadarConfig
    base: BaseConfig
    pilot: PilotConfig = PilotConfig()
    world: WorldConfig = WorldConfig()


def load_sim_config(
    config_dir: Path | str | None = None, overrides: dict[str, Any] | None = None
) -> SimConfig:
    """Load ``sim.yaml`` plus the sensor files it names; apply dotted overrides
    (:func:`ltr2_core.config.build_model`). What ``sim.yaml`` leaves out is the model's default."""
    root = Path(config_dir) if config_dir else default_config_dir()
    raw = read_yaml(root / "sim.yaml")
    tree: dict[str, Any] = {key: raw[key] for key in ("physics_dt_s", "ground_truth_rate_hz", "pilot", "world")
                            if key in raw}
    tree.update(read_sensor_files(root, raw))
    return build_model(SimConfig, tree, overrides)
