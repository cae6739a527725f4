"""The AgileX Scout 2.0 base on terrain, and the scripted teach pilot.

The base is a skid-steer vehicle: wheel speeds follow ``/cmd_vel`` within the base's
velocity and acceleration limits; the body turns less than the wheels say (yaw slip,
slowly varying) and loses a little forward speed. Wheel odometry integrates what the
wheels did on a flat plane, so it drifts against the truth like a real Scout does.
The body sits on the terrain: pitch and roll follow the ground normal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ltr2_core.sensors import BaseConfig
from ltr2_sim.config import PilotConfig
from ltr2_sim.world import RoutePath, Terrain


def terrain_pose(terrain: Terrain, x: float, y: float, yaw: float, height: float) -> np.ndarray:
    """T_world_base for a base at (x, y) with heading yaw resting on the terrain."""
    n = terrain.normal(x, y)
    heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    x_axis = heading - np.dot(heading, n) * n
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(n, x_axis)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x_axis, y_axis, n])
    T[:3, 3] = np.array([x, y, float(terrain.height(x, y))]) + height * n
    return T


@dataclass
class BaseState:
    x: float
    y: float
    yaw: float
    v_wheel: float = 0.0  #: forward speed the wheels report
    w_wheel: float = 0.0  #: yaw rate the wheels report
    v_true: float = 0.0
    w_true: float = 0.0
    odom: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: x, y, yaw in odom


class ScoutBase:
    def __init__(self, cfg: BaseConfig, terrain: Terrain, x: float, y: float, yaw: float,
                 rng: np.random.Generator):
        self.cfg = cfg
        self.terrain = terrain
        self.rng = rng
        self.state = BaseState(x, y, yaw)
        self._cmd = (0.0, 0.0)
        self._cmd_time = -np.inf
        self._slip = cfg.yaw_slip_fraction

    def command(self, v: float, w: float, t: float) -> None:
        """A /cmd_vel at time t; clamped to the base's limits."""
        c = self.cfg
        v = float(np.clip(v, -c.max_linear_mps, c.max_linear_mps)) if np.isfinite(v) else 0.0
        w = float(np.clip(w, -c.max_angular_radps, c.max_angular_radps)) if np.isfinite(w) else 0.0
        self._cmd = (v, w)
        self._cmd_time = t

    def step(self, dt: float, t: float) -> None:
        c, s = self.cfg, self.state
        v_cmd, w_cmd = self._cmd if t - self._cmd_time <= c.cmd_timeout_s else (0.0, 0.0)
        s.v_wheel += float(np.clip(v_cmd - s.v_wheel, -c.max_linear_accel_mps2 * dt, c.max_linear_accel_mps2 * dt))
        s.w_wheel += float(np.clip(w_cmd - s.w_wheel, -c.max_angular_accel_radps2 * dt,
                                   c.max_angular_accel_radps2 * dt))
        # Yaw slip drifts slowly around its mean (Ornstein-Uhlenbeck, ~5 s time constant).
        self._slip += (c.yaw_slip_fraction - self._slip) * dt / 5.0 + c.yaw_slip_noise * np.sqrt(
            2 * dt / 5.0) * self.rng.normal()
        moving = abs(s.v_wheel) > 1e-4 or abs(s.w_wheel) > 1e-4
        s.w_true = s.w_wheel * (1.0 - self._slip)
        noise = c.linear_noise_mps * self.rng.normal() if moving else 0.0
        s.v_true = s.v_wheel * (1.0 - c.linear_slip_fraction) + noise
        # Horizontal progress is the along-slope speed times cos(pitch).
        g = self.terrain.gradient(s.x, s.y)
        slope_along = g[0] * np.cos(s.yaw) + g[1] * np.sin(s.yaw)
        v_h = s.v_true / np.sqrt(1.0 + slope_along**2)
        s.x += v_h * np.cos(s.yaw + 0.5 * s.w_true * dt) * dt
        s.y += v_h * np.sin(s.yaw + 0.5 * s.w_true * dt) * dt
        s.yaw += s.w_true * dt
        o = s.odom
        o[0] += s.v_wheel * np.cos(o[2] + 0.5 * s.w_wheel * dt) * dt
        o[1] += s.v_wheel * np.sin(o[2] + 0.5 * s.w_wheel * dt) * dt
        o[2] += s.w_wheel * dt

    def T_world_base(self) -> np.ndarray:
        s = self.state
        return terrain_pose(self.terrain, s.x, s.y, s.yaw, self.cfg.body_height_m)


