"""LTR2's ground floor under every other package: atomic outputs, checks at the door, config I/O, the sensor
description, SE(3) helpers, the drivers' byte layouts and the accuracy metrics (no ROS, no simulator)."""
