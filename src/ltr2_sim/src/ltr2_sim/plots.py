"""Figures of simulated worlds and sensor frames. Every function draws into a given ``ax``."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from ltr2_sim.scenarios import PlacedObject, ScenarioWorld  # noqa: E402
from ltr2_sim.types import LidarScan, RadarScan  # noqa: E402
from ltr2_sim.world import Material  # noqa: E402

MATERIAL_COLOURS = {
    Material.CONCRETE: "#8c8c8c", Material.BRICK: "#b5563c", Material.GLASS: "#6fb7d8",
    Material.METAL: "#3b4c7a", Material.VEGETATION: "#4f9a3b", Material.WOOD: "#8a6234",
    Material.HUMAN: "#d4a017", Material.WATER: "#2d6fb5",
}


def draw_world(ax, sw: ScenarioWorld, trajectories: dict[str, np.ndarray] | None = None) -> None:
    """Top-down map: object footprints by material, smoke, the route and driven paths."""
    for o in sw.objects:
        if o.kind in ("curb", "ceiling"):
            continue
        ax.add_patch(_footprint_patch(o))
    for vol in sw.world.smoke:
        ax.add_patch(Rectangle(vol.lo[:2], *(vol.hi[:2] - vol.lo[:2]), color="0.5", alpha=0.35,
                               label="smoke"))
    xy = sw.world.path.xy
    ax.plot(xy[:, 0], xy[:, 1], "k--", lw=0.8, label="route")
    for name, traj in (trajectories or {}).items():
        ax.plot(traj[:, 0], traj[:, 1], lw=1.2, label=name)
    ax.plot(*xy[0], "go", ms=6, label="start")
    ax.plot(*xy[-1], "rs", ms=6, label="end")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{sw.spec.name} ({sw.spec.tag}), seed {sw.seed}, {sw.length_m:.0f} m, {sw.phase}")
    ax.legend(loc="best", fontsize=7)


def _footprint_patch(o: PlacedObject):
    colour = MATERIAL_COLOURS.get(o.material, "0.6")
    if o.kind in ("tree", "bush", "pole", "bollard"):
        r = o.dims.get("crown_radius", o.dims.get("radius", 0.3))
        return plt.Circle((o.x, o.y), r, color=MATERIAL_COLOURS[Material.VEGETATION]
                          if o.kind in ("tree", "bush") else colour, alpha=0.6)
    corners = o.footprint()[1:5][[0, 1, 3, 2]]
    return Polygon(corners, closed=True, color=colour, alpha=0.8)


def draw_lidar_bev(ax, scan: LidarScan, max_range: float = 40.0, title: str = "") -> None:
    pts = scan.points.reshape(-1, 3)
    inten = scan.intensity.reshape(-1)
    ok = np.isfinite(pts[:, 0]) & (np.linalg.norm(pts[:, :2], axis=1) < max_range)
    sc = ax.scatter(pts[ok, 0], pts[ok, 1], c=np.log1p(inten[ok]), s=0.3, cmap="viridis")
    ax.set_aspect("equal")
    ax.set_xlim(-max_range, max_range)
    ax.set_ylim(-max_range, max_range)
    frac = ok.mean()
    ax.set_title(title or f"LiDAR t={scan.stamp:.1f} s ({frac:.0%} of beams returned)")
    plt.colorbar(sc, ax=ax, label="log(1+intensity)", fraction=0.046)


def draw_radar_bev(ax, scan: RadarScan, max_range: float = 60.0, title: str = "") -> None:
    sc = ax.scatter(scan.xyz[:, 0], scan.xyz[:, 1], c=scan.doppler, s=6, cmap="coolwarm",
                    vmin=-1.5, vmax=1.5)
    ghost = scan.label_ghost
    ax.scatter(scan.xyz[ghost, 0], scan.xyz[ghost, 1], facecolors="none", edgecolors="k", s=20,
               lw=0.5, label="multipath ghost")
    moving = scan.label_moving
    ax.scatter(scan.xyz[moving, 0], scan.xyz[moving, 1], marker="x", c="m", s=16, label="moving")
    ax.set_aspect("equal")
    ax.set_xlim(0, max_range)
    ax.set_ylim(-max_range * 0.75, max_range * 0.75)
    ax.set_title(title or f"radar t={scan.stamp:.1f} s ({len(scan)} points)")
    ax.legend(loc="lower right", fontsize=7)
    plt.colorbar(sc, ax=ax, label="Doppler [m/s] (+ receding)", fraction=0.046)
