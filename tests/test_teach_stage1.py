"""Stage 1's registration test (``ltr2_ros.teach.Stage1Context``) without a bag: the prior it
hands the method is the truth moved by ``stage1_prior``, with that prior's own error as
``prior_sigma_m``, and the pass/fail verdict follows the method's error against the truth."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from ltr2_cmr import bagio
from ltr2_core.se3 import from_xyz_yaw
from ltr2_ros.teach import Stage1Context, TeachConfig


class RecordingMethod:
    """Returns the prior moved by ``offset_m`` forward, and records what it was given."""

    def __init__(self, offset_m: float) -> None:
        self.offset_m = offset_m
        self.calls: list[tuple[np.ndarray, float | None]] = []

    def prepare_target(self, frame):
        return ("target", frame)

    def register(self, target, radar, prior, prior_sigma_m=None):
        self.calls.append((prior.copy(), prior_sigma_m))
        return SimpleNamespace(success=True, T_l_r=prior @ from_xyz_yaw(self.offset_m, 0.0, 0.0, 0.0))


def _context(method, monkeypatch, sigma_t_m: float) -> Stage1Context:
    cfg = TeachConfig.model_validate({"stage1_prior": {"sigma_t_m": sigma_t_m, "sigma_yaw_deg": 0.0}})
    poses = [from_xyz_yaw(float(x), 0.0, 0.0, 0.0) for x in range(3)]
    track = SimpleNamespace(stamps=np.array([0.0, 1.0, 2.0]), T_route_lidar=poses,
                            pose_at=lambda t: (from_xyz_yaw(float(t), 0.0, 0.0, 0.0),))
    monkeypatch.setattr(bagio, "radar_at", lambda *a, **k: "radar")
    ctx = Stage1Context(bag=None, sensors=SimpleNamespace(lidar=None, radar=None), cfg=cfg, track=track,
                        radar_stamps=np.array([0.0, 1.0, 2.0]), T_lidar_radar=np.eye(4), method=method,
                        lidar_topic="/l", radar_topic="/r")
    monkeypatch.setattr(ctx, "lidar_frame", lambda i: f"lidar{i}")
    return ctx


def test_stage1_hands_its_prior_error_to_the_method(monkeypatch):
    method = RecordingMethod(offset_m=0.0)
    ctx = _context(method, monkeypatch, sigma_t_m=0.1)
    assert ctx._test(0, 1)
    prior, sigma = method.calls[0]
    assert sigma == pytest.approx(0.1)
    # truth: radar 1 (at x = 1) seen from LiDAR frame 0 (at x = 0), moved by N(0, 0.1) per axis
    assert np.linalg.norm(prior[:2, 3] - [1.0, 0.0]) < 0.5
    assert ctx.tests == 1


def test_exact_prior_is_handed_a_millimetre_not_zero(monkeypatch):
    method = RecordingMethod(offset_m=0.0)
    ctx = _context(method, monkeypatch, sigma_t_m=0.0)
    assert ctx._test(0, 2)
    prior, sigma = method.calls[0]
    np.testing.assert_allclose(prior[:2, 3], [2.0, 0.0], atol=1e-12)
    assert sigma == pytest.approx(1e-3)


def test_a_registration_beyond_the_error_bound_fails(monkeypatch):
    method = RecordingMethod(offset_m=0.5)  # stage1_max_error_m is 0.3 by default
    ctx = _context(method, monkeypatch, sigma_t_m=0.0)
    assert not ctx._test(0, 1)
    method.offset_m = 0.2
    assert ctx._test(0, 1)
