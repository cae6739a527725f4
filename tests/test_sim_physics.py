"""Physical checks on bags recorded by the simulator, read back with Debian's rosbag.

Short routes keep this quick; the checks are the ones a sceptical reviewer would make
of real data: ring count and rates, radar density, Doppler against ground truth,
moving objects, smoke, multipath and odometry drift.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ltr2_core.se3 import from_quaternion_xyzw
from ltr2_sim.config import load_sim_config
from ltr2_sim.record import record
from ltr2_sim.scenarios import build_world
from ltr2_sim.types import RadarScan

rosbag = pytest.importorskip("rosbag")
#: every test here checks a recorded bag
pytestmark = pytest.mark.integration

LENGTH = 40.0
CFG = load_sim_config()


class Recording:
    """A recorded bag plus the simulator's own labels of its radar frames."""

    def __init__(self, root: Path, scenario: str, phase: str, seed: int = 3):
        self.scenario, self.phase, self.seed = scenario, phase, seed
        self.bag_path = root / f"{scenario}_{phase}.bag"
        self.labels: dict[int, RadarScan] = {}

        def keep(event, sim):
            if isinstance(event, RadarScan):
                self.labels[round(event.stamp * 1e3)] = event

        self.summary = record(scenario, seed, self.bag_path, phase, LENGTH, CFG, progress=False, on_event=keep)
        self.world = build_world(scenario, seed, LENGTH, phase, CFG.world).world
        self.messages: dict[str, list] = {}
        with rosbag.Bag(str(self.bag_path)) as bag:
            for topic, msg, _ in bag.read_messages():
                self.messages.setdefault(topic, []).append(msg)
        self.gt_t = np.array([m.header.stamp.to_sec() for m in self.messages["/ground_truth/odom"]])
        self.gt = self.messages["/ground_truth/odom"]
        static = self.messages["/tf_static"][0].transforms
        self.T_base = {tf.child_frame_id: _tf_matrix(tf.transform) for tf in static}

    def gt_at(self, stamp: float):
        i = int(np.argmin(np.abs(self.gt_t - stamp)))
        m = self.gt[i]
        p, q = m.pose.pose.position, m.pose.pose.orientation
        T = from_quaternion_xyzw([q.x, q.y, q.z, q.w], [p.x, p.y, p.z])
        v = np.array([m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z])
        w = np.array([m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z])
        return T, v, w

    def label(self, msg) -> RadarScan:
        from ltr2_sim.types import SIM_EPOCH

        return self.labels[round((msg.header.stamp.to_sec() - SIM_EPOCH) * 1e3)]


def _tf_matrix(tf) -> np.ndarray:
    q, t = tf.rotation, tf.translation
    return from_quaternion_xyzw([q.x, q.y, q.z, q.w], [t.x, t.y, t.z])


def _radar_arrays(msg) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    xyz = np.array([[p.x, p.y, p.z] for p in msg.points])
    channels = {c.name: np.asarray(c.values) for c in msg.channels}
    return xyz, channels


def _doppler_residuals(rec: Recording, msg) -> tuple[np.ndarray, RadarScan]:
    """Measured Doppler minus -r̂·v from the ground-truth twist (body frame) and extrinsics."""
    xyz, ch = _radar_arrays(msg)
    _, v_body, w_body = rec.gt_at(msg.header.stamp.to_sec())
    T_br = rec.T_base["oculii"]
    v_radar = T_br[:3, :3].T @ (v_body + np.cross(w_body, T_br[:3, 3]))
    unit = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    return ch["Doppler"] - (-unit @ v_radar), rec.label(msg)


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("simbags")
    return {
        "smoke_teach": Recording(root, "smoke", "teach"),
        "smoke_repeat": Recording(root, "smoke", "repeat"),
        "pedestrians_repeat": Recording(root, "pedestrians", "repeat"),
    }


def _rate(msgs) -> float:
    t = np.array([m.header.stamp.to_sec() for m in msgs])
    return (len(t) - 1) / (t[-1] - t[0])


