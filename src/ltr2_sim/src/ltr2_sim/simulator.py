"""The simulator orchestrator: one scenario world, the base, the sensors, one clock.

Shared by ``ltr2 sim record`` (bags), the live sim node and the tests. Time advances in
fixed physics steps; sensor frames are rendered at their own rates from the pose
history (LiDAR columns each at their firing time, radar at its frame time), so results
depend only on (scenario, seed, length, phase, commands), never on the wall clock.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ltr2_core.se3 import from_xyz_yaw, invert
from ltr2_sim.config import SimConfig, load_sim_config
from ltr2_sim.lidar import LidarModel
from ltr2_sim.radar import RadarModel
from ltr2_sim.robot import Pilot, ScoutBase
from ltr2_sim.scenarios import PHASES, ScenarioWorld, build_world
from ltr2_sim.types import Extrinsics, GroundTruthSample, LidarScan, OdomSample, RadarScan, SimEvent

DRIVERS = ("pilot", "external")


class Simulator:
    """A deterministic simulated Scout 2.0 with a Helios-32 and an Oculii Eagle."""

    def __init__(self, scenario: str, seed: int = 0, length_m: float | None = None, phase: str = "teach",
                 driver: str = "pilot", config: SimConfig | None = None, pilot_seed: int | None = None,
                 render_lidar: bool = True):
        if driver not in DRIVERS:
            raise ValueError(f"driver must be one of {DRIVERS}, got '{driver}'")
        self.cfg = config or load_sim_config()
        self.scenario: ScenarioWorld = build_world(scenario, seed, length_m, phase, self.cfg.world)
        self.world = self.scenario.world
        self.path = self.world.path
        self.driver = driver
        self.phase = phase
        #: False skips the LiDAR's ray casting (a radar-only repeat needs none; it is most of the cost)
        self.render_lidar = render_lidar
        base_cfg = self.cfg.base
        self.extrinsics = Extrinsics(
            T_base_lidar=base_cfg.extrinsics.lidar.matrix(),
            T_base_radar=base_cfg.extrinsics.radar.matrix(),
            base_frame=base_cfg.base_frame,
            lidar_frame=self.cfg.lidar.frame_id,
            radar_frame=self.cfg.radar.frame_id,
        )
        phase_id = PHASES.index(phase)
        streams = np.random.SeedSequence([seed, phase_id, 0 if pilot_seed is None else pilot_seed + 1])
        rng_base, rng_pilot, rng_lidar, rng_radar = (np.random.default_rng(s) for s in streams.spawn(4))
        x0, y0 = self.path.xy[0]
        yaw0 = float(self.path.yaw[0])
        self.base = ScoutBase(base_cfg, self.world.terrain, x0, y0, yaw0, rng_base)
        self.pilot = Pilot(self.cfg.pilot, self.path, rng_pilot, base_cfg.max_linear_mps,
                           base_cfg.max_angular_radps) if driver == "pilot" else None
        self.lidar = LidarModel(self.cfg.lidar)
        self.radar = RadarModel(self.cfg.radar)
        self._rng_lidar, self._rng_radar = rng_lidar, rng_radar
        T0 = self.base.T_world_base()
        #: The odom frame is where the base started, on a level plane (scout_ros is 2D).
        self.T_world_odom = from_xyz_yaw(T0[0, 3], T0[1, 3], T0[2, 3], yaw0)
        self._tick = 0
        self._dt = self.cfg.physics_dt_s
        self._history: deque[tuple[float, np.ndarray]] = deque(maxlen=64)
        self._history.append((0.0, T0))
        self._lidar_period_ticks = max(int(round(1.0 / (self.cfg.lidar.rate_hz * self._dt))), 1)
        self._odom_period_ticks = max(int(round(1.0 / (base_cfg.odom_rate_hz * self._dt))), 1)
        self._gt_period_ticks = max(int(round(1.0 / (self.cfg.ground_truth_rate_hz * self._dt))), 1)
        self._radar_index = 1
        self._progress = 0.0
        self.distance_m = 0.0
        self._finished = False

    # -- public state ----------------------------------------------------------------

    @property
    def time(self) -> float:
        return self._tick * self._dt

    @property
    def path_xyz(self) -> np.ndarray:
        return self.path.xyz

    @property
    def T_world_base(self) -> np.ndarray:
        return self._history[-1][1]

    @property
    def progress_m(self) -> float:
        """Arc length along the route of the point nearest to the robot."""
        return self._progress

    @property
    def finished(self) -> bool:
        return self._finished

    def set_command(self, v: float, w: float) -> None:
        """Velocity command (m/s, rad/s) for the external driver; ignored under the pilot."""
        if self.driver == "external":
            self.base.command(v, w, self.time)

    # -- stepping --------------------------------------------------------------------

    def advance(self, dt: float) -> list[SimEvent]:
        """Advance the simulation by dt seconds and return the events produced, in time order."""
        events: list[SimEvent] = []
        n = int(round(dt / self._dt))
        for _ in range(n):
            events.extend(self._step())
        events.sort(key=lambda e: e.stamp)
        return events

    def _step(self) -> list[SimEvent]:
        t = self.time
        if self.pilot is not None:
            v, w = self.pilot.command(self.T_world_base, t, self._dt)
            self.base.command(v, w, t)
        prev_xy = self.T_world_base[:2, 3].copy()
        self.base.step(self._dt, t)
        self._tick += 1
        t = self.time
        T = self.base.T_world_base()
        self._history.append((t, T))
        self.distance_m += float(np.linalg.norm(T[:2, 3] - prev_xy))
        self._progress = self.path.progress(T[:2, 3], self._progress)
        if self.pilot is not None:
            self._finished = self.pilot.done and abs(self.base.state.v_wheel) < 1e-3
        else:
            self._finished = self._progress >= self.path.length - self.cfg.pilot.end_tolerance_m

        out: list[SimEvent] = []
        if self._tick % self._odom_period_ticks == 0:
            out.append(self._odom(t))
        if self._tick % self._gt_period_ticks == 0:
            out.append(self._ground_truth(t, T))
        while self._radar_index / self.cfg.radar.rate_hz <= t + 1e-9:
            out.append(self._render_radar(self._radar_index / self.cfg.radar.rate_hz))
            self._radar_index += 1
        if self.render_lidar and self._tick % self._lidar_period_ticks == 0:
            out.append(self._render_lidar(t))
        return out

    # -- pose history ----------------------------------------------------------------

    def _poses_at(self, times: np.ndarray) -> np.ndarray:
        ts = np.array([h[0] for h in self._history])
        Ts = np.stack([h[1] for h in self._history])
        times = np.clip(times, ts[0], ts[-1])
        if len(ts) == 1:
            return np.repeat(Ts, len(times), axis=0)
        slerp = Slerp(ts, Rotation.from_matrix(Ts[:, :3, :3]))
        out = np.tile(np.eye(4), (len(times), 1, 1))
        out[:, :3, :3] = slerp(times).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(times, ts, Ts[:, k, 3])
        return out

    # -- sensors ---------------------------------------------------------------------

    def _render_lidar(self, t_end: float) -> LidarScan:
        period = 1.0 / self.cfg.lidar.rate_hz
        C = self.cfg.lidar.columns
        col_times = t_end - period + period * (np.arange(C) + 1) / C
        T_wb = self._poses_at(col_times)
        T_wl = T_wb @ self.extrinsics.T_base_lidar
        return self.lidar.render(self.world, T_wl, col_times, self._rng_lidar)

    def _render_radar(self, t: float) -> RadarScan:
        h = 0.01
        T_wb, T_prev = self._poses_at(np.array([t, t - h]))
        T_wr = T_wb @ self.extrinsics.T_base_radar
        p_prev = (T_prev @ self.extrinsics.T_base_radar)[:3, 3]
        v_world = (T_wr[:3, 3] - p_prev) / h
        return self.radar.render(self.world, T_wr, v_world, t, self._rng_radar)

    def _odom(self, t: float) -> OdomSample:
        s = self.base.state
        return OdomSample(
            stamp=t,
            T_odom_base=from_xyz_yaw(s.odom[0], s.odom[1], 0.0, s.odom[2]),
            linear=np.array([s.v_wheel, 0.0, 0.0]),
            angular=np.array([0.0, 0.0, s.w_wheel]),
            frame_id=self.cfg.base.odom_frame,
            child_frame_id=self.cfg.base.base_frame,
        )

    def _ground_truth(self, t: float, T: np.ndarray) -> GroundTruthSample:
        """True pose and body-frame twist; the twist is the exact derivative of the pose
        history (terrain pitch and roll rates and the lever arm of the body height included)."""
        t_prev, T_prev = self._history[-2] if len(self._history) > 1 else (t, T)
        dt = max(t - t_prev, 1e-9)
        R = T[:3, :3]
        linear = R.T @ (T[:3, 3] - T_prev[:3, 3]) / dt
        angular = Rotation.from_matrix(T_prev[:3, :3].T @ R).as_rotvec() / dt
        return GroundTruthSample(
            stamp=t,
            T_world_base=T.copy(),
            linear=linear,
            angular=angular,
            child_frame_id=self.cfg.base.base_frame,
        )

    # -- helpers for evaluation ------------------------------------------------------

    def T_odom_world(self) -> np.ndarray:
        return invert(self.T_world_odom)
