"""Procedural world geometry: terrain, static objects with materials, moving actors, smoke.

A :class:`World` is a ray-castable scene. Static geometry (terrain plus every object) is
one triangle soup in an open3d ``RaycastingScene`` with a material id per triangle;
moving actors (pedestrians, driving cars) live in a small second scene rebuilt per
sensor frame, because open3d scenes are immutable once built. Smoke is analytic
(axis-aligned boxes) and only the LiDAR model looks at it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree


class Material(IntEnum):
    ASPHALT = 0
    GRASS = 1
    CONCRETE = 2
    BRICK = 3
    GLASS = 4
    METAL = 5
    VEGETATION = 6
    WOOD = 7
    HUMAN = 8
    WATER = 9
    GRAVEL = 10


@dataclass(frozen=True)
class MaterialProps:
    lidar_reflectivity: float  #: rho_0 of the Lambertian LiDAR model, 0..1
    lidar_dropout: float  #: probability a LiDAR beam returns nothing (glass, water)
    radar_amplitude: float  #: effective amplitude A of the radar equation
    radar_specular: bool  #: strong specular reflector: can create wall multipath


MATERIALS: dict[Material, MaterialProps] = {
    Material.ASPHALT: MaterialProps(0.12, 0.0, 0.006, False),
    Material.GRASS: MaterialProps(0.35, 0.0, 0.012, False),
    Material.CONCRETE: MaterialProps(0.50, 0.0, 0.55, True),
    Material.BRICK: MaterialProps(0.40, 0.0, 0.45, True),
    Material.GLASS: MaterialProps(0.06, 0.6, 0.70, True),
    Material.METAL: MaterialProps(0.65, 0.02, 1.00, True),
    Material.VEGETATION: MaterialProps(0.45, 0.05, 0.12, False),
    Material.WOOD: MaterialProps(0.30, 0.0, 0.20, False),
    Material.HUMAN: MaterialProps(0.30, 0.0, 0.25, False),
    Material.WATER: MaterialProps(0.02, 0.95, 0.02, False),
    Material.GRAVEL: MaterialProps(0.25, 0.0, 0.01, False),
}

#: Per-material lookup arrays indexed by material id (vectorised sensor models use these).
REFLECTIVITY = np.array([MATERIALS[m].lidar_reflectivity for m in Material])
LIDAR_DROPOUT = np.array([MATERIALS[m].lidar_dropout for m in Material])
RADAR_AMPLITUDE = np.array([MATERIALS[m].radar_amplitude for m in Material])
RADAR_SPECULAR = np.array([MATERIALS[m].radar_specular for m in Material])


# --------------------------------------------------------------------------- terrain


@dataclass
class Terrain:
    """Smooth height field ``z = h(x, y)``: a base slope plus a sum of sinusoids.

    Analytic so the robot, the sensors and the tests agree exactly on the ground height.
    """

    amplitudes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wavevectors: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    phases: np.ndarray = field(default_factory=lambda: np.zeros(0))
    slope: tuple[float, float] = (0.0, 0.0)

    def height(self, x, y) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = self.slope[0] * x + self.slope[1] * y
        for a, k, p in zip(self.amplitudes, self.wavevectors, self.phases, strict=True):
            z = z + a * np.sin(k[0] * x + k[1] * y + p)
        return z

    def gradient(self, x, y) -> np.ndarray:
        """(dh/dx, dh/dy), stacked on the last axis."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        gx = np.full_like(x, self.slope[0])
        gy = np.full_like(y, self.slope[1])
        for a, k, p in zip(self.amplitudes, self.wavevectors, self.phases, strict=True):
            c = a * np.cos(k[0] * x + k[1] * y + p)
            gx = gx + c * k[0]
            gy = gy + c * k[1]
        return np.stack([gx, gy], axis=-1)

    def normal(self, x, y) -> np.ndarray:
        g = self.gradient(x, y)
        n = np.concatenate([-g, np.ones(g.shape[:-1] + (1,))], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- path


class RoutePath:
    """The scenario's centre line, sampled densely, with arc length, heading, curvature."""

    def __init__(self, xy: np.ndarray, terrain: Terrain):
        self.xy = np.asarray(xy, dtype=float)
        d = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(d)])
        tangent = np.gradient(self.xy, self.s, axis=0)
        self.yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
        dyaw = np.unwrap(self.yaw)
        self.curvature = np.gradient(dyaw, self.s)
        self.z = terrain.height(self.xy[:, 0], self.xy[:, 1])
        self._tree = cKDTree(self.xy)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def xyz(self) -> np.ndarray:
        return np.column_stack([self.xy, self.z])

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices of the path samples nearest to points (N, 2)."""
        return self._tree.query(np.atleast_2d(xy))

    def interp(self, s: float) -> tuple[np.ndarray, float, float]:
        """Position, heading and curvature at arc length s (clamped to the path)."""
        s = float(np.clip(s, 0.0, self.length))
        i = int(np.clip(np.searchsorted(self.s, s) - 1, 0, len(self.s) - 2))
        a = (s - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-9)
        p = (1 - a) * self.xy[i] + a * self.xy[i + 1]
        dyaw = np.arctan2(np.sin(self.yaw[i + 1] - self.yaw[i]), np.cos(self.yaw[i + 1] - self.yaw[i]))
        return p, float(self.yaw[i] + a * dyaw), float(self.curvature[i])

    def progress(self, xy: np.ndarray, s_hint: float, window_m: float = 6.0) -> float:
        """Arc length of the point nearest to xy within a window around s_hint.

        The window keeps progress monotone where the path passes near itself.
        """
        lo = np.searchsorted(self.s, s_hint - window_m)
        hi = max(np.searchsorted(self.s, s_hint + window_m), lo + 1)
        seg = self.xy[lo:hi]
        i = int(np.argmin(np.sum((seg - xy[:2]) ** 2, axis=1)))
        return float(self.s[lo + i])


# --------------------------------------------------------------------------- meshes


def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    m = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    v = np.asarray(m.vertices) - 0.5
    return v, np.asarray(m.triangles)


def _unit_cylinder(segments: int = 10) -> tuple[np.ndarray, np.ndarray]:
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=segments, split=1)
    v = np.asarray(m.vertices).copy()
    v[:, 2] += 0.5  # base at z = 0
    return v, np.asarray(m.triangles)


def _unit_sphere() -> tuple[np.ndarray, np.ndarray]:
    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=5)
    return np.asarray(m.vertices), np.asarray(m.triangles)


TEMPLATES: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "box": _unit_box(),  # centred at the origin
    "cylinder": _unit_cylinder(),  # base at z = 0
    "sphere": _unit_sphere(),  # centred at the origin
}


@dataclass
class Part:
    """One scaled, rotated, placed template: the unit of every object's geometry."""

    template: str
    scale: tuple[float, float, float]
    center: tuple[float, float, float]  #: world position of the template origin
    yaw: float
    material: Material

    def vertices(self) -> np.ndarray:
        v, _ = TEMPLATES[self.template]
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return (v * np.asarray(self.scale)) @ R.T + np.asarray(self.center)


