"""Configuration schema of the simulator, loaded from ``config/*.yaml``.

One pydantic model per component; ``load_sim_config`` reads ``config/sim.yaml`` and the
sensor files it names, and applies dotted-key overrides (``{"radar.fading_sigma_db": 6}``)
from the CLI or launch arguments.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ltr2_gtsam.se3 import from_xyz_rpy

#: the shortest and the longest route the simulator drives (``--length``): the scenarios'
#: paths need 10 m; 100 km is twenty times the large-scale scenario, and a bag of it with the
#: LiDAR would take over a terabyte
MIN_ROUTE_LENGTH_M = 10.0
MAX_ROUTE_LENGTH_M = 100_000.0


class _Model(BaseModel):
    """Every simulator setting refuses unknown keys, NaN and infinities."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class LidarFieldNames(_Model):
    """PointCloud2 field names the LiDAR adapter reads (``None``: the message has none)."""

    x: str = "x"
    y: str = "y"
    z: str = "z"
    intensity: str | None = "intensity"
    ring: str | None = "ring"
    timestamp: str | None = "timestamp"


class RadarFieldNames(_Model):
    """PointCloud2 field / PointCloud channel names the radar adapters read."""

    x: str = "x"
    y: str = "y"
    z: str = "z"
    doppler: str = "Doppler"
    power: str | None = "Power"


class LidarConfig(_Model):
    name: str
    topic: str = "/rslidar_points"
    frame_id: str = "rslidar"
    layout: Literal["XYZIRT", "XYZI"] = "XYZIRT"  #: ltr2_sim.layouts.LIDAR_LAYOUTS
    width_is_rings: bool = True
    rate_hz: float = Field(10.0, gt=0.0)
    columns: int = Field(1800, ge=1)
    min_range_m: float = Field(0.4, ge=0.0)
    max_range_m: float = Field(150.0, gt=0.0)
    range_noise_m: float = Field(0.02, ge=0.0)  #: 1-sigma range noise (0: exact ranges)
    ring_elevations_deg: list[float] = Field(min_length=1)
    intensity_scale: float = Field(2500.0, gt=0.0)
    atmospheric_alpha_per_km: float = Field(0.03, ge=0.0)
    dropout_probability: float = Field(0.01, ge=0.0, le=1.0)
    min_detectable_intensity: float = Field(0.05, ge=0.0)
    smoke_extinction_per_m: float = Field(0.6, ge=0.0)
    smoke_early_return_probability: float = Field(0.7, ge=0.0, le=1.0)
    smoke_return_intensity: float = Field(4.0, ge=0.0)
    # driver adapter (ltr2_cmr.adapters); the simulator does not read these
    field_names: LidarFieldNames = LidarFieldNames()
    timestamp_mode: Literal["absolute", "relative", "auto"] = "absolute"
    timestamp_scale: float = Field(1.0, gt=0.0)
    check_frame_id: bool = True

    @model_validator(mode="after")
    def _ranges(self) -> LidarConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m ({self.min_range_m:g}) must be below max_range_m ({self.max_range_m:g})")
        return self


class RadarConfig(_Model):
    name: str
    topic: str = "/radar_enhanced_pcl"
    topic_pcl2: str = "/radar_enhanced_pcl2"
    frame_id: str = "oculii"
    rate_hz: float = Field(14.0, gt=0.0)
    doppler_sign: float = 1.0  #: +1 or -1: the driver's sign of a closing target's Doppler
    fov_azimuth_deg: float = Field(113.0, gt=0.0, le=360.0)
    fov_elevation_deg: float = Field(45.0, gt=0.0, le=180.0)
    max_range_m: float = Field(120.0, gt=0.0)
    min_range_m: float = Field(1.0, ge=0.0)
    range_resolution_m: float = Field(0.86, gt=0.0)
    azimuth_resolution_deg: float = Field(0.5, gt=0.0)
    elevation_resolution_deg: float = Field(1.0, gt=0.0)
    ray_azimuth_step_deg: float = Field(0.6, gt=0.0)
    ray_elevation_step_deg: float = Field(1.2, gt=0.0)
    points_budget: int = Field(320, ge=1)
    antenna_rolloff_db: float = Field(10.0, ge=0.0)  #: power lost at the field of view's edge
    power_constant_db: float = 95.0
    detection_threshold_db: float = 8.0
    fading_sigma_db: float = Field(4.0, ge=0.0)  #: 1-sigma log-normal fading (0: none)
    doppler_noise_mps: float = Field(0.03, ge=0.0)
    position_noise_fraction: float = Field(0.3, ge=0.0)  #: 1-sigma position noise per resolution cell
    ground_ghost_probability: float = Field(0.12, ge=0.0, le=1.0)
    ground_ghost_loss_db: float = Field(6.0, ge=0.0)
    wall_ghost_probability: float = Field(0.25, ge=0.0, le=1.0)
    wall_ghost_loss_db: float = Field(8.0, ge=0.0)
    clutter_points_mean: float = Field(12.0, ge=0.0)
    pedestrian_transmission: float = Field(0.5, ge=0.0, le=1.0)
    # driver adapter (ltr2_cmr.adapters); the simulator does not read these
    field_names: RadarFieldNames = RadarFieldNames()
    power_kind: Literal["snr_db", "rcs_dbsm"] = "snr_db"
    check_frame_id: bool = True

    @field_validator("doppler_sign")
    @classmethod
    def _sign(cls, v: float) -> float:
        if v not in (-1.0, 1.0):
            raise ValueError(f"doppler_sign must be 1 or -1, got {v:g}")
        return v

    @model_validator(mode="after")
    def _ranges(self) -> RadarConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m ({self.min_range_m:g}) must be below max_range_m ({self.max_range_m:g})")
        return self


