#!/usr/bin/env python3
"""rostest node: the simulated Scout follows /cmd_vel and its watchdog stops it.

Run by ``sim_cmd_vel.test`` against ``launch/sim.launch driver:=cmd_vel``. All times are
ROS (sim) time. Tolerances come from the base's own config (``~base_config``, default
config/sensors/scout2.yaml): slip fractions, odometry noise, acceleration limits and
``cmd_timeout_s``.

1. Before any command the base stands still.
2. A constant command (``~v``, ``~w``; 0.5 m/s, 0.2 rad/s) for ``~drive_s`` sim seconds at
   ``~cmd_rate_hz``: the base ramps up no faster than its acceleration limit, and once it
   has settled /odom's twist (linear.x, angular.z) follows the command within the slip
   tolerances, in the mean and sample by sample; /ground_truth/odom's twist is the command
   less the configured slip fractions (within the yaw slip's noise).
3. Commands stop: the base keeps going while the last command is younger than
   cmd_timeout_s, and has stopped (and stays stopped) by cmd_timeout_s plus the time its
   deceleration limit needs, plus a small margin.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import unittest

import numpy as np
import rospy
import rostest
import yaml
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry

NAME = "sim_cmd_vel_check"
HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_BASE_CONFIG = os.path.join(HERE, "..", "..", "config", "sensors", "scout2.yaml")
sys.path.insert(0, HERE)
from rostest_util import wait_wall  # noqa: E402


class OdomLog:
    def __init__(self, topic: str) -> None:
        self.lock = threading.Lock()
        self.rows: list[tuple[float, float, float]] = []  # stamp, linear.x, angular.z
        self.sub = rospy.Subscriber(topic, Odometry, self._cb, queue_size=1000, tcp_nodelay=True)

    def _cb(self, msg: Odometry) -> None:
        with self.lock:
            self.rows.append(
                (msg.header.stamp.to_sec(), msg.twist.twist.linear.x, msg.twist.twist.angular.z)
            )

    def window(self, t0: float, t1: float) -> np.ndarray:
        with self.lock:
            a = np.array(self.rows, dtype=np.float64).reshape(-1, 3)
        return a[(a[:, 0] >= t0) & (a[:, 0] <= t1)]


def sleep_sim_until(t: float) -> None:
    while not rospy.is_shutdown() and rospy.get_time() < t:
        time.sleep(0.005)


class CmdVelTest(unittest.TestCase):
    def test_follows_cmd_vel_and_watchdog_stops(self) -> None:
        v_cmd = float(rospy.get_param("~v", 0.5))
        w_cmd = float(rospy.get_param("~w", 0.2))
        drive_s = float(rospy.get_param("~drive_s", 5.0))
        cmd_rate = float(rospy.get_param("~cmd_rate_hz", 20.0))
        startup_s = float(rospy.get_param("~startup_timeout_s", 120.0))
        with open(rospy.get_param("~base_config", DEFAULT_BASE_CONFIG)) as f:
            base = yaml.safe_load(f)
        a_lin = float(base["max_linear_accel_mps2"])
        a_ang = float(base["max_angular_accel_radps2"])
        timeout = float(base["cmd_timeout_s"])
        lin_noise = float(base["linear_noise_mps"])
        tol_v = v_cmd * float(base["linear_slip_fraction"]) + 3.0 * lin_noise + 0.02
        tol_w = abs(w_cmd) * (
            float(base["yaw_slip_fraction"]) + 3.0 * float(base["yaw_slip_noise"])
        ) + 0.01
        stopped_v = 3.0 * lin_noise + 0.01
        stopped_w = 0.02
        ramp_s = max(v_cmd / a_lin, abs(w_cmd) / a_ang)

        odom = OdomLog("/odom")
        truth = OdomLog("/ground_truth/odom")
        pub = rospy.Publisher("/cmd_vel", Twist, queue_size=10)
        wait_wall(lambda: rospy.get_time() > 0.0, startup_s, "/clock", poll_s=0.05)
        wait_wall(lambda: len(odom.window(0.0, 1e12)) > 0, startup_s, "/odom", poll_s=0.05)
        wait_wall(lambda: pub.get_num_connections() > 0, startup_s, "a /cmd_vel subscriber", poll_s=0.05)

        # 1. still before any command
        t = rospy.get_time()
        sleep_sim_until(t + 0.5)
        idle = odom.window(t, t + 0.5)
        self.assertGreater(len(idle), 10, "too few /odom samples at rest")
        self.assertLess(np.abs(idle[:, 1]).max(), stopped_v, f"moves without command: {idle}")
        self.assertLess(np.abs(idle[:, 2]).max(), stopped_w, f"turns without command: {idle}")

        # 2. constant command
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = v_cmd, w_cmd
        t_first = rospy.get_time()
        period = 1.0 / cmd_rate
        k = 0
        t_last = t_first
        while not rospy.is_shutdown() and t_last < t_first + drive_s:
            pub.publish(cmd)
            t_last = rospy.get_time()
            k += 1
            sleep_sim_until(t_first + k * period)
        self.assertFalse(rospy.is_shutdown())

        early = odom.window(t_first, t_first + 0.25)
        self.assertGreater(len(early), 3)
        self.assertLessEqual(
            early[:, 1].max(), a_lin * 0.25 + 0.02 + tol_v,
            f"accelerates faster than {a_lin} m/s^2: {early[:, :2]}",
        )
        steady = odom.window(t_first + ramp_s + 0.5, t_last)
        self.assertGreater(len(steady), 40 * (drive_s - ramp_s - 0.5), "too few /odom samples")
        err_v = steady[:, 1] - v_cmd
        err_w = steady[:, 2] - w_cmd
        rospy.loginfo(
            "steady /odom: v %.4f +- %.4f (cmd %.2f, tol %.3f), "
            "w %.4f +- %.4f (cmd %.2f, tol %.3f)",
            steady[:, 1].mean(), steady[:, 1].std(), v_cmd, tol_v,
            steady[:, 2].mean(), steady[:, 2].std(), w_cmd, tol_w,
        )
        self.assertLess(abs(err_v.mean()), tol_v, f"mean v {steady[:, 1].mean():.4f} vs {v_cmd}")
        self.assertLess(abs(err_w.mean()), tol_w, f"mean w {steady[:, 2].mean():.4f} vs {w_cmd}")
        self.assertGreaterEqual((np.abs(err_v) <= tol_v).mean(), 0.99, "v samples off command")
        self.assertGreaterEqual((np.abs(err_w) <= tol_w).mean(), 0.99, "w samples off command")
        # the true motion slips: forward speed and yaw rate a fraction below the wheels'
        gt = truth.window(t_first + ramp_s + 0.5, t_last)
        self.assertGreater(len(gt), 40 * (drive_s - ramp_s - 0.5), "too few ground-truth samples")
        v_true = v_cmd * (1.0 - float(base["linear_slip_fraction"]))
        w_true = w_cmd * (1.0 - float(base["yaw_slip_fraction"]))
        tol_w_true = abs(w_cmd) * 3.0 * float(base["yaw_slip_noise"]) + 0.005
        rospy.loginfo("ground truth: v %.4f (expect %.4f), w %.4f (expect %.4f +- %.4f)",
                      gt[:, 1].mean(), v_true, gt[:, 2].mean(), w_true, tol_w_true)
        self.assertLess(abs(gt[:, 1].mean() - v_true), lin_noise + 0.005)
        self.assertLess(abs(gt[:, 2].mean() - w_true), tol_w_true)

        # 3. watchdog: commands stop at t_last
        decel_s = max(v_cmd / a_lin, abs(w_cmd) / a_ang)
        deadline = t_last + timeout + decel_s + 0.3
        sleep_sim_until(deadline + 1.0)
        held = odom.window(t_last + 0.1, t_last + 0.8 * timeout)
        self.assertGreater(len(held), 3)
        self.assertGreater(
            held[:, 1].min(), v_cmd - tol_v,
            f"slowed down before cmd_timeout_s={timeout}: {held[:, :2]}",
        )
        after = odom.window(t_last, deadline + 1.0)
        still = (np.abs(after[:, 1]) < stopped_v) & (np.abs(after[:, 2]) < stopped_w)
        self.assertTrue(still.any(), f"never stopped after the last command: {after[-5:]}")
        t_stop = after[np.argmax(still), 0]
        rospy.loginfo(
            "watchdog: last command at %.3f, stopped %.3f s later (timeout %.2f s, limit %.2f s)",
            t_last, t_stop - t_last, timeout, deadline - t_last,
        )
        self.assertLessEqual(t_stop, deadline, f"stopped {t_stop - t_last:.3f} s after last cmd")
        self.assertTrue(still[after[:, 0] >= t_stop].all(), "moved again after stopping")


if __name__ == "__main__":
    rospy.init_node(NAME)
    rostest.rosrun("ltr2", NAME, CmdVelTest, sys.argv)
