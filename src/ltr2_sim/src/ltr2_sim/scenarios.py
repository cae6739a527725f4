"""The scenario catalogue: procedural campus routes after the paper's trajectories A–G.

Every scenario is a function of (seed, length): the route, the terrain and the object
layout come from one seeded generator, so the teach and the repeat state of a world
share everything except the changes the scenario is about (cars moved, buildings built
or demolished, crowds, smoke). ``build_world(name, seed, length_m, phase)`` is the entry.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from ltr2_sim.config import WorldConfig
from ltr2_sim.world import (
    Actor,
    Material,
    MeshBuilder,
    Part,
    RoutePath,
    SmokeVolume,
    Terrain,
    World,
)

PHASES = ("teach", "repeat")


class ScenarioError(ValueError):
    """Unknown scenario, bad length or bad phase."""


# --------------------------------------------------------------------------- objects


@dataclass
class PlacedObject:
    """A static object of the layout; geometry is generated from it on demand."""

    kind: str
    x: float
    y: float
    yaw: float
    dims: dict[str, float]
    material: Material
    uid: int = 0

    def parts(self, terrain: Terrain) -> list[Part]:
        return OBJECT_BUILDERS[self.kind](self, terrain)

    def footprint(self) -> np.ndarray:
        """Corner and centre points of the ground footprint (for clearance checks)."""
        half_l = 0.5 * self.dims.get("length", 2 * self.dims.get("radius", 0.3))
        half_w = 0.5 * self.dims.get("width", 2 * self.dims.get("radius", 0.3))
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        local = np.array([[0, 0], [half_l, half_w], [half_l, -half_w], [-half_l, half_w],
                          [-half_l, -half_w], [half_l, 0], [-half_l, 0], [0, half_w], [0, -half_w]])
        return local @ np.array([[c, s], [-s, c]]) + (self.x, self.y)


def _ground(terrain: Terrain, o: PlacedObject) -> float:
    pts = o.footprint()
    return float(np.min(terrain.height(pts[:, 0], pts[:, 1])))


def _box(o: PlacedObject, terrain: Terrain) -> list[Part]:
    d = o.dims
    base = _ground(terrain, o) - 0.3  # sink into sloped ground, no floating edges
    h = d["height"] + 0.3
    return [Part("box", (d["length"], d["width"], h), (o.x, o.y, base + h / 2), o.yaw, o.material)]


def _building(o: PlacedObject, terrain: Terrain) -> list[Part]:
    parts = _box(o, terrain)
    d = o.dims
    if d.get("glass_band", 0.0) > 0:  # a glass ground floor in front of the facade
        c, s = np.cos(o.yaw), np.sin(o.yaw)
        side = d["glass_band"]
        off = side * (d["width"] / 2 + 0.05)
        cx, cy = o.x - s * off, o.y + c * off
        base = _ground(terrain, o)
        parts.append(Part("box", (d["length"] * 0.8, 0.08, 3.0), (cx, cy, base + 1.5), o.yaw,
                          Material.GLASS))
    return parts


def _tree(o: PlacedObject, terrain: Terrain) -> list[Part]:
    d = o.dims
    z = float(terrain.height(o.x, o.y))
    trunk_h = d["trunk_height"]
    crown = d["crown_radius"]
    return [
        Part("cylinder", (d["trunk_radius"], d["trunk_radius"], trunk_h + 0.2), (o.x, o.y, z - 0.2),
             0.0, Material.WOOD),
        Part("sphere", (crown, crown, crown * 0.8), (o.x, o.y, z + trunk_h + crown * 0.6), 0.0,
             Material.VEGETATION),
    ]


def _pole(o: PlacedObject, terrain: Terrain) -> list[Part]:
    d = o.dims
    z = float(terrain.height(o.x, o.y))
    r, h = d["radius"], d["height"]
    parts = [Part("cylinder", (r, r, h + 0.2), (o.x, o.y, z - 0.2), 0.0, o.material)]
    if d.get("lamp", 0.0) > 0:
        c, s = np.cos(o.yaw), np.sin(o.yaw)
        parts.append(Part("box", (0.6, 0.25, 0.15), (o.x + 0.3 * c, o.y + 0.3 * s, z + h), o.yaw,
                          Material.METAL))
    return parts


def _bush(o: PlacedObject, terrain: Terrain) -> list[Part]:
    r = o.dims["radius"]
    z = float(terrain.height(o.x, o.y))
    return [Part("sphere", (r, r, r * 0.7), (o.x, o.y, z + r * 0.4), 0.0, Material.VEGETATION)]


def _bench(o: PlacedObject, terrain: Terrain) -> list[Part]:
    z = float(terrain.height(o.x, o.y))
    c, s = np.cos(o.yaw), np.sin(o.yaw)
    back = (o.x + 0.25 * -s, o.y + 0.25 * c)
    return [
        Part("box", (1.6, 0.45, 0.45), (o.x, o.y, z + 0.225), o.yaw, Material.WOOD),
        Part("box", (1.6, 0.08, 0.5), (back[0], back[1], z + 0.7), o.yaw, Material.WOOD),
    ]


def _car(o: PlacedObject, terrain: Terrain) -> list[Part]:
    d = o.dims
    z = _ground(terrain, o)
    c, s = np.cos(o.yaw), np.sin(o.yaw)
    cab = (o.x - 0.2 * c, o.y - 0.2 * s)
    return [
        Part("box", (d["length"], d["width"], 0.75), (o.x, o.y, z + 0.3 + 0.375), o.yaw, Material.METAL),
        Part("box", (d["length"] * 0.55, d["width"] * 0.9, 0.6), (cab[0], cab[1], z + 1.35), o.yaw,
             Material.GLASS),
        Part("box", (d["length"] * 0.9, d["width"] * 0.95, 0.3), (o.x, o.y, z + 0.15), o.yaw,
             Material.METAL),
    ]


def _fence(o: PlacedObject, terrain: Terrain) -> list[Part]:
    d = o.dims
    c, s = np.cos(o.yaw), np.sin(o.yaw)
    n_posts = max(int(d["length"] / 2.5) + 1, 2)
    parts = []
    for k in np.linspace(-0.5, 0.5, n_posts):
        px, py = o.x + k * d["length"] * c, o.y + k * d["length"] * s
        z = float(terrain.height(px, py))
        parts.append(Part("cylinder", (0.04, 0.04, d["height"] + 0.2), (px, py, z - 0.2), 0.0, o.material))
    z0 = float(terrain.height(o.x, o.y))
    for frac in (0.45, 0.95):
        parts.append(Part("box", (d["length"], 0.05, 0.06), (o.x, o.y, z0 + frac * d["height"]), o.yaw,
                          o.material))
    return parts


def _wall_segment(o: PlacedObject, terrain: Terrain) -> list[Part]:
    return _box(o, terrain)


def _ceiling(o: PlacedObject, terrain: Terrain) -> list[Part]:
    d = o.dims
    z = float(terrain.height(o.x, o.y))
    return [Part("box", (d["length"], d["width"], 0.3), (o.x, o.y, z + d["height"] + 0.15), o.yaw,
                 o.material)]


OBJECT_BUILDERS: dict[str, Callable[[PlacedObject, Terrain], list[Part]]] = {
    "building": _building,
    "tree": _tree,
    "pole": _pole,
    "bollard": _pole,
    "bush": _bush,
    "bench": _bench,
    "car": _car,
    "fence": _fence,
    "wall": _wall_segment,
    "hedge": _box,
    "pillar": _box,
    "curb": _box,
    "ceiling": _ceiling,
}


def _sample_object(kind: str, rng: np.random.Generator) -> tuple[dict[str, float], Material, tuple]:
    """Dimensions, material and lateral offset range (from the path centre) of a kind."""
    u = rng.uniform
    if kind == "building":
        w = u(6, 15)
        mat = rng.choice([Material.CONCRETE, Material.BRICK, Material.GLASS, Material.CONCRETE])
        dims = {"length": u(8, 30), "width": w, "height": u(4, 16),
                "glass_band": float(rng.choice([0.0, 0.0, -1.0]))}
        return dims, Material(mat), (4.0 + w / 2, 12.0 + w / 2)
    if kind == "tree":
        return ({"trunk_radius": u(0.12, 0.25), "trunk_height": u(1.8, 3.0), "crown_radius": u(1.2, 2.6),
                 "radius": 0.3}, Material.WOOD, (2.5, 8.0))
    if kind == "pole":
        return ({"radius": 0.08, "height": u(3.5, 6.0), "lamp": 1.0}, Material.METAL, (1.9, 3.2))
    if kind == "bollard":
        return ({"radius": 0.1, "height": 0.9}, Material.METAL, (0.95, 1.05))
    if kind == "bush":
        return ({"radius": u(0.4, 1.1)}, Material.VEGETATION, (2.2, 5.0))
    if kind == "bench":
        return ({"length": 1.6, "width": 0.6}, Material.WOOD, (2.2, 2.8))
    if kind == "car":
        return ({"length": u(3.9, 4.9), "width": u(1.7, 1.95)}, Material.METAL, (3.2, 4.4))
    if kind == "fence":
        return ({"length": u(6, 20), "width": 0.1, "height": u(1.0, 1.6)}, Material.METAL, (2.2, 4.5))
    if kind == "wall":
        return ({"length": u(5, 25), "width": 0.3, "height": u(1.0, 2.6)},
                Material(rng.choice([Material.CONCRETE, Material.BRICK])), (2.5, 6.0))
    if kind == "hedge":
        return ({"length": u(2, 6), "width": 0.8, "height": u(0.8, 1.4)}, Material.VEGETATION, (1.35, 1.6))
    if kind == "pillar":
        return ({"length": 0.5, "width": 0.5, "height": 3.4}, Material.CONCRETE, (2.2, 2.3))
    raise ScenarioError(f"unknown object kind '{kind}'")


# --------------------------------------------------------------------------- paths


@dataclass(frozen=True)
class PathStyle:
    straight_m: tuple[float, float] = (15.0, 60.0)
    radius_m: tuple[float, float] = (3.0, 12.0)
    turn_deg: tuple[float, float] = (30.0, 110.0)


def generate_path_xy(rng: np.random.Generator, length: float, style: PathStyle,
                     step: float = 0.1) -> np.ndarray:
    """A route of straights and circular arcs, truncated to ``length`` metres."""
    pts = [np.zeros(2)]
    heading = 0.0
    total = 0.0
    turn_sign = 1.0
    first = True
    while total < length:
        if first or rng.uniform() < 0.55:
            seg = rng.uniform(*style.straight_m) if not first else max(style.straight_m[0], 8.0)
            n = max(int(seg / step), 1)
            d = np.array([np.cos(heading), np.sin(heading)])
            for _ in range(n):
                pts.append(pts[-1] + step * d)
            total += n * step
            first = False
        else:
            radius = rng.uniform(*style.radius_m)
            if rng.uniform() < 0.65:
                turn_sign = -turn_sign
            angle = np.deg2rad(rng.uniform(*style.turn_deg)) * turn_sign
            arc = abs(angle) * radius
            n = max(int(arc / step), 1)
            dpsi = angle / n
            for _ in range(n):
                heading += dpsi
                pts.append(pts[-1] + step * np.array([np.cos(heading), np.sin(heading)]))
            total += n * step
    xy = np.asarray(pts)
    n_keep = int(round(length / step)) + 1
    return xy[:n_keep]


# --------------------------------------------------------------------------- catalogue


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    tag: str
    default_length_m: float
    summary: str
    style: PathStyle
    palette: dict[str, float]  #: object kind -> relative frequency along the path
    spacing_m: tuple[float, float]  #: gap between objects along one side
    terrain: dict[str, float] = field(default_factory=dict)
    clearance_m: float = 1.4
    curbs: bool = True
    corridor: bool = False
    riverbank: bool = False
    pedestrians_per_100m: tuple[float, float] = (0.5, 1.0)  #: teach, repeat
    car_changes: tuple[float, float, float] = (0.1, 0.1, 0.05)  #: removed, moved, added
    building_changes: tuple[float, float] = (0.0, 0.0)  #: demolished, built
    smoke: bool = False


CAMPUS = {"building": 3, "tree": 4, "pole": 2, "bush": 2, "bench": 1, "car": 1.5, "fence": 1, "wall": 1}

SCENARIOS: dict[str, ScenarioSpec] = {
    s.name: s
    for s in [
        ScenarioSpec("campus-long", "A", 1325.8, "long mixed campus route: buildings, trees, poles, cars",
                     PathStyle(), CAMPUS, (2.0, 6.0), {"elevation": 9.6, "bump": 0.25}),
        ScenarioSpec("parked-cars", "B", 516.7, "rows of parked cars that move between teach and repeat",
                     PathStyle(), {"car": 8, "tree": 1, "pole": 1, "building": 1.5}, (1.0, 4.0),
                     {"elevation": 7.6, "bump": 0.2}, car_changes=(0.35, 0.3, 0.25)),
        ScenarioSpec("pedestrians", "C", 293.4, "crowds of moving pedestrians in the repeat",
                     PathStyle(), CAMPUS, (2.0, 6.0), {"elevation": 1.0, "bump": 0.1},
                     pedestrians_per_100m=(1.5, 14.0)),
        ScenarioSpec("riverbank", "D", 353.7, "open riverbank: water on one side, little structure",
                     PathStyle(radius_m=(6, 20), turn_deg=(15, 60)),
                     {"tree": 3, "bush": 2, "pole": 1, "bench": 1}, (8.0, 22.0),
                     {"elevation": 3.0, "bump": 0.15}, curbs=False, riverbank=True),
        ScenarioSpec("narrow", "E", 439.2, "narrow pathway between bollards and hedges",
                     PathStyle(straight_m=(5, 25), radius_m=(1.0, 4.0), turn_deg=(30, 100)),
                     {"bollard": 6, "hedge": 3, "tree": 1}, (1.0, 2.0),
                     {"elevation": 0.4, "bump": 0.03}, clearance_m=0.85, curbs=False),
        ScenarioSpec("corridor", "F", 643.3, "long featureless corridor between walls, under a roof",
                     PathStyle(straight_m=(60, 160), radius_m=(2.5, 3.0), turn_deg=(85, 95)),
                     {"pillar": 1}, (18.0, 30.0), {"elevation": 4.2, "bump": 0.05},
                     clearance_m=2.0, curbs=False, corridor=True),
        ScenarioSpec("slopes", "G", 711.8, "large pitch oscillation on steep ramps",
                     PathStyle(), CAMPUS, (2.0, 7.0), {"elevation": 0.9, "ramp": 0.45}),
        ScenarioSpec("smoke", "Smoke", 105.1, "a 20 m x 20 m smoke cloud over the route in the repeat",
                     PathStyle(straight_m=(15, 40), radius_m=(3, 8)), CAMPUS, (2.0, 6.0),
                     {"elevation": 0.1, "bump": 0.05}, smoke=True),
        ScenarioSpec("change-1", "Finetune1", 246.6, "buildings demolished and built between teach and repeat",
                     PathStyle(), {**CAMPUS, "building": 6}, (3.0, 8.0), {"elevation": 0.2, "bump": 0.1},
                     building_changes=(0.35, 0.3)),
        ScenarioSpec("change-2", "Finetune2", 380.7, "stronger structural change between teach and repeat",
                     PathStyle(), {**CAMPUS, "building": 6}, (3.0, 8.0), {"elevation": 0.4, "bump": 0.15},
                     building_changes=(0.6, 0.5)),
        ScenarioSpec("large-scale", "Large-scale", 4627.0, "multi-kilometre campus route",
                     PathStyle(straight_m=(20, 90)), CAMPUS, (2.5, 7.0), {"elevation": 26.0, "bump": 0.3}),
    ]
}


def scenario_spec(name: str) -> ScenarioSpec:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ScenarioError(
            f"unknown scenario '{name}' (known: {', '.join(SCENARIOS)})"
        ) from None


# --------------------------------------------------------------------------- building


#: steepest grade (rise over run) of one ramp wave of the ``ramp`` terrain term
MAX_RAMP_GRADE = 0.2


def _make_terrain(spec: ScenarioSpec, rng: np.random.Generator, length: float) -> Terrain:
    amps, ks, phases = [], [], []
    elevation = spec.terrain.get("elevation", 0.0)
    # Large-scale relief: a few long waves whose peak-to-peak spans the elevation range.
    for _ in range(3):
        wl = rng.uniform(0.3, 0.8) * max(length, 100.0)
        theta = rng.uniform(0, 2 * np.pi)
        amps.append(elevation / 6.0)
        ks.append(2 * np.pi / wl * np.array([np.cos(theta), np.sin(theta)]))
        phases.append(rng.uniform(0, 2 * np.pi))
    bump = spec.terrain.get("bump", 0.0)
    for _ in range(3):
        wl = rng.uniform(12.0, 30.0)
        theta = rng.uniform(0, 2 * np.pi)
        amps.append(bump / 3.0)
        ks.append(2 * np.pi / wl * np.array([np.cos(theta), np.sin(theta)]))
        phases.append(rng.uniform(0, 2 * np.pi))
    ramp = spec.terrain.get("ramp", 0.0)
    for _ in range(2):  # short steep ramps: grade up to 2*pi*amp/wl each
        wl = rng.uniform(6.0, 9.0)
        theta = rng.uniform(0, 2 * np.pi)
        # Capped so each ramp's steepest grade is MAX_RAMP_GRADE (~11 deg): the two together
        # stay near 20 deg, inside the Scout 2.0's 30 deg climbing limit. Uncapped, 0.45 m
        # over 6-9 m gave 40 deg of pitch and 38 deg of roll, which no real campus path has.
        amps.append(min(ramp, MAX_RAMP_GRADE * wl / (2 * np.pi)))
        ks.append(2 * np.pi / wl * np.array([np.cos(theta), np.sin(theta)]))
        phases.append(rng.uniform(0, 2 * np.pi))
    return Terrain(np.array(amps), np.array(ks), np.array(phases))


def _signed_lateral(path: RoutePath, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dist, idx = path.nearest(xy)
    normal = np.column_stack([-np.sin(path.yaw[idx]), np.cos(path.yaw[idx])])
    lateral = np.sum((xy - path.xy[idx]) * normal, axis=1)
    return dist, lateral


def _terrain_mesh(spec: ScenarioSpec, terrain: Terrain, path: RoutePath, cfg: WorldConfig,
                  builder: MeshBuilder) -> None:
    """Square tiles of the height field covering everything within the margin of the path."""
    tile = 40.0
    cell = cfg.terrain_cell_m
    margin = cfg.terrain_margin_m
    keys = set()
    reach = int(np.ceil(margin / tile))
    for x, y in path.xy[:: max(int(tile / 4 / 0.1), 1)]:
        i0, j0 = int(np.floor(x / tile)), int(np.floor(y / tile))
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                keys.add((i0 + di, j0 + dj))
    n = int(round(tile / cell))
    g = np.arange(n + 1) * cell
    gx, gy = np.meshgrid(g, g, indexing="ij")
    quad = np.arange(n * (n + 1)).reshape(n, n + 1)[:, :n].ravel()
    a, b, c, d = quad, quad + 1, quad + n + 1, quad + n + 2
    tris = np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, d])])
    for i, j in sorted(keys):
        x = gx.ravel() + i * tile
        y = gy.ravel() + j * tile
        z = terrain.height(x, y)
        xy = np.column_stack([x, y])
        if spec.riverbank:
            _, lat = _signed_lateral(path, xy)
            z = np.where(lat > 8.0, z - 1.2, z)
        verts = np.column_stack([x, y, z])
        centroids = verts[tris].mean(axis=1)
        dist, lat = _signed_lateral(path, centroids[:, :2])
        mat = np.where(dist < 1.6, Material.GRAVEL if spec.riverbank else Material.ASPHALT, Material.GRASS)
        if spec.riverbank:
            mat = np.where(lat > 8.0, Material.WATER, mat)
        builder.add_triangles(verts, tris, mat.astype(np.int16))


def _layout(spec: ScenarioSpec, rng: np.random.Generator, path: RoutePath) -> list[PlacedObject]:
    kinds = list(spec.palette)
    weights = np.array([spec.palette[k] for k in kinds], dtype=float)
    weights /= weights.sum()
    objects: list[PlacedObject] = []
    for side in (-1.0, 1.0):
        if spec.riverbank and side > 0:
            # The water side: a railing along the bank and nothing else.
            s = 0.0
            while s < path.length:
                p, yaw, _ = path.interp(s)
                n = np.array([-np.sin(yaw), np.cos(yaw)])
                q = p + 6.5 * n
                objects.append(PlacedObject("fence", q[0], q[1], yaw, {"length": 10.0, "width": 0.1,
                                                                       "height": 1.1}, Material.METAL))
                s += 10.5
            continue
        s = rng.uniform(0, spec.spacing_m[1])
        while s < path.length:
            kind = str(rng.choice(kinds, p=weights))
            dims, material, (lo, hi) = _sample_object(kind, rng)
            half = 0.5 * dims.get("length", 0.0)
            s_obj = min(s + half, path.length)
            p, yaw, _ = path.interp(s_obj)
            n = np.array([-np.sin(yaw), np.cos(yaw)])
            off = rng.uniform(lo, hi)
            q = p + side * off * n
            jitter = rng.normal(0, 0.05) if kind in ("building", "wall", "fence", "car", "hedge") else 0.0
            objects.append(PlacedObject(kind, q[0], q[1], yaw + jitter, dims, material))
            s = s_obj + half + rng.uniform(*spec.spacing_m)
    if spec.corridor:
        objects += _corridor(path)
    if spec.curbs:
        objects += _curbs(path)
    return objects


def _along(path: RoutePath, step: float):
    for s in np.arange(0.0, path.length, step):
        p, yaw, _ = path.interp(s + step / 2)
        yield p, yaw, np.array([-np.sin(yaw), np.cos(yaw)])


def _curbs(path: RoutePath) -> list[PlacedObject]:
    out = []
    for p, yaw, n in _along(path, 2.0):
        for side in (-1.0, 1.0):
            q = p + side * 1.75 * n
            out.append(PlacedObject("curb", q[0], q[1], yaw, {"length": 2.0, "width": 0.15, "height": 0.12},
                                    Material.CONCRETE))
    return out


def _corridor(path: RoutePath) -> list[PlacedObject]:
    out = []
    for p, yaw, n in _along(path, 2.0):
        for side in (-1.0, 1.0):
            q = p + side * 2.5 * n
            out.append(PlacedObject("wall", q[0], q[1], yaw, {"length": 2.05, "width": 0.25, "height": 3.2},
                                    Material.CONCRETE))
        out.append(PlacedObject("ceiling", p[0], p[1], yaw, {"length": 2.05, "width": 5.4, "height": 3.3},
                                Material.CONCRETE))
    return out


def _clear_of_path(objects: list[PlacedObject], path: RoutePath, clearance: float) -> list[PlacedObject]:
    tree = cKDTree(path.xy)
    kept = []
    for o in objects:
        limit = clearance
        if o.kind == "ceiling":
            kept.append(o)
            continue
        if o.kind in ("curb", "wall") and o.dims.get("length", 0) <= 2.1:
            limit = 1.45 if o.kind == "curb" else 2.2
        d, _ = tree.query(o.footprint())
        if np.min(d) >= limit:
            kept.append(o)
    for uid, o in enumerate(kept):
        o.uid = uid
    return kept


def _pedestrians(rng: np.random.Generator, path: RoutePath, per_100m: float) -> list[Actor]:
    count = rng.poisson(per_100m * path.length / 100.0)
    actors = []
    for _ in range(count):
        s = rng.uniform(5.0, max(path.length - 2.0, 6.0))
        p, yaw, _ = path.interp(s)
        n = np.array([-np.sin(yaw), np.cos(yaw)])
        t = np.array([np.cos(yaw), np.sin(yaw)])
        if rng.uniform() < 0.5:  # crossing the path
            a, b = p - rng.uniform(4, 8) * n, p + rng.uniform(4, 8) * n
        else:  # walking along it, beside the robot's lane
            side = rng.choice([-1.0, 1.0])
            lane = p + side * rng.uniform(1.3, 3.0) * n
            half = rng.uniform(6, 15)
            a, b = lane - half * t, lane + half * t
        height = rng.uniform(1.55, 1.9)
        parts = [
            Part("cylinder", (0.2, 0.16, height - 0.2), (0.0, 0.0, 0.0), 0.0, Material.HUMAN),
            Part("sphere", (0.11, 0.11, 0.12), (0.0, 0.0, height - 0.1), 0.0, Material.HUMAN),
        ]
        speed = rng.uniform(0.8, 1.5)
        actors.append(Actor(parts, np.array([a, b]), speed, phase_m=rng.uniform(0, 20)))
    return actors


def _apply_changes(spec: ScenarioSpec, rng: np.random.Generator, objects: list[PlacedObject],
                   path: RoutePath) -> tuple[list[PlacedObject], list[str]]:
    """The repeat state's static changes; returns the new layout and a change log."""
    notes: list[str] = []
    out: list[PlacedObject] = []
    removed_cars = moved_cars = 0
    demolished = 0
    for o in objects:
        if o.kind == "car":
            r = rng.uniform()
            if r < spec.car_changes[0]:
                removed_cars += 1
                continue
            if r < spec.car_changes[0] + spec.car_changes[1]:
                shift = rng.uniform(1.0, 4.0) * rng.choice([-1, 1])
                o = replace(o, x=o.x + shift * np.cos(o.yaw), y=o.y + shift * np.sin(o.yaw))
                moved_cars += 1
        if o.kind == "building" and rng.uniform() < spec.building_changes[0]:
            demolished += 1
            continue
        out.append(o)
    added = []
    n_cars = sum(o.kind == "car" for o in objects)
    for _ in range(rng.binomial(max(n_cars, 0), spec.car_changes[2]) if n_cars else 0):
        s = rng.uniform(0, path.length)
        p, yaw, _ = path.interp(s)
        dims, mat, (lo, hi) = _sample_object("car", rng)
        q = p + rng.choice([-1, 1]) * rng.uniform(lo, hi) * np.array([-np.sin(yaw), np.cos(yaw)])
        added.append(PlacedObject("car", q[0], q[1], yaw, dims, mat))
    n_buildings = sum(o.kind == "building" for o in objects)
    built = rng.binomial(n_buildings, spec.building_changes[1]) if spec.building_changes[1] > 0 else 0
    for _ in range(built):
        s = rng.uniform(0, path.length)
        p, yaw, _ = path.interp(s)
        dims, mat, (lo, hi) = _sample_object("building", rng)
        q = p + rng.choice([-1, 1]) * rng.uniform(lo, hi) * np.array([-np.sin(yaw), np.cos(yaw)])
        added.append(PlacedObject("building", q[0], q[1], yaw, dims, mat))
    if removed_cars or moved_cars:
        notes.append(f"{removed_cars} parked cars gone, {moved_cars} moved")
    if demolished or built:
        notes.append(f"{demolished} buildings demolished, {built} new ones built")
    added_cars = sum(o.kind == "car" for o in added)
    if added_cars:
        notes.append(f"{added_cars} cars newly parked")
    return out + added, notes