class MountConfig(_Model):
    xyz: list[float] = Field(min_length=3, max_length=3)
    rpy_deg: list[float] = Field(min_length=3, max_length=3)

    def matrix(self) -> np.ndarray:
        return from_xyz_rpy(self.xyz, np.deg2rad(self.rpy_deg))


class ExtrinsicsConfig(_Model):
    lidar: MountConfig
    radar: MountConfig


class BaseConfig(_Model):
    name: str
    cmd_vel_topic: str = "/cmd_vel"
    odom_topic: str = "/odom"
    odom_rate_hz: float = Field(50.0, gt=0.0)
    base_frame: str = "base_link"
    odom_frame: str = "odom"
    max_linear_mps: float = Field(1.5, gt=0.0)
    max_angular_radps: float = Field(0.5235, gt=0.0)
    max_linear_accel_mps2: float = Field(1.0, gt=0.0)
    max_angular_accel_radps2: float = Field(1.5, gt=0.0)
    wheel_base_m: float = Field(0.498, gt=0.0)
    body_height_m: float = Field(0.35, ge=0.0)
    #: the base turns (drives) this fraction less than its wheels say; negative: more
    yaw_slip_fraction: float = Field(0.04, gt=-1.0, lt=1.0)
    yaw_slip_noise: float = Field(0.02, ge=0.0)
    linear_slip_fraction: float = Field(0.01, gt=-1.0, lt=1.0)
    linear_noise_mps: float = Field(0.01, ge=0.0)
    cmd_timeout_s: float = Field(0.5, gt=0.0)
    extrinsics: ExtrinsicsConfig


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


def default_config_dir() -> Path:
    """The repository's ``config/`` (or ``$LTR2_CONFIG_DIR``)."""
    env = os.environ.get("LTR2_CONFIG_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[4] / "config"


def read_yaml(path: Path) -> dict[str, Any]:
    """A YAML file that must hold a mapping (one-line errors for a missing or odd file)."""
    try:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
    except FileNotFoundError as exc:
        raise FileNotFoundError(f"config file not found: {path}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} does not hold a mapping")
    return data


def read_section(path: Path | str | None, section: str, filename: str = "ltr2.yaml") -> dict[str, Any]:
    """Section ``section`` of ``path`` (a YAML file, or a directory holding ``filename``;
    default: the repository's config dir). A missing section is an empty mapping."""
    p = Path(path) if path is not None else default_config_dir()
    if p.is_dir():
        p = p / filename
    data = read_yaml(p).get(section) or {}
    if not isinstance(data, dict):
        raise ValueError(f"config file {p}: '{section}' is not a mapping")
    return data


def flatten_overrides(value: Any, prefix: str = "", what: str = "config keys") -> dict[str, Any]:
    """Nested or dotted override mappings (or their YAML text, as a ROS ``~overrides``
    parameter holds them) -> ``{"a.b": value}`` for :func:`apply_overrides`. ``what`` names
    the keys in the error of anything that is not a mapping."""
    if value is None or value == "":
        return {}
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ValueError(f"~overrides is not YAML: {' '.join(str(exc).split())}") from None
        if value is None:
            return {}
    if not isinstance(value, dict):
        raise ValueError(f"~overrides must be a mapping of {what} (got {value!r})")
    out: dict[str, Any] = {}
    for key, v in value.items():
        name = f"{prefix}{key}"
        if isinstance(v, dict) and v:
            out.update(flatten_overrides(v, name + ".", what))
        else:
            out[name] = v
    return out


def apply_overrides(tree: dict[str, Any], overrides: dict[str, Any] | None, prefix: str | None = None) -> None:
    """Set dotted keys (``"radar.fading_sigma_db"``) in a config tree; unknown keys raise
    KeyError. With ``prefix``, keys may also carry it (``"registration.voxel_m"``)."""
    for dotted, value in (overrides or {}).items():
        keys = dotted.split(".")
        if prefix and keys[0] == prefix and len(keys) > 1:
            keys = keys[1:]
        name = ".".join(([prefix] if prefix else []) + keys)
        node = tree
        for key in keys[:-1]:
            if not isinstance(node.get(key), dict):
                raise KeyError(f"unknown config key '{name}'")
            node = node[key]
        if keys[-1] not in node:
            raise KeyError(f"unknown config key '{name}'")
        node[keys[-1]] = value


def load_sim_config(
    config_dir: Path | str | None = None, overrides: dict[str, Any] | None = None
) -> SimConfig:
    """Load ``sim.yaml`` plus the sensor files it names; apply dotted overrides."""
    root = Path(config_dir) if config_dir else default_config_dir()
    raw = read_yaml(root / "sim.yaml")
    tree: dict[str, Any] = {
        "physics_dt_s": raw.get("physics_dt_s", 0.01),
        "ground_truth_rate_hz": raw.get("ground_truth_rate_hz", 50.0),
        "lidar": read_yaml(root / raw.get("lidar_config", "sensors/helios32.yaml")),
        "radar": read_yaml(root / raw.get("radar_config", "sensors/oculii_eagle.yaml")),
        "base": read_yaml(root / raw.get("base_config", "sensors/scout2.yaml")),
        "pilot": raw.get("pilot", {}),
        "world": raw.get("world", {}),
    }
    defaults = SimConfig(**tree).model_dump()
    apply_overrides(defaults, overrides)
    return SimConfig(**defaults)
