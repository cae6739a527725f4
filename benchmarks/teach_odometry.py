"""Teach-odometry drift against ground truth on simulated teach bags (issue: teach odometry).

For each bag and each odometry source (kiss-icp with/without ground removal, the wheel
odometry topic, each raw or rescaled to the teach radar's Doppler, the wheels also with the
LiDAR attitude of ``ltr2_cmr.lidar_attitude``), the LiDAR-frame track
from ``ltr2_ros.teach.teach_odometry`` is compared with the ground truth at the same stamps:
final position error, path-length error, and the relative translation / yaw / roll-pitch
error over 10 m segments (KITTI-style, in % and deg/m).

  scripts/env.sh python3 benchmarks/teach_odometry.py --bags B1.bag B2.bag --out runs/bench/teach_odometry

Writes OUT/results.json (with the config and git revision) and OUT/drift.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ltr2_cmr import bagio
from ltr2_core.provenance import git_revision
from ltr2_core.se3 import invert
from ltr2_ros.teach import load_teach_config, teach_odometry
from ltr2_sim.config import load_sim_config

#: the benchmark measures every source's drift, a stalled one too: its plausibility check warns
#: (and the report says so) instead of refusing the teach
OFF = {"odometry.doppler_scale": False, "odometry.plausibility": "warn"}
FLAT = {"odometry.lidar_attitude.mode": "off"}  # kiss-icp is 3-D: its attitude stays off anyway (auto)
SOURCES = {
    "kiss-icp": {"odometry.source": "kiss-icp", "odometry.min_height_m": None, **OFF},
    "kiss-icp-no-ground": {"odometry.source": "kiss-icp", "odometry.min_height_m": -0.4, **OFF},
    "kiss-icp + Doppler scale": {"odometry.source": "kiss-icp", "odometry.min_height_m": None,
                                 "odometry.plausibility": "warn"},
    "wheel (/odom)": {"odometry.source": "topic:/odom", **OFF, **FLAT},
    "wheel + Doppler scale": {"odometry.source": "topic:/odom", "odometry.plausibility": "warn", **FLAT},
    "wheel + Doppler scale + LiDAR attitude (default)": {"odometry.source": "topic:/odom",
                                                         "odometry.plausibility": "warn"},
}


def segment_errors(G: np.ndarray, E: np.ndarray, length_m: float = 10.0) -> tuple[float, float, float]:
    """Mean relative translation error (%), yaw error (deg/m) and roll/pitch error (the larger
    of the two, deg/m) over segments of ``length_m``."""
    from scipy.spatial.transform import Rotation

    p = G[:, :3, 3]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    te, ye, tilt = [], [], []
    for i in range(0, len(G), 5):
        j = int(np.searchsorted(s, s[i] + length_m))
        if j >= len(G):
            break
        D = invert(invert(G[i]) @ G[j]) @ (invert(E[i]) @ E[j])
        te.append(np.linalg.norm(D[:3, 3]) / length_m * 100.0)
        ye.append(np.degrees(abs(np.arctan2(D[1, 0], D[0, 0]))) / length_m)
        tilt.append(np.abs(Rotation.from_matrix(D[:3, :3]).as_euler("ZYX", degrees=True)[1:]).max() / length_m)
    return tuple(float(np.mean(v)) if v else float("nan") for v in (te, ye, tilt))


def main() -> None:
    from ltr2_core.validate import OneLineParser, existing_file

    ap = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bags", nargs="+", type=existing_file, required=True)
    ap.add_argument("--out", type=Path, default=Path("runs/bench/teach_odometry"))
    ap.add_argument("--sources", nargs="+", default=list(SOURCES))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    sensors = load_sim_config()
    results, tracks = [], {}
    for bag_path in args.bags:
        with bagio.Bag(bag_path) as bag:
            ext = bagio.read_extrinsics(bag)
            T_bl = ext[sensors.lidar.frame_id]
            gt_t, gt_T, _ = bagio.read_odometry(bag, "/ground_truth/odom")
            for name in args.sources:
                cfg = load_teach_config(None, SOURCES[name])
                t0 = time.perf_counter()
                track = teach_odometry(bag, cfg, sensors, T_bl)
                dt = time.perf_counter() - t0
                ok = (track.stamps >= gt_t[0]) & (track.stamps <= gt_t[-1])
                G = bagio.interpolate_pose(gt_t, gt_T, track.stamps[ok]) @ T_bl
                E = track.T_route_lidar[ok]
                G = np.einsum("ij,njk->nik", invert(G[0]), G)
                E = np.einsum("ij,njk->nik", invert(E[0]), E)
                gt_len = float(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1).sum())
                est_len = float(np.linalg.norm(np.diff(E[:, :3, 3], axis=0), axis=1).sum())
                rel_t, rel_yaw, rel_tilt = segment_errors(G, E)
                row = {"bag": bag_path.name, "source": name, "frames": int(ok.sum()), "gt_length_m": round(gt_len, 2),
                       "length_error_pct": round(100 * (est_len - gt_len) / gt_len, 2),
                       "final_error_m": round(float(np.linalg.norm(E[-1, :3, 3] - G[-1, :3, 3])), 3),
                       "rel_translation_pct_10m": round(rel_t, 2), "rel_yaw_deg_per_m_10m": round(rel_yaw, 4),
                       "rel_roll_pitch_deg_per_m_10m": round(rel_tilt, 4),
                       "time_s": round(dt, 1), "ms_per_frame": round(1e3 * dt / max(len(track), 1), 1),
                       "scale_correction": track.scale_correction,
                       "attitude_correction": track.attitude_correction}
                print(json.dumps(row), flush=True)
                results.append(row)
                tracks[(bag_path.name, name)] = (G, E)
    (args.out / "results.json").write_text(json.dumps(
        {"benchmark": "teach_odometry", "git_revision": git_revision(), "sources": SOURCES,
         "config": json.loads(load_teach_config().odometry.model_dump_json()), "results": results}, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.bags), figsize=(6 * len(args.bags), 5), squeeze=False)
    for ax, bag_path in zip(axes[0], args.bags, strict=True):
        first = True
        for name in args.sources:
            G, E = tracks[(bag_path.name, name)]
            if first:
                ax.plot(G[:, 0, 3], G[:, 1, 3], "k-", lw=2, label="ground truth")
                first = False
            ax.plot(E[:, 0, 3], E[:, 1, 3], "-", lw=1, label=name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(bag_path.name, fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "drift.png", dpi=110)
    print(f"wrote {args.out}/results.json and drift.png")


if __name__ == "__main__":
    main()
