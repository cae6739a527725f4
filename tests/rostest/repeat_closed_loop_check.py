#!/usr/bin/env python3
"""rostest node: the repeat node drives the simulated Scout along a taught route to its end.

Run by ``repeat_closed_loop.test``: the sim node (repeat phase, ``driver: cmd_vel``,
``lockstep: true``, ``hold_on_finish: false``, sim time) and the repeat node (in-process CMR,
``~wait_for_route_s``) start with the test; the sim waits for its lockstep consumer while

1. this checker records the teach drive of the same scenario and seed and builds the route
   (repeat_test_util: ground-truth teach odometry, so the route frame is the world moved to
   the first teach LiDAR pose);
2. the repeat node loads it, reads the extrinsics from the sim's /tf_static, subscribes to
   the radar and acks each frame, which starts the sim;
3. the checker follows /ground_truth/odom, /sim/status and the repeat node's ~status and
   ~pose until the repeat reports ``done`` (the route's end) and the base has stopped.

Asserts (``~`` parameters): the repeat reports ``done`` within ``~timeout_s`` wall seconds;
the base's final distance to the route's end (the teach drive's last base position) is
below ``~max_end_distance_m``; it never left the teach path by more than
``~max_deviation_m`` once localized; it never reported ``fault`` or ``failed``; its run was
recorded into the route and finished at the route's end, every processed frame in it, with
the checkpoint the node reported and the method's start poses. Logged: the
sim's own end flag (/sim/status ``finished``: progress within the sim's end tolerance of its
path, not of the taught route), the localization error of ~pose against ground truth, and
the timings.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import threading
import time
import unittest
from pathlib import Path

import numpy as np
import rospy
import rostest
from nav_msgs.msg import Odometry
from std_msgs.msg import String

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import repeat_test_util as util  # noqa: E402

NAME = "repeat_closed_loop_check"


def _matrix(pose) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    p, q = pose.position, pose.orientation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [p.x, p.y, p.z]
    return T


class ClosedLoopTest(unittest.TestCase):
    def test_drives_the_route_to_its_end(self) -> None:
        t_start = time.monotonic()
        workdir = Path(rospy.get_param("~workdir"))
        scenario = str(rospy.get_param("~scenario", "smoke"))
        seed = int(rospy.get_param("~seed", 5))
        length = float(rospy.get_param("~length", 20.0))
        timeout_s = float(rospy.get_param("~timeout_s", 300.0))
        max_end = float(rospy.get_param("~max_end_distance_m", 1.0))
        max_dev = float(rospy.get_param("~max_deviation_m", 1.0))
        status_topic = str(rospy.get_param("~status_topic", "/ltr2/repeat/status"))
        pose_topic = str(rospy.get_param("~pose_topic", "/ltr2/repeat/pose"))
        keep = bool(rospy.get_param("~keep", False))

        lock = threading.Lock()
        gt: list[tuple[float, np.ndarray, float]] = []
        poses: list[tuple[float, np.ndarray]] = []
        states: list[str] = []
        sim_states: list[str] = []
        last_status: dict = {}
        t_done: list[float] = []

        def on_gt(msg: Odometry) -> None:
            with lock:
                gt.append((msg.header.stamp.to_sec(), _matrix(msg.pose.pose), abs(msg.twist.twist.linear.x)))

        def on_pose(msg: Odometry) -> None:
            with lock:
                poses.append((msg.header.stamp.to_sec(), _matrix(msg.pose.pose)))

        def on_status(msg: String) -> None:
            d = json.loads(msg.data)
            last_status.clear()
            last_status.update(d)
            if not states or states[-1] != d.get("state"):
                states.append(d.get("state"))
            if d.get("state") == "done" and not t_done:
                t_done.append(time.monotonic())

        def on_sim(msg: String) -> None:
            if not sim_states or sim_states[-1] != msg.data:
                sim_states.append(msg.data)

        rospy.Subscriber("/ground_truth/odom", Odometry, on_gt, queue_size=1000)
        rospy.Subscriber(pose_topic, Odometry, on_pose, queue_size=1000)
        rospy.Subscriber(status_topic, String, on_status, queue_size=100)
        rospy.Subscriber("/sim/status", String, on_sim, queue_size=100)

        built = util.build_route(workdir, scenario, seed, length, repeat_bag=False)
        try:
            T_w_route, T_bl, teach_t, teach_T = util.world_route(built["teach_bag"])
            end_xy = teach_T[-1][:2, 3]  # the teach drive's last base pose = the route's end
            teach_xy = teach_T[:, :2, 3]
            t_route = time.monotonic()
            deadline = t_route + timeout_s
            while not t_done:
                self.assertFalse(rospy.is_shutdown(), "shut down while driving")
                self.assertNotIn(last_status.get("state"), ("fault", "failed"),
                                 f"the repeat node reported {last_status}")
                if time.monotonic() > deadline:
                    with lock:
                        where = gt[-1][1][:2, 3] if gt else None
                    raise AssertionError(f"no 'done' within {timeout_s:.0f} s; last status {last_status}; "
                                         f"states {states}; sim {sim_states}; base at {where}")
                time.sleep(0.2)
            drive_s = time.monotonic() - t_route
            # the base has stopped: a second of sim time with |v| < 1 cm/s
            t_stop = time.monotonic() + 30.0
            while time.monotonic() < t_stop:
                with lock:
                    recent = [v for t, _, v in gt if t >= gt[-1][0] - 1.0] if gt else []
                    span = gt[-1][0] - gt[0][0] if gt else 0.0
                if span > 1.0 and recent and max(recent) < 0.01:
                    break
                time.sleep(0.2)
            time.sleep(1.0)  # a last /sim/status
            with lock:
                track = list(gt)
                est = list(poses)
            final = track[-1][1][:2, 3]
            end_dist = float(np.linalg.norm(final - end_xy))
            # deviation from the teach path once the repeat drove (the first pose is published
            # after the localization)
            t_loc = est[0][0] if est else track[0][0]
            xy = np.array([T[:2, 3] for t, T, _ in track if t >= t_loc])
            d = np.min(np.linalg.norm(xy[:, None, :] - teach_xy[None, ::5, :], axis=2), axis=1) if len(xy) else [0]
            dev = float(np.max(d))
            # localization error of ~pose against the ground truth at its stamp (route frame)
            from ltr2_cmr import bagio

            gt_t = np.array([t for t, _, _ in track])
            gt_T = np.stack([T for _, T, _ in track])
            T_route_w = np.linalg.inv(T_w_route)
            err = np.array([util.planar_errors(T, T_route_w @ bagio.interpolate_pose(gt_t, gt_T, t))
                            for t, T in est if gt_t[0] <= t <= gt_t[-1]]).reshape(-1, 3)
            rospy.loginfo(
                "closed loop: repeat done after %.1f s wall of driving (sim t %.1f s); final base %.3f m from the "
                "route end (teach end %s, base %s); max deviation from the teach path %.3f m; localization error "
                "median %.3f m, along-track mean %+.3f m, |cross-track| median %.3f m over %d poses; repeat states "
                "%s; sim states %s; route built in %.0f s; total %.0f s",
                drive_s, track[-1][0] - track[0][0], end_dist, np.round(end_xy, 3), np.round(final, 3), dev,
                float(np.median(err[:, 0])) if len(err) else float("nan"),
                float(err[:, 1].mean()) if len(err) else float("nan"),
                float(np.median(np.abs(err[:, 2]))) if len(err) else float("nan"), len(err), states, sim_states,
                built["teach_s"] + built["route_s"], time.monotonic() - t_start)
            self.assertLess(end_dist, max_end, f"stopped {end_dist:.3f} m from the route's end")
            self.assertLess(dev, max_dev, f"left the teach path by {dev:.3f} m")
            self.assertNotIn("fault", states)
            # the run was recorded into the route, and finished at the route's end
            rec = util.recorded_run(built["route"])
            rospy.loginfo("closed loop: recorded run %s", {k: v for k, v in rec.items() if k != "meta"})
            self.assertEqual(rec["runs"], 1, "the repeat node did not record its run into the route")
            self.assertTrue(rec["complete"] and rec["summary"]["end"] == "route end", f"run not finished: {rec}")
            self.assertEqual(rec["frames"], rec["summary"]["frames_recorded"])
            self.assertGreater(rec["frames"], 100)
            self.assertEqual(rec["meta"]["kind"], "node")
            self.assertTrue(rec["meta"]["checkpoint"].get("path") and rec["meta"]["config_hash"],
                            f"no checkpoint in the run's metadata: {rec['meta'].get('checkpoint')}")
            self.assertEqual(rec["meta"]["checkpoint"]["source"], last_status.get("checkpoint", {}).get("source"))
            self.assertGreater(rec["start_fraction"], 0.9, "successful registrations without their start pose")
        finally:
            if not keep:
                shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    rospy.init_node(NAME)
    rostest.rosrun("ltr2", NAME, ClosedLoopTest, sys.argv)
