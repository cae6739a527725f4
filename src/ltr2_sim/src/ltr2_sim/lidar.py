"""RS-Helios-32 spinning LiDAR model: per-column ray casting, intensity, noise, smoke.

Each firing column is cast from the sensor pose at its own firing time, so a moving
robot produces the same motion distortion a real sweep has (and deskewing with the
per-point timestamps undoes it). Intensity follows the paper's LiDAR model
``rho0 cos(theta) / d^2 * exp(-2 alpha d)`` (eq. 3), scaled to the driver's 0..255.
Smoke is a participating medium: a beam inside a cloud is scattered after an
exponentially distributed free path (an early, weak return or none) and the surviving
returns are attenuated twice by the path length inside the cloud.
"""

from __future__ import annotations

import numpy as np

from ltr2_core.sensors import LidarConfig
from ltr2_sim.types import LidarScan
from ltr2_sim.world import LIDAR_DROPOUT, REFLECTIVITY, World


class LidarModel:
    def __init__(self, cfg: LidarConfig):
        self.cfg = cfg
        self.elevations = np.deg2rad(np.asarray(cfg.ring_elevations_deg, dtype=float))
        columns = cfg.columns
        # The head spins clockwise seen from above, starting behind the sensor.
        self.azimuths = np.pi - 2.0 * np.pi * (np.arange(columns) + 0.5) / columns
        ce, se = np.cos(self.elevations), np.sin(self.elevations)
        ca, sa = np.cos(self.azimuths), np.sin(self.azimuths)
        self.directions = np.stack(
            [ca[:, None] * ce[None, :], sa[:, None] * ce[None, :], np.broadcast_to(se, (columns, len(se)))],
            axis=-1,
        )  # (C, R, 3) in the sensor frame

    @property
    def num_rings(self) -> int:
        return len(self.elevations)

    def render(self, world: World, T_world_lidar: np.ndarray, column_times: np.ndarray,
               rng: np.random.Generator) -> LidarScan:
        """One sweep. ``T_world_lidar`` is (C, 4, 4): the sensor pose at each column's time."""
        cfg = self.cfg
        C, R = self.directions.shape[:2]
        rot = T_world_lidar[:, :3, :3]
        dirs = np.einsum("cij,crj->cri", rot, self.directions).reshape(-1, 3)
        origins = np.repeat(T_world_lidar[:, :3, 3], R, axis=0)
        t_mid = float(column_times[len(column_times) // 2])
        hits = world.cast(origins, dirs, t_mid, include_dynamic=True, max_range=cfg.max_range_m)
        d = hits.t.copy()
        valid = np.isfinite(d) & (d >= cfg.min_range_m)
        mat = np.clip(hits.material, 0, None)
        cos_inc = np.clip(np.abs(np.sum(hits.normal * dirs, axis=1)), 0.05, 1.0)
        alpha = cfg.atmospheric_alpha_per_km / 1000.0
        with np.errstate(divide="ignore", invalid="ignore"):
            intensity = cfg.intensity_scale * REFLECTIVITY[mat] * cos_inc / d**2 * np.exp(-2 * alpha * d)
        drop_p = np.clip(LIDAR_DROPOUT[mat] + cfg.dropout_probability, 0.0, 1.0)
        valid &= rng.uniform(size=d.shape) >= drop_p

        for t_in, t_out in world.smoke_segments(origins, dirs):
            end = np.minimum(t_out, np.where(np.isfinite(d), d, cfg.max_range_m))
            inside = np.clip(end - t_in, 0.0, None)
            affected = inside > 0
            if not np.any(affected):
                continue
            free_path = rng.exponential(1.0 / cfg.smoke_extinction_per_m, size=d.shape)
            scattered = affected & (free_path < inside)
            early = scattered & (rng.uniform(size=d.shape) < cfg.smoke_early_return_probability)
            valid = np.where(scattered, early, valid)
            d = np.where(early, t_in + free_path, d)
            intensity = np.where(early, cfg.smoke_return_intensity * rng.uniform(0.5, 1.5, d.shape), intensity)
            passed = affected & ~scattered
            intensity = np.where(passed, intensity * np.exp(-2 * cfg.smoke_extinction_per_m * inside),
                                 intensity)

        valid &= intensity >= cfg.min_detectable_intensity
        d = d + rng.normal(0.0, cfg.range_noise_m, size=d.shape)
        local = self.directions.reshape(-1, 3) * np.where(valid, d, 0.0)[:, None]
        local[~valid] = np.nan
        intensity = np.where(valid, np.clip(intensity, 0.0, 255.0), 0.0)  # driver: 0 for NaN points
        return LidarScan(
            stamp=float(column_times[-1]),
            points=local.reshape(C, R, 3).astype(np.float32),
            intensity=intensity.reshape(C, R).astype(np.float32),
            column_times=np.asarray(column_times, dtype=np.float64),
            frame_id=cfg.frame_id,
        )
