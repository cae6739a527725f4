"""The rviz config parses and shows what docs/simulator.md promises (clouds, robot, path)."""

from pathlib import Path

import yaml

RVIZ = Path(__file__).resolve().parents[1] / "config" / "rviz" / "ltr2.rviz"


def _displays(node):
    for d in node.get("Displays", []):
        yield d
        yield from _displays(d)


def test_rviz_config_shows_clouds_robot_and_path():
    cfg = yaml.safe_load(RVIZ.read_text())
    vm = cfg["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "world"
    topics = {d.get("Topic"): d["Class"] for d in _displays(vm) if d.get("Enabled", True)}
    assert topics["/rslidar_points"] == "rviz/PointCloud2"
    assert topics["/radar_enhanced_pcl2"] == "rviz/PointCloud2"
    assert topics["/sim/path"] == "rviz/Path"
    assert topics["/ground_truth/odom"] == "rviz/Odometry"
    assert any(d["Class"] == "rviz/TF" for d in _displays(vm))
