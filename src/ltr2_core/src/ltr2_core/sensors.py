"""The robot's sensor description, loaded from ``config/sensors/*.yaml``.

One pydantic model per sensor (the LiDAR, the radar, the base with its extrinsics): their
topics, frames, driver layouts and field names, which the driver adapters, the pipelines and
the nodes read, and the physical figures the simulator draws its measurements from.
:func:`load_sensor_config` reads the sensor files ``config/sim.yaml`` names (the same ones the
simulator reads) and applies dotted-key overrides (``{"radar.doppler_sign": -1}``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ltr2_core.config import build_model, default_config_dir, read_yaml
from ltr2_core.se3 import from_xyz_rpy

#: sensor -> (the key of ``sim.yaml`` naming its file, the file without that key), config dir relative
SENSOR_FILES: dict[str, tuple[str, str]] = {
    "lidar": ("lidar_config", "sensors/helios32.yaml"),
    "radar": ("radar_config", "sensors/oculii_eagle.yaml"),
    "base": ("base_config", "sensors/scout2.yaml"),
}


class _Model(BaseModel):
    """Every sensor setting refuses unknown keys, NaN and infinities."""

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
    """The LiDAR (``config/sensors/helios32.yaml``): driver topic, frame and layout, scan geometry
    and the figures the simulator draws returns from."""

    name: str
    topic: str = "/rslidar_points"
    frame_id: str = "rslidar"
    layout: Literal["XYZIRT", "XYZI"] = "XYZIRT"  #: ltr2_core.layouts.LIDAR_LAYOUTS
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
    """The radar (``config/sensors/oculii_eagle.yaml``): driver topics, frame and fields, field of
    view, resolution and the figures the simulator draws detections from."""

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
    """Where a sensor sits on the base: translation (m) and roll, pitch, yaw (degrees)."""

    xyz: list[float] = Field(min_length=3, max_length=3)
    rpy_deg: list[float] = Field(min_length=3, max_length=3)

    def matrix(self) -> np.ndarray:
        """``T_base_sensor``, 4x4."""
        return from_xyz_rpy(self.xyz, np.deg2rad(self.rpy_deg))


class ExtrinsicsConfig(_Model):
    """The LiDAR's and the radar's mounts on the base."""

    lidar: MountConfig
    radar: MountConfig


class BaseConfig(_Model):
    """The base (``config/sensors/scout2.yaml``): topics, frames, limits, slip and the extrinsics."""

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


class SensorConfig(_Model):
    """What the robot's code needs of its sensors: the LiDAR, the radar and the base (with the
    sensors' extrinsics); the simulator's own config adds its pilot and world to these."""

    lidar: LidarConfig
    radar: RadarConfig
    base: BaseConfig


def read_sensor_files(root: Path, index: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The raw ``lidar``, ``radar`` and ``base`` mappings of the sensor files that ``index``
    (``sim.yaml``'s mapping) names under ``root``, in that order."""
    return {sensor: read_yaml(root / index.get(key, default)) for sensor, (key, default) in SENSOR_FILES.items()}


def load_sensor_config(
    config_dir: Path | str | None = None, overrides: dict[str, Any] | None = None
) -> SensorConfig:
    """The sensor files ``sim.yaml`` names (default: the repository's config dir); apply dotted
    overrides (``"radar.doppler_sign"``)."""
    root = Path(config_dir) if config_dir else default_config_dir()
    return build_model(SensorConfig, read_sensor_files(root, read_yaml(root / "sim.yaml")), overrides)
