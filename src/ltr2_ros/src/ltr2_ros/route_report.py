"""Figures of a route's nodes: their density along the path and the route plot.

Shared by ``ltr2 route export --png``, the demo and the node-selection benchmark; kept out of
the CLI modules so that those sit on top and every other module imports downward only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["node_density_per_10m", "plot_route"]


def node_density_per_10m(poses: np.ndarray) -> np.ndarray:
    """Nodes within ±5 m of path distance of each node (the storage figure's colour)."""
    p = poses[:, :2, 3]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    lo = np.searchsorted(s, s - 5.0, side="left")
    hi = np.searchsorted(s, s + 5.0, side="right")
    return (hi - lo).astype(float)


def plot_route(path: Path, poses: np.ndarray, odometry: np.ndarray | None, title: str = "", ax=None) -> None:
    """The teach path with its nodes coloured by node density (like the paper's storage figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(8, 6))
    if odometry is not None and len(odometry):
        ax.plot(odometry[:, 0, 3], odometry[:, 1, 3], "-", color="0.7", lw=1.0, label="teach odometry")
    dens = node_density_per_10m(poses)
    sc = ax.scatter(poses[:, 0, 3], poses[:, 1, 3], c=dens, s=10, cmap="viridis", zorder=3, label="nodes")
    plt.colorbar(sc, ax=ax, label="nodes per 10 m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, route frame)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="best", fontsize=8)
    if own:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
