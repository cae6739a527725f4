"""Path tracking for the repeat: pure pursuit on an arc to a lookahead point on the teach path.

Paper Sec. III-D "Trajectory Tracking", eq. 13: with ``t`` the lookahead point in
``base_link`` and ``θ = atan2(t_y, t_x)`` the bearing, the arc through the robot (tangent to
its heading) and ``t`` has the radius ``R = ‖t‖ / (2 sin θ)``, so the curvature is
``κ = 2 sin θ / ‖t‖`` and ``ω = v κ``: the ratio of linear to angular velocity is fixed by
the geometry.

Beyond the bare geometry (DESIGN.md §5 "Tracking"), :class:`PurePursuit` adds

- a PD term on ``ω`` that acts on the signed lateral (cross-track) error to the teach path
  and its filtered rate. On a path the robot follows exactly the error and its rate are zero,
  so the term adds damping without biasing the steady state on curves (a term on the bearing
  θ itself would: θ is ``L / 2R``, not zero, on a circle);
- the speed ``v_i`` (1.2 m/s) capped by a lateral-acceleration limit ``v ≤ sqrt(a_lat / |κ|)``
  over the path curvature ahead and the commanded arc (the cap is physical, unlike a
  ``v / (1 + k|κ|)`` heuristic), and ramped down over the last metres before the route end;
- rotation in place when the bearing exceeds ``rotate_in_place_deg``;
- the Scout 2.0's limits (1.5 m/s, 0.5235 rad/s, DESIGN.md §4) and acceleration limits per
  control step; when ``ω`` saturates, ``v`` is scaled down with it so the arc is kept.

Tracking is planar: only x, y and yaw of the poses are used. Pure numpy; no ROS types.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class TrackingConfig(BaseModel):
    """Parameters of the path tracker (``tracking:`` in ``config/ltr2.yaml``)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    speed_mps: float = Field(1.2, gt=0.0)  #: v_i, the expected speed (paper)
    lookahead_m: float = Field(1.5, gt=0.0)  #: arc length ahead of the projection at speed_mps
    #: The lookahead shrinks with the planned speed (curves, route end), never below this.
    min_lookahead_m: float = Field(0.6, gt=0.0)
    max_linear_mps: float = Field(1.5, gt=0.0)  #: Scout 2.0
    max_angular_rps: float = Field(0.5235, gt=0.0)  #: Scout 2.0 SDK limit
    max_linear_accel: float = Field(1.0, gt=0.0)  #: m/s², |Δv| per step ≤ this · dt
    max_angular_accel: float = Field(2.0, gt=0.0)  #: rad/s², |Δω| per step ≤ this · dt
    #: Lateral-acceleration cap on curves: v ≤ sqrt(max_lateral_accel / |κ|), κ the path
    #: curvature ahead (lookahead plus braking distance) or of the commanded arc.
    max_lateral_accel: float = Field(0.6, gt=0.0)
    #: PD on the lateral error e (m, positive left of the path): ω += -(kp e + kd ė). Named for
    #: what it corrects, the heading toward the path; it acts on e, not on the bearing θ.
    kp_heading: float = Field(0.1, ge=0.0)  #: rad/s per m of lateral error
    kd_heading: float = Field(0.4, ge=0.0)  #: rad/s per m/s of lateral-error rate
    derivative_filter_s: float = Field(0.1, ge=0.0)  #: time constant of the low-pass on ė
    goal_tolerance_m: float = Field(0.3, gt=0.0)  #: finished within this of the route end
    slow_down_distance_m: float = Field(2.0, ge=0.0)  #: linear speed ramp to the end over this
    min_speed_mps: float = Field(0.1, ge=0.0)  #: floor of the end ramp, so the end is reached
    rotate_in_place_deg: float = Field(60.0, gt=0.0, le=180.0)  #: |bearing| above: v = 0, turn
    search_ahead_m: float = Field(3.0, gt=0.0)  #: projection window ahead of the hint

    @model_validator(mode="after")
    def _check(self) -> TrackingConfig:
        if self.min_lookahead_m > self.lookahead_m:
            raise ValueError("min_lookahead_m must not exceed lookahead_m")
        if self.min_speed_mps > self.speed_mps:
            raise ValueError("min_speed_mps must not exceed speed_mps")
        return self

    @classmethod
    def from_yaml_dict(cls, data: dict[str, Any] | None) -> TrackingConfig:
        """From the ``tracking`` section, or from a whole ``ltr2.yaml`` mapping holding one."""
        data = dict(data or {})
        if isinstance(data.get("tracking"), dict):
            data = dict(data["tracking"])
        return cls(**data)


