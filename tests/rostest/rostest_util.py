"""Shared by the rostest checkers (imported with their own directory on ``sys.path``)."""

from __future__ import annotations

import time


def wait_wall(pred, timeout: float, what: str, poll_s: float = 0.1) -> None:
    """Wait in wall time until ``pred()``; fail with ``what`` on timeout or ROS shutdown."""
    import rospy

    deadline = time.time() + timeout
    while not pred():
        if rospy.is_shutdown():
            raise AssertionError(f"shut down while waiting for {what}")
        if time.time() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll_s)