class MeshBuilder:
    """Accumulates parts into one triangle soup with a material per triangle."""

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        self._mats: list[np.ndarray] = []
        self._owners: list[np.ndarray] = []
        self._count = 0

    def add_triangles(self, verts: np.ndarray, tris: np.ndarray, material, owner: int = -1) -> None:
        self._verts.append(np.asarray(verts, dtype=np.float32))
        self._tris.append(np.asarray(tris, dtype=np.int64) + self._count)
        mats = np.broadcast_to(np.asarray(material, dtype=np.int16), (len(tris),))
        self._mats.append(np.array(mats))
        self._owners.append(np.full(len(tris), owner, dtype=np.int32))
        self._count += len(verts)

    def add_part(self, part: Part, owner: int = -1) -> None:
        _, tris = TEMPLATES[part.template]
        self.add_triangles(part.vertices(), tris, int(part.material), owner)

    @property
    def empty(self) -> bool:
        return self._count == 0

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if self.empty:
            return (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32),
                    np.zeros(0, np.int16), np.zeros(0, np.int32))
        return (np.concatenate(self._verts), np.concatenate(self._tris).astype(np.uint32),
                np.concatenate(self._mats), np.concatenate(self._owners))


# --------------------------------------------------------------------------- actors, smoke


@dataclass
class Actor:
    """A moving object: parts in its own frame, moved along a polyline back and forth."""

    parts: list[Part]  #: geometry in the actor frame (x forward), ground at z = 0
    waypoints: np.ndarray  #: (K, 2) world xy
    speed: float  #: m/s along the polyline
    phase_m: float = 0.0  #: arc-length offset at t = 0
    start_time: float = 0.0  #: the actor waits at its start until then
    kind: str = "pedestrian"

    def __post_init__(self) -> None:
        d = np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1)
        self._s = np.concatenate([[0.0], np.cumsum(d)])

    def state(self, t: float) -> tuple[np.ndarray, float, np.ndarray]:
        """Position (2,), heading and world velocity (2,) at time t (ping-pong motion)."""
        total = self._s[-1]
        if total <= 1e-6 or self.speed <= 0:
            return self.waypoints[0], 0.0, np.zeros(2)
        dist = self.phase_m + self.speed * max(t - self.start_time, 0.0)
        lap, rem = divmod(dist, total)
        forward = int(lap) % 2 == 0
        s = rem if forward else total - rem
        i = int(np.clip(np.searchsorted(self._s, s) - 1, 0, len(self._s) - 2))
        seg = self.waypoints[i + 1] - self.waypoints[i]
        seg_len = max(np.linalg.norm(seg), 1e-9)
        a = (s - self._s[i]) / seg_len
        pos = self.waypoints[i] + a * seg
        direction = seg / seg_len * (1.0 if forward else -1.0)
        moving = t >= self.start_time
        vel = direction * self.speed if moving else np.zeros(2)
        return pos, float(np.arctan2(direction[1], direction[0])), vel


