#!/usr/bin/env python3
"""rostest node: faulty radar messages are rejected frames, and a restarted bag is a reset.

Run by ``repeat_faults.test``, beside the repeat node (no lockstep acks) started with
``~wait_for_route_s``:

1. Records a short teach and repeat bag (``repeat_test_util.build_route``) and builds the route.
2. Plays the repeat bag (``rosbag play --clock -r ~play_rate``; /use_sim_time is set) into the
   node. Once ``~inject_after_poses`` poses came, publishes on the radar topic a copy of the last
   bag radar message stamped 0 (ROS's unset stamp) and one stamped 1e6 s ahead of the clock; each
   is sent again (at most 5 times) until the node's ``~status`` counts it (its radar subscriber
   keeps one message: a copy can be dropped unseen behind a bag frame).
3. Plays the bag again: ROS time jumps back to the bag's start.

Asserts: the copies are counted under ``inputs.rejected`` (``invalid_stamp``, ``future_stamp``);
no ``~status`` ever says ``fault``, ``failed`` or a latched stop ("reset required"); at least
``~min_poses_after`` poses came after the injections in the first play; the second play caused
exactly one automatic reset (``inputs.resets``) and gave at least ``~min_poses_after`` poses;
the route holds two recorded runs, the first ended at the route's end or by the reset.
"""

from __future__ import annotations

import copy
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

import rospy
import rostest
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud
from std_msgs.msg import String

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import repeat_test_util as util  # noqa: E402
from rostest_util import wait_wall  # noqa: E402

NAME = "repeat_faults_check"
RADAR_TOPIC = "/radar_enhanced_pcl"


