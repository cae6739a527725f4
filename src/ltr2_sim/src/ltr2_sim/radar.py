"""Oculii Eagle 4D radar model: resolution cells, radar-equation power, fading, multipath.

The scene is sampled with a fan of rays over the field of view. Every hit becomes a
scatterer with power from the paper's radar equation ``P = K A^2 cos^2(theta) / d^4``
(eq. 4), an antenna pattern that rolls off towards the FOV edges and log-normal fading.
Scatterers are binned into range/azimuth/elevation resolution cells (the strongest one
speaks for its cell) and detected above a threshold. Besides the direct returns:

* pedestrians are partly transparent (the radar sees past people);
* ground multipath mirrors elevated targets below the ground plane;
* wall multipath: a specular bounce off a strong reflector returns the second target
  at the total path length along the first ray, i.e. a ghost *behind* the wall;
* clutter adds false alarms with random Doppler.

Smoke does not affect the radar. Doppler is ``r̂ · (v_target − v_sensor)`` (positive
receding) plus noise; detections report position noise at the resolution.
"""

from __future__ import annotations

import numpy as np

from ltr2_core.sensors import RadarConfig
from ltr2_sim.types import RadarScan
from ltr2_sim.world import RADAR_AMPLITUDE, RADAR_SPECULAR, Material, World