@dataclass
class SmokeVolume:
    """An axis-aligned box of smoke with a uniform LiDAR extinction coefficient."""

    lo: np.ndarray  #: (3,) world min corner
    hi: np.ndarray  #: (3,) world max corner

    def contains(self, p: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(p)
        return np.all((p >= self.lo) & (p <= self.hi), axis=1)

    def segment(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Entry and exit distance of each ray (slab method); exit < entry means a miss."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            t0 = (self.lo - origins) * inv
            t1 = (self.hi - origins) * inv
        tmin = np.nanmax(np.minimum(t0, t1), axis=1)
        tmax = np.nanmin(np.maximum(t0, t1), axis=1)
        return np.maximum(tmin, 0.0), tmax


# --------------------------------------------------------------------------- world


@dataclass
class RayHits:
    """Result of casting rays into the world. ``t`` is inf where nothing was hit."""

    t: np.ndarray  #: (N,) distance to the first hit
    material: np.ndarray  #: (N,) material id (-1 for no hit)
    normal: np.ndarray  #: (N, 3) world-frame surface normal
    velocity: np.ndarray  #: (N, 3) world velocity of the hit surface (0 for static)
    dynamic: np.ndarray  #: (N,) bool, first hit is a moving actor
    t_static: np.ndarray  #: (N,) first hit on static geometry only (for see-through)
    material_static: np.ndarray
    normal_static: np.ndarray


class World:
    """A ray-castable scenario world in one state (teach or repeat)."""

    def __init__(
        self,
        terrain: Terrain,
        path: RoutePath,
        static: MeshBuilder,
        actors: list[Actor] | None = None,
        smoke: list[SmokeVolume] | None = None,
        description: str = "",
    ):
        self.terrain = terrain
        self.path = path
        self.actors = actors or []
        self.smoke = smoke or []
        self.description = description
        verts, tris, mats, _ = static.build()
        self.num_triangles = int(len(tris))
        self._static_materials = mats
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(verts, dtype=o3d.core.float32),
            o3d.core.Tensor(tris, dtype=o3d.core.uint32),
        )
        self._dyn_time: float | None = None
        self._dyn_scene = None
        self._dyn_mats = np.zeros(0, np.int16)
        self._dyn_vel = np.zeros((0, 3))

    # -- dynamic scene -------------------------------------------------------------

    def _dynamic_scene(self, t: float, center: np.ndarray | None, radius: float):
        if self._dyn_time == t:
            return self._dyn_scene
        builder = MeshBuilder()
        velocities: list[np.ndarray] = []
        for actor in self.actors:
            pos, yaw, vel = actor.state(t)
            if center is not None and np.hypot(*(pos - center[:2])) > radius:
                continue
            ground = float(self.terrain.height(pos[0], pos[1]))
            c, s = np.cos(yaw), np.sin(yaw)
            for part in actor.parts:
                lx, ly, lz = part.center
                world_part = Part(
                    part.template,
                    part.scale,
                    (pos[0] + c * lx - s * ly, pos[1] + s * lx + c * ly, ground + lz),
                    yaw + part.yaw,
                    part.material,
                )
                builder.add_part(world_part, owner=len(velocities))
            velocities.append(np.array([vel[0], vel[1], 0.0]))
        self._dyn_time = t
        if builder.empty:
            self._dyn_scene = None
            return None
        verts, tris, mats, owners = builder.build()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(verts, dtype=o3d.core.float32),
            o3d.core.Tensor(tris, dtype=o3d.core.uint32),
        )
        self._dyn_scene = scene
        self._dyn_mats = mats
        self._dyn_vel = np.asarray(velocities)[owners]
        return scene

    # -- ray casting -----------------------------------------------------------------

    @staticmethod
    def _cast(scene, origins: np.ndarray, dirs: np.ndarray):
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        out = scene.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy().astype(np.float64)
        prim = out["primitive_ids"].numpy().astype(np.int64)
        normal = out["primitive_normals"].numpy().astype(np.float64)
        return t, prim, normal

    def cast(
        self, origins: np.ndarray, dirs: np.ndarray, t: float, include_dynamic: bool = True,
        max_range: float = 200.0,
    ) -> RayHits:
        """Cast unit-direction rays from origins at simulation time t."""
        origins = np.broadcast_to(origins, dirs.shape)
        ts, prim, normal = self._cast(self._scene, origins, dirs)
        hit = np.isfinite(ts) & (ts <= max_range)
        ts = np.where(hit, ts, np.inf)
        mat = np.where(hit, self._static_materials[np.where(hit, prim, 0)], -1).astype(np.int64)
        # Normals face the sensor so incidence cosines are positive.
        flip = np.sum(normal * dirs, axis=1) > 0
        normal[flip] *= -1.0
        t_all, mat_all, normal_all = ts.copy(), mat.copy(), normal.copy()
        vel = np.zeros_like(dirs, dtype=np.float64)
        dynamic = np.zeros(len(ts), dtype=bool)
        if include_dynamic and self.actors:
            scene = self._dynamic_scene(t, origins[0] if len(origins) else None, max_range)
            if scene is not None:
                td, primd, normald = self._cast(scene, origins, dirs)
                closer = np.isfinite(td) & (td < t_all)
                if np.any(closer):
                    flipd = np.sum(normald * dirs, axis=1) > 0
                    normald[flipd] *= -1.0
                    t_all[closer] = td[closer]
                    mat_all[closer] = self._dyn_mats[primd[closer]]
                    normal_all[closer] = normald[closer]
                    vel[closer] = self._dyn_vel[primd[closer]]
                    dynamic = closer
        return RayHits(t_all, mat_all, normal_all, vel, dynamic, ts, mat, normal)

    def smoke_segments(self, origins: np.ndarray, dirs: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        origins = np.broadcast_to(origins, dirs.shape)
        return [vol.segment(origins, dirs) for vol in self.smoke]

    def in_smoke(self, p: np.ndarray) -> bool:
        return any(bool(vol.contains(p)[0]) for vol in self.smoke)