@dataclass
class ScenarioWorld:
    """A built world plus what a caller needs to know about how it was made."""

    spec: ScenarioSpec
    seed: int
    length_m: float
    phase: str
    world: World
    objects: list[PlacedObject]
    changes: list[str]


def validate(name: str, length_m: float | None, phase: str) -> tuple[ScenarioSpec, float]:
    spec = scenario_spec(name)
    if phase not in PHASES:
        raise ScenarioError(f"phase must be one of {PHASES}, got '{phase}'")
    length = spec.default_length_m if length_m is None or length_m == 0 else float(length_m)
    if not np.isfinite(length) or length <= 0:
        raise ScenarioError(f"route length must be positive, got {length_m}")
    if length < 10.0:
        raise ScenarioError(f"route length must be at least 10 m, got {length_m}")
    return spec, length


def build_world(name: str, seed: int, length_m: float | None = None, phase: str = "teach",
                cfg: WorldConfig | None = None) -> ScenarioWorld:
    """Build scenario ``name`` in its teach or repeat state."""
    spec, length = validate(name, length_m, phase)
    cfg = cfg or WorldConfig()
    salt = zlib.crc32(spec.name.encode())  # different scenarios differ for one seed
    rng = np.random.default_rng([seed, salt])
    xy = generate_path_xy(rng, length, spec.style)
    terrain = _make_terrain(spec, rng, length)
    path = RoutePath(xy, terrain)
    objects = _clear_of_path(_layout(spec, rng, path), path, spec.clearance_m)
    teach_peds = _pedestrians(np.random.default_rng([seed, salt, 1]), path, spec.pedestrians_per_100m[0])
    changes: list[str] = []
    smoke: list[SmokeVolume] = []
    actors = teach_peds
    if phase == "repeat":
        rng_rep = np.random.default_rng([seed, salt, 2])
        objects, changes = _apply_changes(spec, rng_rep, objects, path)
        objects = _clear_of_path(objects, path, spec.clearance_m)
        actors = _pedestrians(rng_rep, path, spec.pedestrians_per_100m[1])
        if actors:
            changes.append(f"{len(actors)} pedestrians walking")
        if spec.smoke:
            p, _, _ = path.interp(path.length / 2)
            z = float(terrain.height(p[0], p[1]))
            smoke.append(SmokeVolume(np.array([p[0] - 10, p[1] - 10, z - 2.0]),
                                     np.array([p[0] + 10, p[1] + 10, z + 5.0])))
            changes.append(f"smoke cloud 20 m x 20 m centred at ({p[0]:.1f}, {p[1]:.1f})")
    builder = MeshBuilder()
    _terrain_mesh(spec, terrain, path, cfg, builder)
    for o in objects:
        for part in o.parts(terrain):
            builder.add_part(part, owner=o.uid)
    world = World(terrain, path, builder, actors, smoke,
                  description=f"{spec.name} ({spec.tag}) {phase}: " + ("; ".join(changes) or "no changes"))
    return ScenarioWorld(spec, seed, length, phase, world, objects, changes)