class Pilot:
    """A person driving the route with a joystick: weaving a little, varying speed, stopping.

    Uses the true pose (the person sees where the robot is); pure pursuit to a point ahead
    on the path, shifted sideways by a slow weave.
    """

    def __init__(self, cfg: PilotConfig, path: RoutePath, rng: np.random.Generator,
                 max_linear: float, max_angular: float):
        self.cfg, self.path, self.rng = cfg, path, rng
        self.max_linear, self.max_angular = max_linear, max_angular
        self.s = 0.0
        self._phase = rng.uniform(0, 2 * np.pi)
        self._speed_offset = 0.0
        n_stops = rng.poisson(cfg.stops_per_100m * path.length / 100.0)
        self._stops = sorted(rng.uniform(0.1, 0.9, n_stops) * path.length)
        self._stop_until: float | None = None
        self.done = False

    def command(self, T_world_base: np.ndarray, t: float, dt: float) -> tuple[float, float]:
        cfg, path = self.cfg, self.path
        xy = T_world_base[:2, 3]
        yaw = np.arctan2(T_world_base[1, 0], T_world_base[0, 0])
        self.s = path.progress(xy, self.s)
        remaining = path.length - self.s
        if remaining <= cfg.end_tolerance_m:
            self.done = True
        if self.done:
            return 0.0, 0.0
        if self._stop_until is not None:
            if t < self._stop_until:
                return 0.0, 0.0
            self._stop_until = None
        if self._stops and self.s >= self._stops[0]:
            self._stops.pop(0)
            self._stop_until = t + self.rng.uniform(*cfg.stop_duration_s)
            return 0.0, 0.0
        s_target = min(self.s + cfg.lookahead_m, path.length)
        p, path_yaw, _ = path.interp(s_target)
        wobble = cfg.lateral_wobble_m * np.sin(2 * np.pi * s_target / cfg.wobble_wavelength_m + self._phase)
        wobble *= min(1.0, remaining / 3.0)  # line up at the end
        target = p + wobble * np.array([-np.sin(path_yaw), np.cos(path_yaw)])
        dx, dy = target - xy
        lx = np.cos(yaw) * dx + np.sin(yaw) * dy
        ly = -np.sin(yaw) * dx + np.cos(yaw) * dy
        curvature = 2.0 * ly / max(lx * lx + ly * ly, 1e-6)
        self._speed_offset += -self._speed_offset * dt / 8.0 + cfg.speed_variation_mps * np.sqrt(
            2 * dt / 8.0) * self.rng.normal()
        v = cfg.cruise_speed_mps + self._speed_offset
        ahead = (path.s >= self.s) & (path.s <= self.s + 3.0)
        k_max = max(float(np.max(np.abs(path.curvature[ahead]))) if np.any(ahead) else 0.0, abs(curvature))
        if k_max > 1e-6:
            v = min(v, np.sqrt(cfg.max_lateral_accel_mps2 / k_max), 0.95 * self.max_angular / k_max)
        v = min(v, np.sqrt(2 * 0.6 * max(remaining - cfg.end_tolerance_m * 0.5, 0.0)) + 0.05)
        if lx < 0.0:  # target behind: turn on the spot
            return 0.0, float(np.sign(ly) * self.max_angular * 0.8)
        v = float(np.clip(v, 0.0, self.max_linear))
        w = float(np.clip(v * curvature, -self.max_angular, self.max_angular))
        return v, w