def test_lidar_has_32_rings_at_10_hz(bags):
    rec = bags["smoke_teach"]
    msgs = rec.messages["/rslidar_points"]
    assert rec.summary.reached_end
    assert _rate(msgs) == pytest.approx(10.0, abs=0.05)
    m = msgs[len(msgs) // 2]
    assert (m.width, m.height, m.point_step, m.is_dense) == (32, 1800, 26, False)
    assert [(f.name, f.offset, f.datatype) for f in m.fields] == [
        ("x", 0, 7),
        ("y", 4, 7),
        ("z", 8, 7),
        ("intensity", 12, 7),
        ("ring", 16, 4),
        ("timestamp", 18, 8),
    ]
    from sensor_msgs import point_cloud2

    pts = np.array(list(point_cloud2.read_points(m, field_names=("x", "ring", "timestamp"))))
    assert set(pts[:, 1].astype(int)) == set(range(32))
    valid = np.isfinite(pts[:, 0])
    assert 0.3 < valid.mean() < 1.0  # sky beams return nothing; NaNs are kept
    # A sweep spans 0.1 s and ends at the header stamp.
    assert pts[:, 2].max() == pytest.approx(m.header.stamp.to_sec(), abs=1e-3)
    assert pts[:, 2].max() - pts[:, 2].min() == pytest.approx(0.1, abs=1e-3)


def test_radar_rate_and_density(bags):
    msgs = bags["smoke_teach"].messages["/radar_enhanced_pcl"]
    assert _rate(msgs) == pytest.approx(14.0, abs=0.05)
    counts = np.array([len(m.points) for m in msgs])
    assert 150 <= np.median(counts) <= 500
    assert [c.name for c in msgs[0].channels] == ["Doppler", "Range", "Power", "Alpha", "Beta"]
    pcl2 = bags["smoke_teach"].messages["/radar_enhanced_pcl2"]
    assert len(pcl2) == len(msgs) and len(pcl2[0].fields) == 17 and pcl2[0].point_step == 68
    assert msgs[0].header.frame_id == "oculii"


def test_static_doppler_matches_ground_truth(bags):
    rec = bags["smoke_teach"]
    residuals = []
    for msg in rec.messages["/radar_enhanced_pcl"][10:]:
        res, lab = _doppler_residuals(rec, msg)
        static = ~lab.label_moving & ~lab.label_clutter
        residuals.append(res[static])
    res = np.concatenate(residuals)
    sigma = CFG.radar.doppler_noise_mps
    # Gaussian noise of sigma: median |r| = 0.674 sigma; allow for interpolation and terrain.
    assert np.median(np.abs(res)) < 1.0 * sigma
    assert np.mean(np.abs(res) < 4 * sigma) > 0.97


def test_moving_objects_disagree_with_ego_motion(bags):
    rec = bags["pedestrians_repeat"]
    moving_res, static_res = [], []
    for msg in rec.messages["/radar_enhanced_pcl"]:
        res, lab = _doppler_residuals(rec, msg)
        moving_res.append(res[lab.label_moving])
        static_res.append(res[~lab.label_moving & ~lab.label_clutter])
    moving = np.abs(np.concatenate(moving_res))
    static = np.abs(np.concatenate(static_res))
    assert len(moving) > 100, "the pedestrians scenario must put walkers in the radar's view"
    sigma = CFG.radar.doppler_noise_mps
    assert np.mean(moving > 4 * sigma) > 0.5
    assert np.mean(static > 4 * sigma) < 0.03


def _smoke_box(rec: Recording):
    assert rec.world.smoke, "the smoke scenario's repeat state must hold a smoke cloud"
    return rec.world.smoke[0]


def test_smoke_blocks_lidar_but_not_radar(bags):
    teach, repeat = bags["smoke_teach"], bags["smoke_repeat"]
    box = _smoke_box(repeat)
    assert not teach.world.smoke
    from sensor_msgs import point_cloud2

    def lidar_ranges(msg):
        pts = np.array(list(point_cloud2.read_points(msg, field_names=("x", "y", "z"))))
        return np.linalg.norm(pts, axis=1)

    def sensor_position(rec, msg):
        T, _, _ = rec.gt_at(msg.header.stamp.to_sec())
        return (T @ rec.T_base["rslidar"])[:3, 3]

    teach_lidar = teach.messages["/rslidar_points"]
    teach_pos = np.array([sensor_position(teach, m) for m in teach_lidar])
    blocked, compared = 0, 0
    for msg in repeat.messages["/rslidar_points"]:
        p = sensor_position(repeat, msg)
        if not box.contains(p)[0]:
            continue
        j = int(np.argmin(np.linalg.norm(teach_pos - p, axis=1)))
        if np.linalg.norm(teach_pos[j] - p) > 0.5:
            continue
        r_teach, r_rep = lidar_ranges(teach_lidar[j]), lidar_ranges(msg)
        seen = np.isfinite(r_teach) & (r_teach > 3.0)
        lost_or_early = ~np.isfinite(r_rep[seen]) | (r_rep[seen] < r_teach[seen] - 1.0)
        blocked += int(lost_or_early.sum())
        compared += int(seen.sum())
    assert compared > 10000, "the repeat drive must pass through the smoke cloud"
    assert blocked / compared > 0.6

    def radar_stats(rec, inside: bool):
        counts, ranges = [], []
        for msg in rec.messages["/radar_enhanced_pcl"]:
            T, _, _ = rec.gt_at(msg.header.stamp.to_sec())
            if bool(box.contains((T @ rec.T_base["oculii"])[:3, 3])[0]) == inside:
                _, ch = _radar_arrays(msg)
                counts.append(len(ch["Range"]))
                ranges.append(np.median(ch["Range"]))
        return np.median(counts), np.median(ranges)

    n_teach, r_teach = radar_stats(teach, inside=True)  # same place, clear air
    n_rep, r_rep = radar_stats(repeat, inside=True)
    assert n_rep == pytest.approx(n_teach, rel=0.15)
    assert r_rep == pytest.approx(r_teach, rel=0.3)


def test_multipath_ghosts_below_ground_and_behind_walls(bags):
    rec = bags["smoke_teach"]
    below, behind, ghosts = 0, 0, 0
    for msg in rec.messages["/radar_enhanced_pcl"][::2]:
        xyz, _ = _radar_arrays(msg)
        lab = rec.label(msg)
        T, _, _ = rec.gt_at(msg.header.stamp.to_sec())
        T_wr = T @ rec.T_base["oculii"]
        world = xyz @ T_wr[:3, :3].T + T_wr[:3, 3]
        ground = rec.world.terrain.height(world[:, 0], world[:, 1])
        under = world[:, 2] < ground - 0.3
        below += int(np.sum(under & lab.label_ghost))
        dirs = world - T_wr[:3, 3]
        rng_m = np.linalg.norm(dirs, axis=1)
        hits = rec.world.cast(T_wr[:3, 3], dirs / rng_m[:, None], 0.0, include_dynamic=False)
        beyond = (hits.t < rng_m - 1.5) & ~under & ~lab.label_clutter
        behind += int(np.sum(beyond & lab.label_ghost))
        ghosts += int(lab.label_ghost.sum())
    assert below > 20, "ground multipath must mirror targets below the ground"
    assert behind > 20, "wall multipath must put ghosts behind walls"
    assert ghosts > below


def test_wheel_odometry_drifts_like_a_skid_steer(bags):
    rec = bags["smoke_teach"]
    odom = rec.messages["/odom"]
    assert _rate(odom) == pytest.approx(50.0, abs=0.5)
    p_odom = np.array([[m.pose.pose.position.x, m.pose.pose.position.y] for m in odom])
    T0, _, _ = rec.gt_at(odom[0].header.stamp.to_sec())
    T1, _, _ = rec.gt_at(odom[-1].header.stamp.to_sec())
    from ltr2_core.se3 import invert

    gt_end_in_start = (invert(T0) @ T1)[:2, 3]
    error = np.linalg.norm(p_odom[-1] - gt_end_in_start)
    driven = rec.summary.distance_m
    assert driven == pytest.approx(LENGTH, rel=0.1)
    assert 0.002 * driven < error < 0.1 * driven  # drifts, but stays plausible
    assert odom[0].header.frame_id == "odom" and odom[0].child_frame_id == "base_link"


def test_rosbag_info_reads_a_recorded_bag(bags):
    import subprocess

    rec = bags["smoke_repeat"]
    out = subprocess.run(["rosbag", "info", str(rec.bag_path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for topic, kind in [
        ("/rslidar_points", "sensor_msgs/PointCloud2"),
        ("/radar_enhanced_pcl", "sensor_msgs/PointCloud"),
        ("/radar_enhanced_pcl2", "sensor_msgs/PointCloud2"),
        ("/odom", "nav_msgs/Odometry"),
        ("/tf", "tf2_msgs/TFMessage"),
        ("/tf_static", "tf2_msgs/TFMessage"),
        ("/ground_truth/odom", "nav_msgs/Odometry"),
    ]:
        line = next(ln for ln in out.stdout.splitlines() if topic + " " in ln)
        assert kind in line
        assert f"{len(rec.messages[topic])} msg" in line


def test_radar_only_recording_matches_the_full_one(bags, tmp_path):
    """``record(lidar=False)`` drops the LiDAR and nothing else: the radar, odometry and ground
    truth are message for message those of the full recording (the LiDAR has its own random
    stream), so a radar-only repeat bag can stand in for the full one in training and open loop."""
    full = bags["smoke_repeat"]
    path = tmp_path / "radar_only.bag"
    record(full.scenario, full.seed, path, full.phase, LENGTH, CFG, progress=False, lidar=False)
    with rosbag.Bag(str(path)) as bag:
        topics = bag.get_type_and_topic_info().topics
        assert "/rslidar_points" not in topics
        radar = [m for _, m, _ in bag.read_messages(topics=["/radar_enhanced_pcl"])]
        gt = [m for _, m, _ in bag.read_messages(topics=["/ground_truth/odom"])]
    assert len(radar) == len(full.messages["/radar_enhanced_pcl"]) > 0
    assert len(gt) == len(full.messages["/ground_truth/odom"])
    for a, b in zip(radar[::25], full.messages["/radar_enhanced_pcl"][::25], strict=True):
        assert a.header.stamp == b.header.stamp
        np.testing.assert_array_equal(_radar_arrays(a)[0], _radar_arrays(b)[0])
    assert gt[-1].pose.pose.position.x == full.messages["/ground_truth/odom"][-1].pose.pose.position.x
    assert path.stat().st_size < 0.2 * full.bag_path.stat().st_size
