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
from pydantic import BaseModel, ConfigDict, Field

from ltr2_gtsam.se3 import from_xyz_rpy


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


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
    layout: str = "XYZIRT"
    width_is_rings: bool = True
    rate_hz: float = 10.0
    columns: int = 1800
    min_range_m: float = 0.4
    max_range_m: float = 150.0
    range_noise_m: float = 0.02
    ring_elevations_deg: list[float]
    intensity_scale: float = 2500.0
    atmospheric_alpha_per_km: float = 0.03
    dropout_probability: float = 0.01
    min_detectable_intensity: float = 0.05
    smoke_extinction_per_m: float = 0.6
    smoke_early_return_probability: float = 0.7
    smoke_return_intensity: float = 4.0
    # driver adapter (ltr2_cmr.adapters); the simulator does not read these
    field_names: LidarFieldNames = LidarFieldNames()
    timestamp_mode: Literal["absolute", "relative", "auto"] = "absolute"
    timestamp_scale: float = 1.0
    check_frame_id: bool = True


class RadarConfig(_Model):
    name: str
    topic: str = "/radar_enhanced_pcl"
    topic_pcl2: str = "/radar_enhanced_pcl2"
    frame_id: str = "oculii"
    rate_hz: float = 14.0
    doppler_sign: float = 1.0
    fov_azimuth_deg: float = 113.0
    fov_elevation_deg: float = 45.0
    max_range_m: float = 120.0
    min_range_m: float = 1.0
    range_resolution_m: float = 0.86
    azimuth_resolution_deg: float = 0.5
    elevation_resolution_deg: float = 1.0
    ray_azimuth_step_deg: float = 0.6
    ray_elevation_step_deg: float = 1.2
    points_budget: int = 320
    antenna_rolloff_db: float = 10.0
    power_constant_db: float = 95.0
    detection_threshold_db: float = 8.0
    fading_sigma_db: float = 4.0
    doppler_noise_mps: float = 0.03
    position_noise_fraction: float = 0.3
    ground_ghost_probability: float = 0.12
    ground_ghost_loss_db: float = 6.0
    wall_ghost_probability: float = 0.25
    wall_ghost_loss_db: float = 8.0
    clutter_points_mean: float = 12.0
    pedestrian_transmission: float = 0.5
    # driver adapter (ltr2_cmr.adapters); the simulator does not read these
    field_names: RadarFieldNames = RadarFieldNames()
    power_kind: Literal["snr_db", "rcs_dbsm"] = "snr_db"
    check_frame_id: bool = True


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
    odom_rate_hz: float = 50.0
    base_frame: str = "base_link"
    odom_frame: str = "odom"
    max_linear_mps: float = 1.5
    max_angular_radps: float = 0.5235
    max_linear_accel_mps2: float = 1.0
    max_angular_accel_radps2: float = 1.5
    wheel_base_m: float = 0.498
    body_height_m: float = 0.35
    yaw_slip_fraction: float = 0.04
    yaw_slip_noise: float = 0.02
    linear_slip_fraction: float = 0.01
    linear_noise_mps: float = 0.01
    cmd_timeout_s: float = 0.5
    extrinsics: ExtrinsicsConfig


class PilotConfig(_Model):
    cruise_speed_mps: float = 1.2
    speed_variation_mps: float = 0.15
    lateral_wobble_m: float = 0.12
    wobble_wavelength_m: float = 14.0
    lookahead_m: float = 1.6
    max_lateral_accel_mps2: float = 0.6
    stops_per_100m: float = 0.6
    stop_duration_s: tuple[float, float] = (1.5, 4.0)
    end_tolerance_m: float = 0.5


class WorldConfig(_Model):
    terrain_cell_m: float = 2.0
    terrain_margin_m: float = 60.0
    path_clearance_m: float = 1.4


class SimConfig(_Model):
    physics_dt_s: float = 0.01
    ground_truth_rate_hz: float = 50.0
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