class RepeatFaultsTest(unittest.TestCase):
    def test_faulty_messages_are_rejected_frames_and_a_restarted_bag_resets(self) -> None:
        t_start = time.monotonic()
        workdir = Path(rospy.get_param("~workdir"))
        scenario = str(rospy.get_param("~scenario", "smoke"))
        seed = int(rospy.get_param("~seed", 5))
        length = float(rospy.get_param("~length", 12.0))
        rate = float(rospy.get_param("~play_rate", 0.5))
        inject_after = int(rospy.get_param("~inject_after_poses", 15))
        min_after = int(rospy.get_param("~min_poses_after", 10))
        status_topic = str(rospy.get_param("~status_topic", "/ltr2/repeat/status"))
        pose_topic = str(rospy.get_param("~pose_topic", "/ltr2/repeat/pose"))
        keep = bool(rospy.get_param("~keep", False))

        lock = threading.Lock()
        poses: list[float] = []  #: wall time of each pose
        statuses: list[dict] = []
        last_radar: list[PointCloud] = []

        def on_pose(msg: Odometry) -> None:
            with lock:
                poses.append(time.monotonic())

        def on_status(msg: String) -> None:
            with lock:
                statuses.append(json.loads(msg.data))

        def on_radar(msg: PointCloud) -> None:
            if msg._connection_header.get("callerid") != rospy.get_name():  # a bag message, not ours
                with lock:
                    last_radar[:] = [msg]

        rospy.Subscriber(pose_topic, Odometry, on_pose, queue_size=1000)
        rospy.Subscriber(status_topic, String, on_status, queue_size=100)
        rospy.Subscriber(RADAR_TOPIC, PointCloud, on_radar, queue_size=1)
        inject = rospy.Publisher(RADAR_TOPIC, PointCloud, queue_size=1)

        def status() -> dict:
            with lock:
                return dict(statuses[-1]) if statuses else {}

        def rejected(reason: str) -> int:
            return int(((status().get("inputs") or {}).get("rejected") or {}).get(reason, 0))

        def play() -> subprocess.Popen:
            return subprocess.Popen(["rosbag", "play", "--clock", "-q", "-r", f"{rate:g}", "-d", "1",
                                     str(built["repeat_bag"]), "--topics", RADAR_TOPIC, "/odom", "/tf", "/tf_static"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)

        def finish(proc: subprocess.Popen) -> None:
            try:
                _, err = proc.communicate(timeout=600)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGINT)
                proc.wait(10)
                raise AssertionError("rosbag play did not finish within 600 s") from None
            self.assertEqual(proc.returncode, 0, f"rosbag play failed: {err.decode()[-500:]}")

        def send(stamp_of, reason: str) -> int:
            """Publish a copy of the last bag frame with the stamp ``stamp_of()`` until ``reason``
            is counted one more; the number of copies sent."""
            before = rejected(reason)
            for k in range(1, 6):
                with lock:
                    msg = copy.deepcopy(last_radar[-1])
                msg.header.stamp = stamp_of()
                inject.publish(msg)
                try:
                    wait_wall(lambda: rejected(reason) > before, 2.0, f"the node to count a {reason} frame")
                    return k
                except AssertionError:
                    continue
            raise AssertionError(f"the node never counted the injected {reason} frame; last status {status()}")

        built = util.build_route(workdir, scenario, seed, length, repeat_bag=True)
        try:
            wait_wall(lambda: status().get("state") in ("waiting_for_extrinsics", "failed", "ready"), 240,
                      f"the repeat node to load the route ({status_topic})")
            self.assertNotEqual(status().get("state"), "failed", f"the repeat node failed: {status().get('reason')}")
            wait_wall(lambda: inject.get_num_connections() > 0, 30, "the repeat node to subscribe to the radar")

            first = play()
            wait_wall(lambda: len(poses) >= inject_after, 300, f"{inject_after} poses from the first play")
            sent_zero = send(lambda: rospy.Time(0), "invalid_stamp")
            sent_future = send(lambda: rospy.Time.from_sec(rospy.get_time() + 1e6), "future_stamp")
            with lock:
                n_at_injection = len(poses)
            finish(first)
            time.sleep(2.0)  # the last frames
            with lock:
                after = len(poses) - n_at_injection
                n_first = len(poses)
            self.assertGreaterEqual(after, min_after, f"only {after} poses after the injected frames")
            resets_before = int((status().get("inputs") or {}).get("resets", 0))

            second = play()  # ROS time jumps back to the bag's start
            finish(second)
            time.sleep(2.0)
            with lock:
                n_second = len(poses) - n_first
                seen = list(statuses)
            last = status()
            inputs = last.get("inputs") or {}
            rospy.loginfo("repeat faults: %d poses in the first play (%d after the injections: %d + %d copies sent), "
                          "%d in the second; inputs %s; final status %s (%s); %.0f s in all",
                          n_first, after, sent_zero, sent_future, n_second, inputs, last.get("state"),
                          last.get("reason"), time.monotonic() - t_start)
            self.assertEqual(resets_before, 0, "a reset before the bag restarted")
            self.assertEqual(int(inputs.get("resets", 0)), 1, f"the restarted bag was not one reset: {inputs}")
            self.assertIn("clock jumped back", str(inputs.get("last_reset")))
            self.assertGreaterEqual(n_second, min_after, f"only {n_second} poses after the automatic reset")
            # each pass is a run of its own in the route: the first ended at the route's end, or by
            # the reset when its estimate had not got there
            from ltr2_gtsam.route_db import Route

            with Route.open(built["route"]) as route:
                runs = route.runs()
            self.assertEqual(len(runs), 2, f"runs recorded: {[r['summary'] for r in runs]}")
            end = str((runs[0]["summary"] or {}).get("end"))
            self.assertTrue(end == "route end" or end.startswith("automatic reset: clock jumped back"), end)
            for d in seen:
                self.assertNotIn(d.get("state"), ("fault", "failed"), f"status {d}")
                if d.get("state") == "stopped":  # stale for a moment is fine, a latched stop is not
                    self.assertNotIn("reset required", str(d.get("reason")), f"a latched stop: {d}")
        finally:
            if not keep:
                shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    rospy.init_node(NAME)
    rostest.rosrun("ltr2", NAME, RepeatFaultsTest, sys.argv)
