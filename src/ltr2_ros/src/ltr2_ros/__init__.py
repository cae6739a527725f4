"""LTR2 ROS integration."""