def wrap_angle(a: float) -> float:
    """Angle wrapped into [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def arc_curvature(tx: float, ty: float) -> float:
    """Curvature of the arc from the base origin, tangent to base x, through (tx, ty) (eq. 13).

    ``R = ‖t‖ / (2 sin θ)`` with ``θ = atan2(ty, tx)``, hence ``κ = 2 sin θ / ‖t‖ = 2 ty / ‖t‖²``;
    positive to the left. A point at the origin gives 0.
    """
    d2 = tx * tx + ty * ty
    if d2 < 1e-12:
        return 0.0
    return 2.0 * ty / d2


class Projection(NamedTuple):
    """The foot of a position on the path."""

    index: int  #: segment index (vertex index ≤ s)
    s: float  #: arc length of the foot (m)
    lateral_error: float  #: signed cross-track distance, positive when the point is left of the path (m)
    heading_error: float  #: yaw − path yaw at the foot, wrapped (rad); NaN when no yaw was given


class TeachPath:
    """The teach path as a polyline in the ``route`` frame, with arc length, yaw and curvature.

    Yaw per vertex is the direction of the chord between its neighbours (the tangent of a
    forward-driven path); curvature is the heading rate over arc length, smoothed as the
    mean over ``curvature_smoothing_m`` (heading change across the window / its length).
    """

    def __init__(self, positions: np.ndarray, node_s: np.ndarray | None = None,
                 curvature_smoothing_m: float = 1.0, min_spacing_m: float = 1e-3) -> None:
        p = np.asarray(positions, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise ValueError(f"positions must be (N, 2) or (N, 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("positions must be finite")
        p = p[:, :2]
        keep = [0]
        for i in range(1, len(p)):  # drop repeated points (a robot standing still during teach)
            if np.hypot(*(p[i] - p[keep[-1]])) > min_spacing_m:
                keep.append(i)
        p = p[keep]
        if len(p) < 2:
            raise ValueError("a path needs at least two distinct positions")
        self.positions = p
        seg = np.diff(p, axis=0)
        self._seg = seg
        self._seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.s = np.concatenate([[0.0], np.cumsum(self._seg_len)])

        chord = np.empty_like(p)
        chord[0], chord[-1] = seg[0], seg[-1]
        chord[1:-1] = p[2:] - p[:-2]
        self._yaw_unwrapped = np.unwrap(np.arctan2(chord[:, 1], chord[:, 0]))
        self.yaws = np.array([wrap_angle(a) for a in self._yaw_unwrapped])
        self.curvature = self._curvature(curvature_smoothing_m)
        self.node_s = None if node_s is None else np.asarray(node_s, dtype=np.float64)

    def _curvature(self, window_m: float) -> np.ndarray:
        s, yaw = self.s, self._yaw_unwrapped
        if window_m <= 0.0 or len(s) < 3:
            return np.gradient(yaw, s) if len(s) >= 2 else np.zeros_like(s)
        lo = np.clip(s - 0.5 * window_m, 0.0, s[-1])
        hi = np.clip(s + 0.5 * window_m, 0.0, s[-1])
        span = hi - lo
        dyaw = np.interp(hi, s, yaw) - np.interp(lo, s, yaw)
        return np.where(span > 1e-9, dyaw / np.maximum(span, 1e-9), 0.0)

    @classmethod
    def from_poses(cls, T_route_node: np.ndarray, T_route_dense: np.ndarray | None = None,
                   curvature_smoothing_m: float = 1.0) -> TeachPath:
        """From the teach node poses ``(K, 4, 4)``; with ``T_route_dense`` (denser teach odometry
        poses along the same drive) the geometry comes from those and the nodes are projected
        onto it (``node_s``). The route's goal is the last node."""
        nodes = np.asarray(T_route_node, dtype=np.float64)
        if nodes.ndim != 3 or nodes.shape[1:] != (4, 4):
            raise ValueError(f"T_route_node must be (K, 4, 4), got {nodes.shape}")
        geo = nodes if T_route_dense is None else np.asarray(T_route_dense, dtype=np.float64)
        if geo.ndim != 3 or geo.shape[1:] != (4, 4):
            raise ValueError(f"T_route_dense must be (N, 4, 4), got {geo.shape}")
        path = cls(geo[:, :2, 3], curvature_smoothing_m=curvature_smoothing_m)
        node_s, hint = [], 0
        prev = nodes[0, :2, 3]
        for T in nodes:
            xy = T[:2, 3]
            window = 3.0 * float(np.hypot(*(xy - prev))) + 5.0  # arc between nodes ≥ their chord
            proj = path.project(float(xy[0]), float(xy[1]), hint, search_ahead_m=window)
            node_s.append(proj.s)
            hint, prev = proj.index, xy
        path.node_s = np.asarray(node_s)
        return path

    @property
    def length(self) -> float:
        """Total arc length (m)."""
        return float(self.s[-1])

    @property
    def goal_s(self) -> float:
        """Arc length of the route's goal: the last node's projection, else the path end."""
        return float(self.node_s[-1]) if self.node_s is not None and len(self.node_s) else self.length

    def project(self, x: float, y: float, hint_index: int = 0, yaw: float | None = None,
                search_ahead_m: float = 3.0) -> Projection:
        """Nearest point on the segments from ``hint_index`` up to ``search_ahead_m`` ahead.

        Progress is monotone (the foot never lies before the hint's segment start) and a route
        that crosses itself cannot snap the foot to a part of it farther along than the window.
        """
        n_seg = len(self._seg_len)
        i0 = int(np.clip(hint_index, 0, n_seg - 1))
        k = int(np.searchsorted(self.s, self.s[i0] + search_ahead_m, side="right"))
        segs = np.arange(i0, min(max(k, i0 + 1), n_seg))
        a = self.positions[segs]
        d = self._seg[segs]
        L2 = self._seg_len[segs] ** 2
        q = np.array([x, y], dtype=np.float64)
        t = np.clip(((q - a) * d).sum(axis=1) / L2, 0.0, 1.0)
        foot = a + t[:, None] * d
        j = int(np.argmin(((q - foot) ** 2).sum(axis=1)))
        i, tj = int(segs[j]), float(t[j])
        tangent = d[j] / self._seg_len[i]
        r = q - foot[j]
        lateral = float(tangent[0] * r[1] - tangent[1] * r[0])
        s_val = float(self.s[i] + tj * self._seg_len[i])
        if yaw is None:
            heading = math.nan
        else:
            heading = wrap_angle(float(yaw) - self.yaw_at(s_val))
        return Projection(i, s_val, lateral, heading)

    def point_at(self, s: float, extrapolate: bool = False) -> np.ndarray:
        """Position ``(2,)`` at arc length ``s``, linear between vertices; beyond the ends
        clamped, or continued along the end tangents with ``extrapolate``."""
        if s <= 0.0:
            return self.positions[0] + (s * self._seg[0] / self._seg_len[0] if extrapolate else 0.0)
        if s >= self.length:
            extra = (s - self.length) * self._seg[-1] / self._seg_len[-1] if extrapolate else 0.0
            return self.positions[-1] + extra
        i = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self._seg_len) - 1))
        t = (s - self.s[i]) / self._seg_len[i]
        return self.positions[i] + t * self._seg[i]

    def yaw_at(self, s: float) -> float:
        """Path yaw at ``s`` (interpolated vertex tangents), wrapped."""
        return wrap_angle(float(np.interp(s, self.s, self._yaw_unwrapped)))

    def curvature_at(self, s: float) -> float:
        """Signed (smoothed) path curvature at ``s`` (1/m, positive turning left)."""
        return float(np.interp(s, self.s, self.curvature))

    def curvature_ahead(self, s: float, window: float) -> float:
        """Largest |curvature| over ``[s, s + window]`` (1/m), for slowing before a curve."""
        lo, hi = max(0.0, s), min(self.length, s + max(window, 0.0))
        inside = self.curvature[(self.s >= lo) & (self.s <= hi)]
        ends = [abs(self.curvature_at(lo)), abs(self.curvature_at(hi))]
        return float(max(ends + ([float(np.max(np.abs(inside)))] if inside.size else [])))


