#!/usr/bin/env python3
"""rostest node: the repeat node localizes a recorded repeat bag against its teach route.

Run by ``repeat_bag.test``, beside the repeat node (in-process CMR, no lockstep acks) started
with ``~wait_for_route_s``:

1. Records a short teach and a repeat bag of the same scenario and seed (``ltr2_sim.record``)
   and builds the route from the teach with ground-truth odometry and fixed 1 m node
   selection (see repeat_test_util: the route frame is then the world moved to the first
   teach LiDAR pose).
2. Waits for the repeat node to load the route and the method (status
   ``waiting_for_extrinsics``), then plays the repeat bag's radar, /odom, /tf and /tf_static
   with ``rosbag play --clock -r ~play_rate`` (the .test sets /use_sim_time): the node's
   stale check and stamps run on the bag's clock.
3. Every published ``~pose`` is compared with the repeat bag's ground truth at its stamp,
   in the route frame. Asserts: the median position error is below ``~max_median_error_m``
   and the median cross-track error below ``~max_median_lateral_m``; at least
   ``~min_pose_fraction`` of the played radar frames gave a pose; /cmd_vel was published
   and commanded motion; the pose covariance is symmetric with a non-negative diagonal; the
   node records its run into the route (``~record``): frames for at least half the poses,
   its registration mode, the shipped checkpoint for the CMR (the server's report with
   ``registration:=service``) and the method's start pose on the successful registrations.

The tolerances (see repeat_bag.test for the measurement behind them) are about the shipped
CMR's accuracy, not the node: the same check with ``method:=icp`` passes with 0.3 m.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import unittest
from pathlib import Path

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from std_msgs.msg import String

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import repeat_test_util as util  # noqa: E402
from rostest_util import wait_wall  # noqa: E402

NAME = "repeat_bag_check"


class RepeatBagTest(unittest.TestCase):
    def test_localizes_the_repeat_bag(self) -> None:
        t_start = time.monotonic()
        workdir = Path(rospy.get_param("~workdir"))
        scenario = str(rospy.get_param("~scenario", "smoke"))
        seed = int(rospy.get_param("~seed", 5))
        length = float(rospy.get_param("~length", 20.0))
        rate = float(rospy.get_param("~play_rate", 0.5))
        max_median = float(rospy.get_param("~max_median_error_m", 0.3))
        max_lateral = float(rospy.get_param("~max_median_lateral_m", 0.15))
        min_fraction = float(rospy.get_param("~min_pose_fraction", 0.5))
        status_topic = str(rospy.get_param("~status_topic", "/ltr2/repeat/status"))
        pose_topic = str(rospy.get_param("~pose_topic", "/ltr2/repeat/pose"))
        keep = bool(rospy.get_param("~keep", False))
        method = str(rospy.get_param("~method", "cmr"))

        lock = threading.Lock()
        poses: list[tuple[float, np.ndarray, np.ndarray]] = []
        cmds: list[tuple[float, float]] = []
        status: dict = {}

        def on_pose(msg: Odometry) -> None:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            from scipy.spatial.transform import Rotation

            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
            T[:3, 3] = [p.x, p.y, p.z]
            with lock:
                poses.append((msg.header.stamp.to_sec(), T, np.asarray(msg.pose.covariance).reshape(6, 6)))

        def on_cmd(msg: Twist) -> None:
            with lock:
                cmds.append((msg.linear.x, msg.angular.z))

        def on_status(msg: String) -> None:
            status.clear()
            status.update(json.loads(msg.data))

        rospy.Subscriber(pose_topic, Odometry, on_pose, queue_size=1000)
        rospy.Subscriber("/cmd_vel", Twist, on_cmd, queue_size=1000)
        rospy.Subscriber(status_topic, String, on_status, queue_size=10)

        built = util.build_route(workdir, scenario, seed, length, repeat_bag=True)
        try:
            wait_wall(lambda: status.get("state") in ("waiting_for_extrinsics", "failed", "ready"), 240,
                      f"the repeat node to load the route ({status_topic})")
            self.assertNotEqual(status.get("state"), "failed", f"the repeat node failed: {status.get('reason')}")
            t_play = time.monotonic()
            topics = ["/radar_enhanced_pcl", "/odom", "/tf", "/tf_static"]
            play = subprocess.Popen(["rosbag", "play", "--clock", "-q", "-r", f"{rate:g}", "-d", "1",
                                     str(built["repeat_bag"]), "--topics", *topics],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
            try:
                _, err = play.communicate(timeout=600)
            except subprocess.TimeoutExpired:
                os.killpg(play.pid, signal.SIGINT)
                play.wait(10)
                raise AssertionError("rosbag play did not finish within 600 s") from None
            self.assertEqual(play.returncode, 0, f"rosbag play failed: {err.decode()[-500:]}")
            time.sleep(2.0)  # the last frames
            play_s = time.monotonic() - t_play

            from ltr2_cmr import bagio

            T_w_route, _, _, _ = util.world_route(built["teach_bag"])
            T_route_w = np.linalg.inv(T_w_route)
            gt_t, gt_T, _ = bagio.read_odometry(built["repeat_bag"], "/ground_truth/odom")
            n_radar = len(bagio.topic_stamps(built["repeat_bag"], "/radar_enhanced_pcl", source="header"))
            with lock:
                got = list(poses)
                commands = list(cmds)
            self.assertGreater(len(got), 0, f"no pose on {pose_topic}; last status {status}")
            err = []
            for t, T, _ in got:
                if gt_t[0] <= t <= gt_t[-1]:
                    err.append(util.planar_errors(T, T_route_w @ bagio.interpolate_pose(gt_t, gt_T, t)))
            e = np.asarray(err)
            med, med_lat = float(np.median(e[:, 0])), float(np.median(np.abs(e[:, 2])))
            rospy.loginfo(
                "repeat bag: %d poses for %d radar frames (%.0f %%); position error median %.3f m, mean %.3f m, "
                "p90 %.3f m, max %.3f m; along-track mean %+.3f m; |cross-track| median %.3f m; "
                "%d /cmd_vel; final status %s (%s); recording+route %.0f s, play %.0f s at %gx, total %.0f s",
                len(got), n_radar, 100.0 * len(got) / n_radar, med, e[:, 0].mean(), np.percentile(e[:, 0], 90),
                e[:, 0].max(), e[:, 1].mean(), med_lat, len(commands), status.get("state"), status.get("reason"),
                built["teach_s"] + built.get("repeat_s", 0) + built["route_s"], play_s, rate,
                time.monotonic() - t_start)
            self.assertLess(med, max_median, f"median position error {med:.3f} m")
            self.assertLess(med_lat, max_lateral, f"median cross-track error {med_lat:.3f} m")
            self.assertGreaterEqual(len(got) / n_radar, min_fraction, "too many radar frames without a pose")
            self.assertGreater(len(commands), 0, "no /cmd_vel")
            self.assertTrue(any(abs(v) > 0.05 for v, _ in commands), "/cmd_vel never commanded motion")
            cov = [C for _, _, C in got if np.any(C)]
            self.assertTrue(cov, "no pose carried a covariance")
            for C in cov:
                self.assertTrue(np.allclose(C, C.T, atol=1e-9) and np.all(np.diag(C) >= 0.0), f"bad covariance {C}")
            # the run is being recorded into the route (committed frames are readable while the
            # node runs; it finishes at the route's end or at shutdown), with the checkpoint the
            # registration used: the server's own report with registration:=service
            rec = util.recorded_run(built["route"])
            rospy.loginfo("repeat bag: recorded run %s", {k: v for k, v in rec.items() if k != "meta"})
            self.assertEqual(rec["runs"], 1, "the repeat node did not record its run into the route")
            self.assertGreater(rec["frames"], 0.5 * len(got))
            self.assertEqual(rec["meta"]["settings"]["registration"], status.get("registration"))
            if method in ("cmr", "cmr-gicp"):
                ck = rec["meta"]["checkpoint"]
                self.assertEqual(ck.get("source"), "shipped", f"checkpoint of the run: {ck}")
                self.assertEqual(status.get("checkpoint", {}).get("path"), ck.get("path"))
                self.assertTrue(rec["meta"]["config_hash"], "no network config hash in the run's metadata")
            self.assertGreater(rec["start_fraction"], 0.9, "successful registrations without their start pose")
        finally:
            if not keep:
                shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    rospy.init_node(NAME)
    rostest.rosrun("ltr2", NAME, RepeatBagTest, sys.argv)
