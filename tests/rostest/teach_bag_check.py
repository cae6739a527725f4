#!/usr/bin/env python3
"""rostest node: a simulated teach bag played into launch/teach.launch becomes a route.

Run by ``teach_bag.test``, which starts the teach node (``odometry:=topic:/odom``, adaptive
selection, ``idle_finish_s:=3``) with ``~bag`` and ``~route`` under build/rostest/teach_bag/.

1. Records a short teach drive with the pure simulator API
   (``ltr2_sim.record.record("smoke", seed 7, 15 m)``) into a temporary directory.
2. Waits for the teach node's ``~status`` to say ``recording`` (the recorder has subscribed
   every topic), then plays the bag with ``rosbag play --wait-for-subscribers``.
3. The LiDAR falls silent with the end of the bag; ``idle_finish_s`` later the node stops
   the recorder and builds the route. Waits (``~build_timeout_s``) for state ``done``.
4. Checks the route: complete, >= 2 nodes, the nodes' length within 25 % of the driven
   15 m, one odometry sample per recorded LiDAR frame and the recorded frames equal to the
   played ones, the metadata naming the recorded bag and the selection, every node's scan
   decoding, the first and last LiDAR frame among the nodes; and that the node exits
   (``exit_on_done``) leaving a closed, indexed bag.

LiDAR frame count tolerance: the node reports ``recording`` once the master lists the
recorder as a subscriber of every topic, and rosbag play waits for a subscriber on every
topic; TCPROS does not drop messages for a connected subscriber (rosbag play's queue of 100
is never full at 10 Hz), so normally every frame is recorded. But on /rslidar_points the
teach node's own idle monitor is a second subscriber: rosbag play may start when the
monitor's connection is up and the recorder's is still being set up, and then misses the
first frame or two (10 Hz: 0.1 s each). So up to ``~max_missing_frames`` (2) frames may be
missing, and only at the start: the recorded frames' header stamps must equal the played
ones from the first recorded frame on, with none missing in the middle or at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import unittest
from pathlib import Path

import numpy as np
import rosgraph
import rospy
import rostest
from std_msgs.msg import String

NAME = "teach_bag_check"
HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))
from rostest_util import wait_wall as wait_for  # noqa: E402


class StatusLog:
    def __init__(self, topic: str) -> None:
        self.lock = threading.Lock()
        self.rows: list[dict] = []
        self.sub = rospy.Subscriber(topic, String, self._cb, queue_size=100)

    def _cb(self, msg: String) -> None:
        with self.lock:
            self.rows.append(json.loads(msg.data))

    @property
    def last(self) -> dict:
        with self.lock:
            return dict(self.rows[-1]) if self.rows else {}

    def states(self) -> list[str]:
        with self.lock:
            out: list[str] = []
            for r in self.rows:
                if not out or out[-1] != r.get("state"):
                    out.append(r.get("state"))
            return out


def node_alive(name: str) -> bool:
    """The node answers on its XML-RPC API (the master keeps a dead node's name until every
    registration of it is gone, so the master's lookupNode alone proves nothing)."""
    import socket
    import xmlrpc.client

    try:
        uri = rosgraph.Master(NAME).lookupNode(name)
    except rosgraph.MasterError:
        return False
    old = socket.getdefaulttimeout()
    socket.setdefaulttimeout(2.0)
    try:
        xmlrpc.client.ServerProxy(uri).getPid(NAME)
        return True
    except OSError:
        return False
    finally:
        socket.setdefaulttimeout(old)


class TeachBagTest(unittest.TestCase):
    def test_played_teach_bag_becomes_a_route(self) -> None:
        from ltr2_cmr import bagio
        from ltr2_gtsam.route_db import Route
        from ltr2_sim.record import record

        route_path = Path(rospy.get_param("~route"))
        teach_bag = Path(rospy.get_param("~bag"))
        node = str(rospy.get_param("~node", "/ltr2_teach"))
        scenario = str(rospy.get_param("~scenario", "smoke"))
        seed = int(rospy.get_param("~seed", 7))
        length_m = float(rospy.get_param("~length_m", 15.0))
        selection = str(rospy.get_param("~selection", "adaptive"))
        build_timeout = float(rospy.get_param("~build_timeout_s", 240.0))
        max_missing = int(rospy.get_param("~max_missing_frames", 2))
        lidar_topic = "/rslidar_points"
        t_start = time.time()

        status = StatusLog(rosgraph.names.ns_join(node, "status"))
        tmp = Path(tempfile.mkdtemp(prefix="ltr2_teach_bag_"))
        try:
            # 1. the simulated teach drive, recorded with the pure API
            src = tmp / "teach_src.bag"
            summary = record(scenario, seed, src, "teach", length_m, progress=False)
            t_rec = time.time()
            with bagio.Bag(src) as b:
                played_stamps = b.header_stamps(lidar_topic)
            n_played = len(played_stamps)
            self.assertEqual(n_played, summary.counts[lidar_topic])
            rospy.loginfo("recorded %s: %d LiDAR frames, %.1f m driven, %.1f s of drive, in %.0f s",
                          src.name, n_played, summary.distance_m, summary.sim_seconds, t_rec - t_start)

            # 2. play it into the recording teach node
            wait_for(lambda: status.last.get("state") in ("recording", "failed"), 120.0,
                     f"{node} to report state recording")
            self.assertEqual(status.last["state"], "recording", status.last)
            play = subprocess.run(["rosbag", "play", "--quiet", "--wait-for-subscribers", "--delay", "1.0",
                                   str(src)], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                                  timeout=summary.sim_seconds + 120.0)
            self.assertEqual(play.returncode, 0, play.stderr[-2000:])
            t_play = time.time()

            # 3. idle finish, build
            wait_for(lambda: status.last.get("state") in ("done", "failed"), build_timeout,
                     f"{node} to build the route (states so far: {status.states()})")
            t_done = time.time()
            final = status.last
            self.assertEqual(final["state"], "done", final)
            self.assertEqual(status.states()[-3:], ["recording", "building", "done"], status.states())

            # 4. the route
            with Route.open(route_path, require_complete=True) as route:
                info = route.info()
                meta = route.metadata
                frames = route.frame_indices.copy()
                node_ids = route.node_ids.copy()
                odo_t, _ = route.odometry()
                odo_t = odo_t.copy()
                scans = [route.scan(int(nid)) for nid in route.node_ids]
            self.assertTrue(info["complete"])
            self.assertGreaterEqual(info["nodes"], 2)
            self.assertLess(abs(info["length_m"] - length_m), 0.25 * length_m,
                            f"nodes' length {info['length_m']:.2f} m vs the driven {length_m} m")
            with bagio.Bag(teach_bag) as b:
                recorded_stamps = b.header_stamps(lidar_topic)
            n_rec = len(recorded_stamps)
            self.assertEqual(info["odometry_samples"], n_rec, "one odometry sample per recorded LiDAR frame")
            missing = n_played - n_rec
            self.assertTrue(0 <= missing <= max_missing,
                            f"recorded {n_rec} of {n_played} played LiDAR frames (tolerance {max_missing})")
            np.testing.assert_allclose(recorded_stamps, played_stamps[missing:], rtol=0, atol=1e-6,
                                       err_msg="recorded LiDAR frames differ from the played ones")
            np.testing.assert_allclose(odo_t, recorded_stamps, rtol=0, atol=1e-6)
            self.assertEqual(meta["source_bag"], str(teach_bag.resolve()))
            self.assertEqual(meta["selection_method"], selection)
            self.assertEqual(meta["odometry_source"], "topic:/odom")
            self.assertEqual(meta["summary"]["selection_report"]["selection"], selection)
            self.assertEqual(int(frames[0]), 0)
            self.assertEqual(int(frames[-1]), n_rec - 1)
            for nid, scan in zip(node_ids, scans, strict=True):
                self.assertIsNotNone(scan, f"node {nid} has no scan")
                self.assertGreater(scan.n_points, 1000, f"node {nid}: {scan.n_points} points")
            self.assertEqual(final["nodes"], info["nodes"])
            self.assertAlmostEqual(final["length_m"], info["length_m"], places=3)
            self.assertEqual(final["route"], os.path.abspath(route_path))
            self.assertEqual(final["lidar_frames"], n_rec)

            # the node exits after the build (exit_on_done) and leaves a closed bag
            wait_for(lambda: not node_alive(node), 30.0, f"{node} to exit after the build")
            self.assertFalse(teach_bag.with_name(teach_bag.name + ".active").exists())
            rospy.loginfo(
                "teach_bag: route %d nodes, %.2f m along the nodes (%.2f m odometry), %.2f MB, %d/%d LiDAR "
                "frames recorded; sim record %.0f s, playback %.0f s, finish+build %.0f s (node: %s), total %.0f s",
                info["nodes"], info["length_m"], info["odometry_length_m"], info["storage_mb"], n_rec, n_played,
                t_rec - t_start, t_play - t_rec, t_done - t_play, final["message"], time.time() - t_start,
            )
            teach_bag.unlink()  # 100+ MB; the route stays for inspection
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    os.chdir(ROOT)
    rospy.init_node(NAME)
    rostest.rosrun("ltr2", NAME, TeachBagTest, sys.argv)