class RadarModel:
    def __init__(self, cfg: RadarConfig):
        self.cfg = cfg
        half_az = np.deg2rad(cfg.fov_azimuth_deg) / 2
        half_el = np.deg2rad(cfg.fov_elevation_deg) / 2
        az = np.arange(-half_az, half_az + 1e-9, np.deg2rad(cfg.ray_azimuth_step_deg))
        el = np.arange(-half_el, half_el + 1e-9, np.deg2rad(cfg.ray_elevation_step_deg))
        A, E = np.meshgrid(az, el, indexing="ij")
        self.ray_az, self.ray_el = A.ravel(), E.ravel()
        self.directions = np.column_stack(
            [np.cos(self.ray_el) * np.cos(self.ray_az), np.cos(self.ray_el) * np.sin(self.ray_az),
             np.sin(self.ray_el)]
        )
        self.half_az, self.half_el = half_az, half_el

    def _antenna_db(self, az: np.ndarray, el: np.ndarray) -> np.ndarray:
        return -self.cfg.antenna_rolloff_db * ((az / self.half_az) ** 2 + (el / self.half_el) ** 2)

    def render(self, world: World, T_world_radar: np.ndarray, v_radar: np.ndarray, t: float,
               rng: np.random.Generator) -> RadarScan:
        """One frame from pose ``T_world_radar`` moving with ``v_radar`` (world frame, m/s)."""
        cfg = self.cfg
        R, origin = T_world_radar[:3, :3], T_world_radar[:3, 3]
        dirs = self.directions @ R.T
        hits = world.cast(origin, dirs, t, include_dynamic=True, max_range=cfg.max_range_m)
        ok = np.isfinite(hits.t) & (hits.t >= cfg.min_range_m)

        pos_list, pow_list, vel_list, moving_list, ghost_list = [], [], [], [], []

        def add(points, power, velocity, moving, ghost):
            pos_list.append(points)
            pow_list.append(power)
            vel_list.append(velocity)
            moving_list.append(np.broadcast_to(moving, len(points)))
            ghost_list.append(np.broadcast_to(ghost, len(points)))

        # Direct returns.
        d = hits.t[ok]
        mat = hits.material[ok]
        cos_inc = np.clip(np.abs(np.sum(hits.normal[ok] * dirs[ok], axis=1)), 0.02, 1.0)
        amp = RADAR_AMPLITUDE[mat]
        power = cfg.power_constant_db + 20 * np.log10(amp * cos_inc) - 40 * np.log10(d)
        p_direct = origin + dirs[ok] * d[:, None]
        add(p_direct, power, hits.velocity[ok], hits.dynamic[ok], False)

        # See-through: part of the energy passes a pedestrian and reaches what is behind.
        through = ok & hits.dynamic & (hits.material == Material.HUMAN) & np.isfinite(hits.t_static)
        through &= rng.uniform(size=through.shape) < cfg.pedestrian_transmission
        if np.any(through):
            ds = hits.t_static[through]
            cos_s = np.clip(np.abs(np.sum(hits.normal_static[through] * dirs[through], axis=1)), 0.02, 1.0)
            amp_s = RADAR_AMPLITUDE[hits.material_static[through]]
            pw = cfg.power_constant_db + 20 * np.log10(amp_s * cos_s) - 40 * np.log10(ds) - 3.0
            add(origin + dirs[through] * ds[:, None], pw, np.zeros((len(ds), 3)), False, False)

        # Ground multipath: elevated targets mirrored about the local ground.
        ground_z = world.terrain.height(p_direct[:, 0], p_direct[:, 1])
        elevated = (p_direct[:, 2] - ground_z > 0.4) & (rng.uniform(size=len(d)) < cfg.ground_ghost_probability)
        if np.any(elevated):
            mirrored = p_direct[elevated].copy()
            mirrored[:, 2] = 2 * ground_z[elevated] - mirrored[:, 2]
            dist = np.linalg.norm(mirrored - origin, axis=1)
            pw = power[elevated] + 40 * np.log10(d[elevated] / dist) - cfg.ground_ghost_loss_db
            vel = hits.velocity[ok][elevated].copy()
            vel[:, 2] *= -1
            add(mirrored, pw, vel, hits.dynamic[ok][elevated], True)

        # Wall multipath: specular bounce, ghost at the total path length behind the wall.
        spec = ok & RADAR_SPECULAR[np.clip(hits.material, 0, None)] & ~hits.dynamic
        cos_all = np.abs(np.sum(hits.normal * dirs, axis=1))
        spec &= (cos_all > 0.5) & (rng.uniform(size=spec.shape) < cfg.wall_ghost_probability)
        if np.any(spec):
            d1 = hits.t[spec]
            n = hits.normal[spec]
            di = dirs[spec]
            refl = di - 2 * np.sum(di * n, axis=1, keepdims=True) * n
            start = origin + di * d1[:, None] + refl * 0.05
            second = world.cast(start, refl, t, include_dynamic=False, max_range=cfg.max_range_m)
            good = np.isfinite(second.t) & (d1 + second.t < cfg.max_range_m)
            if np.any(good):
                total = d1[good] + 0.05 + second.t[good]
                cos2 = np.clip(np.abs(np.sum(second.normal[good] * refl[good], axis=1)), 0.02, 1.0)
                a1 = RADAR_AMPLITUDE[hits.material[spec][good]]
                a2 = RADAR_AMPLITUDE[second.material[good]]
                pw = (cfg.power_constant_db + 20 * np.log10(a1 * a2 * cos_all[spec][good] * cos2)
                      - 40 * np.log10(total) - cfg.wall_ghost_loss_db)
                add(origin + di[good] * total[:, None], pw, np.zeros((int(good.sum()), 3)), False, True)

        points = np.concatenate(pos_list)
        power = np.concatenate(pow_list)
        vel_world = np.concatenate(vel_list)
        moving = np.concatenate(moving_list)
        ghost = np.concatenate(ghost_list)

        # Into the sensor frame; bin into resolution cells, strongest scatterer per cell.
        local = (points - origin) @ R
        rng_m = np.linalg.norm(local, axis=1)
        az = np.arctan2(local[:, 1], local[:, 0])
        el = np.arcsin(np.clip(local[:, 2] / np.maximum(rng_m, 1e-9), -1, 1))
        inside = (np.abs(az) <= self.half_az) & (np.abs(el) <= self.half_el) & (rng_m >= cfg.min_range_m)
        inside &= rng_m <= cfg.max_range_m
        power = power + self._antenna_db(az, el) + rng.normal(0.0, cfg.fading_sigma_db, size=power.shape)
        idx = np.flatnonzero(inside & (power > cfg.detection_threshold_db))
        cells = np.stack([
            np.floor(rng_m[idx] / cfg.range_resolution_m),
            np.floor(np.rad2deg(az[idx]) / cfg.azimuth_resolution_deg),
            np.floor(np.rad2deg(el[idx]) / cfg.elevation_resolution_deg),
        ], axis=1).astype(np.int64)
        order = np.lexsort((-power[idx], cells[:, 2], cells[:, 1], cells[:, 0]))
        idx, cells = idx[order], cells[order]
        first = np.ones(len(idx), dtype=bool)
        first[1:] = np.any(cells[1:] != cells[:-1], axis=1)
        idx = idx[first]
        # The driver emits a bounded point budget per frame; in rich scenes the detector
        # keeps a power-weighted subset (strong reflectors favoured, weak ones still seen).
        budget = max(int(rng.normal(cfg.points_budget, 0.08 * cfg.points_budget)), 1)
        if len(idx) > budget:
            weights = power[idx] - cfg.detection_threshold_db + 1.0  # dB above threshold
            idx = rng.choice(idx, size=budget, replace=False, p=weights / weights.sum())

        # Doppler from the true geometry, then measurement noise on every coordinate.
        unit = local[idx] / rng_m[idx, None]
        v_rel_local = (vel_world[idx] - v_radar[None, :]) @ R
        doppler = np.sum(unit * v_rel_local, axis=1)
        sig_r = cfg.position_noise_fraction * cfg.range_resolution_m
        sig_a = cfg.position_noise_fraction * cfg.azimuth_resolution_deg
        sig_e = cfg.position_noise_fraction * cfg.elevation_resolution_deg
        r_meas = rng_m[idx] + rng.normal(0, sig_r, len(idx))
        a_meas = np.rad2deg(az[idx]) + rng.normal(0, sig_a, len(idx))
        e_meas = np.rad2deg(el[idx]) + rng.normal(0, sig_e, len(idx))
        dop_meas = doppler + rng.normal(0, cfg.doppler_noise_mps, len(idx))
        pw_meas = power[idx]
        n_det = len(idx)

        # Clutter: false alarms anywhere in the FOV with unrelated Doppler.
        n_clutter = rng.poisson(cfg.clutter_points_mean)
        r_c = rng.uniform(cfg.min_range_m, min(cfg.max_range_m, 60.0), n_clutter)
        a_c = rng.uniform(-cfg.fov_azimuth_deg / 2, cfg.fov_azimuth_deg / 2, n_clutter)
        e_c = rng.uniform(-cfg.fov_elevation_deg / 2, cfg.fov_elevation_deg / 2, n_clutter)
        r_meas = np.concatenate([r_meas, r_c])
        a_meas = np.concatenate([a_meas, a_c])
        e_meas = np.concatenate([e_meas, e_c])
        dop_meas = np.concatenate([dop_meas, rng.normal(0, 1.0, n_clutter)])
        pw_meas = np.concatenate([pw_meas, cfg.detection_threshold_db + rng.uniform(0, 5, n_clutter)])
        label_moving = np.concatenate([moving[idx], np.zeros(n_clutter, bool)])
        label_ghost = np.concatenate([ghost[idx], np.zeros(n_clutter, bool)])
        label_clutter = np.concatenate([np.zeros(n_det, bool), np.ones(n_clutter, bool)])

        ar, er = np.deg2rad(a_meas), np.deg2rad(e_meas)
        xyz = np.column_stack([r_meas * np.cos(er) * np.cos(ar), r_meas * np.cos(er) * np.sin(ar),
                               r_meas * np.sin(er)])
        n = len(r_meas)
        f32 = np.float32
        return RadarScan(
            stamp=t,
            xyz=xyz.astype(f32),
            doppler=dop_meas.astype(f32),  # project sign; the adapter applies doppler_sign
            range=r_meas.astype(f32),
            power_db=pw_meas.astype(f32),
            alpha_deg=a_meas.astype(f32),
            beta_deg=e_meas.astype(f32),
            range_accu=np.full(n, sig_r, f32),
            azi_accu=np.full(n, sig_a, f32),
            ele_accu=np.full(n, sig_e, f32),
            doppler_accu=np.full(n, cfg.doppler_noise_mps, f32),
            label_moving=label_moving,
            label_ghost=label_ghost,
            label_clutter=label_clutter,
            frame_id=cfg.frame_id,
        )