@dataclass
class Command:
    """One velocity command and what produced it (for the per-frame log and rviz)."""

    v: float  #: linear velocity (m/s), base x
    omega: float  #: angular velocity (rad/s), about base z
    lookahead_point: np.ndarray  #: (2,) in the route frame; NaN for a stop
    index: int  #: path segment of the projection (the next hint)
    s: float  #: arc length of the projection (m)
    lateral_error_m: float  #: signed, positive left of the path
    heading_error_rad: float  #: robot yaw − path yaw
    curvature: float  #: κ of the pure-pursuit arc (eq. 13), 1/m
    finished: bool  #: the route end is reached (latched until reset)
    reason: str  #: what decided the command
    bearing_rad: float = math.nan  #: θ of the lookahead point in base_link
    path_curvature: float = math.nan  #: max |κ| of the path ahead used for the speed cap


class PurePursuit:
    """Pure pursuit with a lateral PD term, speed shaping and the base's limits.

    Stateful: the previous command (for the acceleration limits), the lateral-error rate
    (D term), the projection hint and the finished latch.
    """

    def __init__(self, path: TeachPath, config: TrackingConfig | None = None, hint_index: int = 0) -> None:
        self.path = path
        self.config = config or TrackingConfig()
        self.reset(hint_index)

    def reset(self, hint_index: int = 0) -> None:
        """Start over: zero command state, no D history, not finished, projection hint set."""
        self._hint = int(hint_index)
        self._v = 0.0
        self._omega = 0.0
        self._prev_lat: float | None = None
        self._lat_rate = 0.0
        self._finished = False
        self._last: tuple[int, float, float, float] = (self._hint, math.nan, math.nan, math.nan)

    @property
    def hint_index(self) -> int:
        """Path segment of the last projection."""
        return self._hint

    @property
    def finished(self) -> bool:
        return self._finished

    def stop(self, reason: str = "stop") -> Command:
        """Immediate zero command (a safety stop does not ramp down).

        The rate-limit state is zeroed, so driving resumes from standstill within the
        acceleration limits, and the D history is dropped; hint and finished are kept.
        """
        self._v = 0.0
        self._omega = 0.0
        self._prev_lat = None
        self._lat_rate = 0.0
        idx, s, lat, head = self._last
        return Command(0.0, 0.0, np.full(2, math.nan), idx, s, lat, head, 0.0, self._finished, reason)

    def command(self, T_route_base: np.ndarray, dt: float, hint_index: int | None = None) -> Command:
        """The command for the robot at ``T_route_base`` after a control period ``dt`` (s).

        ``hint_index`` overrides the projection hint (e.g. after a relocalization; the D history
        is dropped then); by default the last projection's segment is used. ``finished`` latches
        once the projection is within ``goal_tolerance_m`` of the goal's arc length and the robot
        within ``goal_tolerance_m`` of the goal, or once the projection reaches the goal (passing
        it off track): a route that ends where it starts does not finish at its start. After
        that the command ramps to zero within the acceleration limits; a non-finite pose gives
        an immediate :meth:`stop`.
        """
        cfg = self.config
        T = np.asarray(T_route_base, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_route_base must be (4, 4), got {T.shape}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive finite period, got {dt}")
        if not np.all(np.isfinite(T)):
            return self.stop("invalid pose: non-finite T_route_base")
        if hint_index is not None and int(hint_index) != self._hint:
            self._hint = int(hint_index)
            self._prev_lat, self._lat_rate = None, 0.0

        x, y = float(T[0, 3]), float(T[1, 3])
        yaw = math.atan2(T[1, 0], T[0, 0])
        proj = self.path.project(x, y, self._hint, yaw, cfg.search_ahead_m)
        self._hint = proj.index
        self._last = (proj.index, proj.s, proj.lateral_error, proj.heading_error)
        lat = proj.lateral_error
        if self._prev_lat is not None:
            raw = (lat - self._prev_lat) / dt
            self._lat_rate += dt / (cfg.derivative_filter_s + dt) * (raw - self._lat_rate)
        self._prev_lat = lat

        goal_s = self.path.goal_s
        remaining = goal_s - proj.s
        dist_goal = float(np.hypot(*(self.path.point_at(goal_s) - (x, y))))
        if not self._finished and ((dist_goal <= cfg.goal_tolerance_m and remaining <= cfg.goal_tolerance_m)
                                   or remaining <= 1e-9):
            self._finished = True

        nan2 = np.full(2, math.nan)
        if self._finished:
            v_des, w_des, kappa, theta, k_path, target = 0.0, 0.0, 0.0, math.nan, math.nan, nan2
            reason = f"finished: route end reached ({dist_goal:.2f} m from the goal)"
            rotating = True  # no arc to keep
        else:
            speed = min(cfg.speed_mps, cfg.max_linear_mps)
            v_plan, reason = speed, "tracking"
            if cfg.slow_down_distance_m > 0.0 and remaining < cfg.slow_down_distance_m:
                v_ramp = max(cfg.min_speed_mps, speed * max(remaining, 0.0) / cfg.slow_down_distance_m)
                if v_ramp < v_plan:
                    v_plan, reason = v_ramp, f"tracking: route end in {remaining:.2f} m"
            window = cfg.lookahead_m + speed * speed / (2.0 * cfg.max_linear_accel)
            k_path = self.path.curvature_ahead(proj.s, window)
            if k_path > 1e-9 and math.sqrt(cfg.max_lateral_accel / k_path) < v_plan:
                v_plan = math.sqrt(cfg.max_lateral_accel / k_path)
                reason = f"tracking: curvature {k_path:.2f} 1/m caps v at {v_plan:.2f} m/s"

            L = min(cfg.lookahead_m, max(cfg.min_lookahead_m, cfg.lookahead_m * v_plan / speed))
            target = self.path.point_at(proj.s + L, extrapolate=True)
            c, s_ = math.cos(yaw), math.sin(yaw)
            dx, dy = float(target[0]) - x, float(target[1]) - y
            tx, ty = c * dx + s_ * dy, -s_ * dx + c * dy
            theta = math.atan2(ty, tx)
            kappa = arc_curvature(tx, ty)

            rotating = abs(theta) > math.radians(cfg.rotate_in_place_deg)
            if rotating:
                v_des = 0.0
                w_des = math.copysign(cfg.max_angular_rps, theta)
                reason = (f"rotate in place: bearing {math.degrees(theta):.1f} deg beyond "
                          f"{cfg.rotate_in_place_deg:.1f} deg")
            else:
                v_des = v_plan
                if abs(kappa) > 1e-9 and math.sqrt(cfg.max_lateral_accel / abs(kappa)) < v_des:
                    v_des = math.sqrt(cfg.max_lateral_accel / abs(kappa))
                    reason = f"tracking: arc curvature {kappa:.2f} 1/m caps v at {v_des:.2f} m/s"
                w_des = v_des * kappa - (cfg.kp_heading * lat + cfg.kd_heading * self._lat_rate)
                if abs(w_des) > cfg.max_angular_rps:  # keep the arc: scale v with ω
                    scale = cfg.max_angular_rps / abs(w_des)
                    v_des *= scale
                    w_des *= scale

        dv = cfg.max_linear_accel * dt
        v_new = min(max(v_des, self._v - dv, 0.0), self._v + dv, cfg.max_linear_mps)
        w_ff = w_des * (v_new / v_des) if (not rotating and v_des > 1e-9) else w_des
        dw = cfg.max_angular_accel * dt
        w_new = min(max(w_ff, self._omega - dw), self._omega + dw)
        w_new = min(max(w_new, -cfg.max_angular_rps), cfg.max_angular_rps)
        self._v, self._omega = v_new, w_new
        return Command(v_new, w_new, target, proj.index, proj.s, lat, proj.heading_error, kappa,
                       self._finished, reason, theta, k_path)
