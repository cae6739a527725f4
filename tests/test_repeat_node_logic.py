"""The repeat node's and the registration service's own logic, without a ROS master.

Pure parts (parameters, covariance, status, the odometry buffer, the server's request
handling, a route read from another thread) run everywhere; the message conversions and the
service client (with fake proxies) need rospy and the generated ``ltr2_ros/Register`` srv
(``catkin_make``; tests run under scripts/env.sh, which puts devel/ on the path) and are
marked ``ros``: they skip when the generated module is missing.
"""

from __future__ import annotations

import io
import math
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ltr2_cmr.registration.base import RegistrationResult
from ltr2_core.frames import RadarFrame
from ltr2_ros.cmr_server_node import RegistrationServer
from ltr2_ros.registration_client import NodeRef, NodeRefs, NodeTarget, matrix_from_row_major, matrix_to_row_major
from ltr2_ros.repeat_node import (
    OdomBuffer,
    RepeatNodeParams,
    flatten_overrides,
    node_state,
    pose_covariance_ros,
    status_dict,
)


def rot_z(a: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = t
    return T


# ----------------------------------------------------------------------------- parameters


def test_overrides_are_flattened_from_nested_dotted_or_yaml() -> None:
    assert flatten_overrides({}) == {}
    assert flatten_overrides("") == {}
    assert flatten_overrides("{}") == {}
    assert flatten_overrides({"tracking": {"speed_mps": 1.0}, "health.stale_sensor_s": 1}) == {
        "tracking.speed_mps": 1.0, "health.stale_sensor_s": 1}
    assert flatten_overrides("{tracking.speed_mps: 0.8, graph: {lag_s: 2}}") == {
        "tracking.speed_mps": 0.8, "graph.lag_s": 2}
    with pytest.raises(ValueError, match="mapping"):
        flatten_overrides("[1, 2]")


def test_bad_parameters_are_refused_with_their_name() -> None:
    assert RepeatNodeParams().tf_mode == "base_to_route"
    for kw, name in (({"tf_mode": "map"}, "tf_mode"), ({"registration": "grpc"}, "registration"),
                     ({"radar_form": "bin"}, "radar_form"), ({"extrinsics": "guess"}, "extrinsics"),
                     ({"service_timeout_s": 0.0}, "service_timeout_s")):
        with pytest.raises(ValueError, match=name):
            RepeatNodeParams(**kw)
    p = RepeatNodeParams(overrides={"tracking": {"speed_mps": 1.0}})
    assert p.overrides == {"tracking.speed_mps": 1.0}


# ----------------------------------------------------------------------------- covariance


def test_pose_covariance_is_rotated_into_the_route_frame_in_ros_order() -> None:
    # translation variances a, b, c along the sensor's own axes; sensor = base; yawed 90 deg
    C = np.diag([0.0, 0.0, 0.0, 0.04, 0.01, 0.09])  # GTSAM order: rx ry rz tx ty tz
    out = pose_covariance_ros(C, rot_z(math.pi / 2, (5.0, 1.0, 0.0)), np.eye(4))
    assert out.shape == (6, 6)
    np.testing.assert_allclose(np.diag(out)[:3], [0.01, 0.04, 0.09], atol=1e-12)  # x <- body y, y <- body x
    np.testing.assert_allclose(np.diag(out)[3:], 0.0, atol=1e-12)
    # a yaw variance at a sensor 1 m ahead of the base: the base moves sideways less... and the
    # rotation is the same; the base's lateral variance gains the lever arm: var_y = l^2 var_yaw
    C2 = np.zeros((6, 6))
    C2[2, 2] = 0.01
    T_bs = np.eye(4)
    T_bs[0, 3] = 1.0
    out2 = pose_covariance_ros(C2, T_bs, T_bs)  # base at the route origin, unrotated
    np.testing.assert_allclose(out2[5, 5], 0.01, atol=1e-12)
    np.testing.assert_allclose(out2[1, 1], 0.01 * 1.0, atol=1e-12)
    np.testing.assert_allclose(out2[0, 0], 0.0, atol=1e-12)
    assert np.allclose(out2, out2.T)
    assert np.all(np.linalg.eigvalsh(out2) >= -1e-12)


# ----------------------------------------------------------------------------- status


def _result(state: str = "ok", reason: str = "ok: score 0.60", cmd=(0.8, 0.1), pose=True):
    status = SimpleNamespace(state=state, reason=reason, may_drive=state in ("ok", "degraded"))
    return SimpleNamespace(
        status=status, stamp=1700000001.25, frame_index=7, registration_ok=True, registration_score=0.61234,
        correction_m=0.05, relocalized=False, switched=True, doppler_status="ok", speed_mps=float("nan"),
        message="", T_route_base=rot_z(0.5, (1.0, 2.0, 0.0)) if pose else None,
        command=SimpleNamespace(v=cmd[0], omega=cmd[1]) if cmd else None)


def test_status_json_fields_and_states() -> None:
    import json

    d = status_dict("ok", "ok: score 0.61", result=_result(), target_node=3, nodes=20, latency_ms=48.123,
                    frames=12, method="cmr", registration="inprocess", may_drive=True)
    assert json.loads(json.dumps(d, allow_nan=False)) == d  # strict JSON: NaN became null
    assert d["state"] == "ok" and d["target_node"] == 3 and d["nodes"] == 20 and d["may_drive"]
    assert d["score"] == 0.6123 and d["registration_ok"] and d["speed_mps"] is None
    assert d["pose"] == [1.0, 2.0, 0.5] and d["cmd"] == [0.8, 0.1] and d["latency_ms"] == 48.12
    bare = status_dict("failed", "route: not found")
    assert bare["state"] == "failed" and "pose" not in bare
    assert node_state(_result(), finished=False, fault="") == ("ok", "ok: score 0.60")
    assert node_state(_result("stopped", "stopped: route end"), finished=True, fault="")[0] == "done"
    assert node_state(_result(), finished=True, fault="fault: ValueError: x") == ("fault", "fault: ValueError: x")


# ----------------------------------------------------------------------------- odometry buffer


def test_odom_buffer_interpolates_and_refuses_to_extrapolate_far() -> None:
    buf = OdomBuffer(max_extrapolation_s=0.1)
    assert buf.at(0.0) is None
    for k in range(11):  # 1 m/s along x, 50 Hz... at 10 Hz here
        buf.add(0.1 * k, rot_z(0.0, (0.1 * k, 0.0, 0.0)))
    np.testing.assert_allclose(buf.at(0.55)[:3, 3], [0.55, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(buf.at(1.05)[:3, 3], [1.0, 0.0, 0.0], atol=1e-9)  # clamped to the newest
    assert buf.at(1.5) is None and buf.at(-0.5) is None
    buf.add(0.5, rot_z(0.0, (9.0, 0.0, 0.0)))  # out of order and not a restart: ignored
    np.testing.assert_allclose(buf.at(0.5)[:3, 3], [0.5, 0.0, 0.0], atol=1e-9)
    buf.add(-10.0, np.eye(4))  # time went back (a bag restarted): start over
    assert buf.at(0.5) is None
    np.testing.assert_allclose(buf.at(-10.0), np.eye(4))


# ----------------------------------------------------------------------------- node references


def test_node_refs_carry_the_index_and_the_client_target_needs_one() -> None:
    refs = NodeRefs(SimpleNamespace(stamps=np.array([10.0, 11.0, 12.5])))
    assert len(refs) == 3 and list(refs) == [0, 1, 2]
    assert refs[2] == NodeRef(2, 12.5)
    with pytest.raises(KeyError):
        refs[3]
    from ltr2_ros.registration_client import ServiceRegistration

    client = ServiceRegistration("/x/register", 1.0, proxy_factory=lambda name: None)
    t = client.prepare_target(refs[1])
    assert isinstance(t, NodeTarget) and t.ok and t.node_index == 1 and t.stamp == 11.0
    bad = client.prepare_target(SimpleNamespace(stamp=1.0, points=np.zeros((5, 3))))
    assert not bad.ok and "node index" in bad.error


def test_matrix_row_major_round_trip_and_validation() -> None:
    T = rot_z(0.3, (1.0, -2.0, 0.5))
    v = matrix_to_row_major(T)
    assert len(v) == 16 and v[3] == 1.0 and v[7] == -2.0
    np.testing.assert_array_equal(matrix_from_row_major(v), T)
    for bad in ([0.0] * 15, [float("nan")] + [0.0] * 15, ["a"] * 16):
        with pytest.raises(ValueError):
            matrix_from_row_major(bad)


# ----------------------------------------------------------------------------- the server's logic


class FakeMethod:
    """Registers by moving the prior 10 cm along x; counts target preparations."""

    name = "fake"

    def __init__(self, fail: bool = False, raise_in_register: bool = False) -> None:
        self.prepared: list[float] = []
        self.sigmas: list[float | None] = []  # the prior_sigma_m of every registration
        self.fail = fail
        self.raise_in_register = raise_in_register

    def prepare_target(self, frame):
        self.prepared.append(frame.stamp)
        return ("target", frame.stamp)

    def register(self, target, radar, prior, prior_sigma_m=None):
        self.sigmas.append(prior_sigma_m)
        if self.raise_in_register:
            raise RuntimeError("boom")
        T = np.asarray(prior, float) @ rot_z(0.0, (0.1, 0.0, 0.0))
        return RegistrationResult(T_l_r=T, score=0.7, success=not self.fail, fitness=0.9,
                                  message="fake: rejected" if self.fail else "fake: ok",
                                  T_start=np.asarray(prior, float).copy())


class FakeScan:
    shape = (32, 675)  # the projector's (teach.scan_to_frame checks it)

    def to_points(self):
        return np.ones((10, 3)), np.zeros(10), np.zeros(10, dtype=int)


def fake_route(k: int = 5) -> SimpleNamespace:
    return SimpleNamespace(poses=np.stack([rot_z(0.0, (float(i), 0.0, 0.0)) for i in range(k)]),
                           node_ids=np.arange(100, 100 + k), stamps=np.arange(k, dtype=float) + 50.0,
                           scan=lambda node_id: FakeScan())


def fake_cloud(n: int = 30):
    """A duck-typed PointCloud2 with the service's fields (what radar_cloud_msg writes)."""
    arr = np.zeros(n, dtype=[(f, "<f4") for f in ("x", "y", "z", "doppler", "power_db")])
    arr["x"] = np.linspace(2.0, 20.0, n)
    arr["y"] = np.linspace(-3.0, 3.0, n)
    arr["power_db"] = 20.0
    fields = [SimpleNamespace(name=f, offset=4 * i, datatype=7, count=1)
              for i, f in enumerate(("x", "y", "z", "doppler", "power_db"))]
    hdr = SimpleNamespace(stamp=SimpleNamespace(secs=5, nsecs=0), frame_id="oculii")
    return SimpleNamespace(header=hdr, height=1, width=n, fields=fields, is_bigendian=False, point_step=20,
                           row_step=20 * n, data=arr.tobytes(), is_dense=True)


def _req(node: int = 1, prior=None, cloud=None, prior_sigma_m: float = 0.0):
    return SimpleNamespace(radar=fake_cloud() if cloud is None else cloud, node=node,
                           T_l_r_prior=matrix_to_row_major(np.eye(4) if prior is None else prior),
                           prior_sigma_m=prior_sigma_m)


def _resp():
    return SimpleNamespace(success=None, T_l_r=None, score=None, fitness=None, time_ms=None, message=None)


def test_server_registers_and_caches_the_node_target() -> None:
    method = FakeMethod()
    server = RegistrationServer(fake_route(), method, cache_nodes=4, prefetch_nodes=0)
    prior = rot_z(0.1, (0.5, 0.2, 0.0))
    r = server.serve(_req(2, prior), _resp())
    assert r.success, r.message
    np.testing.assert_allclose(np.reshape(r.T_l_r, (4, 4)), prior @ rot_z(0.0, (0.1, 0.0, 0.0)))
    assert r.score == pytest.approx(0.7) and r.fitness == pytest.approx(0.9) and r.time_ms >= 0.0
    server.serve(_req(2, prior), _resp())
    assert method.prepared == [52.0]  # prepared once, then cached
    rejected = RegistrationServer(fake_route(), FakeMethod(fail=True)).serve(_req(1), _resp())
    assert not rejected.success and rejected.message == "fake: rejected"
    server.serve(_req(2, prior, prior_sigma_m=0.05), _resp())
    # 0 (and a request of an older client, without the field) is the server's default: None
    server.serve(SimpleNamespace(radar=fake_cloud(), node=2, T_l_r_prior=matrix_to_row_major(prior)), _resp())
    assert method.sigmas == [None, None, pytest.approx(0.05), None]


@pytest.mark.parametrize(("req", "why"), [
    (_req(5), "node 5 out of range: the route has 5 nodes"),
    (_req(-1), "out of range"),
    (_req(1, cloud=SimpleNamespace(width=0, height=1)), "empty radar cloud"),
    (SimpleNamespace(radar=fake_cloud(), node=1, T_l_r_prior=[0.0] * 15), "16 finite numbers"),
    (SimpleNamespace(radar=fake_cloud(), node=1, T_l_r_prior=[float("nan")] * 16), "16 finite numbers"),
    (_req(1, prior=np.diag([2.0, 1.0, 1.0, 1.0])), "not rigid"),
    (_req(1, prior_sigma_m=-0.1), "prior_sigma_m must be positive (0: the server's default), got -0.1"),
    (_req(1, prior_sigma_m=float("nan")), "prior_sigma_m must be positive"),
])
def test_server_answers_bad_requests_with_a_message(req, why) -> None:
    r = RegistrationServer(fake_route(), FakeMethod()).serve(req, _resp())
    assert r.success is False and why in r.message
    assert len(r.T_l_r) == 16 and np.all(np.isfinite(r.T_l_r))


def test_server_reports_a_malformed_cloud_an_exception_and_a_failed_start() -> None:
    cloud = fake_cloud()
    cloud.fields = cloud.fields[:3]  # no doppler / power_db
    r = RegistrationServer(fake_route(), FakeMethod()).serve(_req(1, cloud=cloud), _resp())
    assert not r.success and r.message.startswith("bad radar cloud") and "doppler" in r.message
    r = RegistrationServer(fake_route(), FakeMethod(raise_in_register=True)).serve(_req(1), _resp())
    assert not r.success and r.message == "internal error: RuntimeError: boom"
    r = RegistrationServer(None, None, error="RouteError: x.db: route file not found").serve(_req(1), _resp())
    assert not r.success and r.message == "server not ready: RouteError: x.db: route file not found"


def test_server_prefetches_the_next_nodes_in_the_background() -> None:
    method = FakeMethod()
    server = RegistrationServer(fake_route(6), method, cache_nodes=6, prefetch_nodes=2)
    try:
        assert server.serve(_req(1), _resp()).success
        deadline = time.monotonic() + 5.0
        while len(method.prepared) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sorted(method.prepared) == [51.0, 52.0, 53.0]
    finally:
        server.shutdown()


# ----------------------------------------------------------------------------- route in threads


def test_a_route_opened_in_one_thread_is_read_in_another(tmp_path, tiny_route) -> None:
    """A ROS node opens the route in its main thread and reads scans in callbacks (sqlite3's
    check_same_thread used to make that a misleading 'route file is damaged')."""
    from ltr2_gtsam.route_db import Route

    path = tmp_path / "r.db"
    tiny_route(path)
    route = Route.open(path, require_complete=True)
    out: dict = {}

    def read() -> None:
        try:
            out["n"] = route.scan(1).n_points
            out["odo"] = len(route.odometry()[0])
        except Exception as exc:  # noqa: BLE001
            out["exc"] = exc

    th = threading.Thread(target=read)
    th.start()
    th.join()
    route.close()
    assert "exc" not in out, out.get("exc")
    assert out == {"n": 2, "odo": 2}


# ----------------------------------------------------------------------------- ROS messages


ros = pytest.mark.ros


def _srv():
    pytest.importorskip("rospy")
    return pytest.importorskip("ltr2_ros.srv", reason="ltr2_ros/Register not generated (run catkin_make)")


def _roundtrip(msg):
    buf = io.BytesIO()
    msg.serialize(buf)
    out = type(msg)()
    out.deserialize(buf.getvalue())
    return out


@ros
def test_register_srv_classes_and_radar_cloud_round_trip() -> None:
    srv = _srv()
    from ltr2_ros.registration_client import RADAR_FIELDS, radar_cloud_msg, radar_frame_from_cloud

    assert srv.Register._request_class is srv.RegisterRequest
    assert srv.RegisterRequest.__slots__ == ["radar", "node", "T_l_r_prior", "prior_sigma_m"]
    assert srv.RegisterResponse.__slots__ == ["success", "T_l_r", "score", "fitness", "time_ms", "message", "T_start"]
    rng = np.random.default_rng(0)
    frame = RadarFrame(stamp=1700000012.345678, points=rng.normal(0, 10, (40, 3)), doppler=rng.normal(0, 1, 40),
                       power_db=rng.uniform(5, 30, 40))
    req = srv.RegisterRequest(radar=radar_cloud_msg(frame), node=3, T_l_r_prior=matrix_to_row_major(rot_z(0.2)),
                              prior_sigma_m=0.05)
    got = _roundtrip(req)  # the wire format
    cloud = got.radar
    assert [f.name for f in cloud.fields] == list(RADAR_FIELDS) and cloud.point_step == 20
    assert cloud.width == 40 and cloud.height == 1 and cloud.header.frame_id == "oculii"
    assert abs(cloud.header.stamp.to_sec() - frame.stamp) < 1e-6
    back = radar_frame_from_cloud(cloud)
    np.testing.assert_allclose(back.points, frame.points, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(back.doppler, frame.doppler, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(back.power_db, frame.power_db, rtol=1e-6)
    assert got.node == 3 and got.prior_sigma_m == pytest.approx(0.05)
    np.testing.assert_allclose(matrix_from_row_major(got.T_l_r_prior), rot_z(0.2))
    empty = radar_frame_from_cloud(_roundtrip(radar_cloud_msg(RadarFrame(0.0, np.zeros((0, 3)), np.zeros(0),
                                                                          np.zeros(0)))))
    assert len(empty) == 0


def _client(proxy, timeout_s: float = 1.0):
    srv = _srv()
    from ltr2_ros.registration_client import ServiceRegistration

    made: list[int] = []

    def factory(name: str):
        made.append(1)
        return proxy

    client = ServiceRegistration("/ltr2/cmr_server/register", timeout_s, name="cmr", proxy_factory=factory,
                                 request_factory=srv.RegisterRequest)
    return client, made, srv


def _frame(n: int = 30) -> RadarFrame:
    rng = np.random.default_rng(1)
    return RadarFrame(stamp=10.0, points=rng.normal(0, 5, (n, 3)), doppler=np.zeros(n), power_db=np.full(n, 20.0))


@ros
def test_service_client_end_to_end_through_the_server_logic() -> None:
    srv = _srv()
    method = FakeMethod()
    server = RegistrationServer(fake_route(), method, prefetch_nodes=0)

    def proxy(req):  # what rospy would do: serialize, serve, serialize back
        return _roundtrip(server.serve(_roundtrip(req), srv.RegisterResponse()))

    client, made, _ = _client(proxy)
    prior = rot_z(0.05, (0.3, 0.1, 0.0))
    res = client.register(client.prepare_target(NodeRef(2, 52.0)), _frame(), prior)
    assert res.success and res.message == "fake: ok" and res.method == "cmr"
    np.testing.assert_allclose(res.T_l_r, prior @ rot_z(0.0, (0.1, 0.0, 0.0)), atol=1e-12)
    assert res.score == pytest.approx(0.7) and res.time_ms > 0.0
    assert res.correction_m == pytest.approx(0.1)
    np.testing.assert_allclose(res.T_start, prior, atol=1e-12)  # the method's start travels back (recorded)
    bad = client.register(client.prepare_target(NodeRef(9)), _frame(), prior)
    assert not bad.success and "out of range" in bad.message
    np.testing.assert_allclose(bad.T_l_r, prior)
    assert bad.T_start is None  # the method never ran
    assert len(made) == 1  # one persistent proxy for all the calls
    # the tracking prior's sigma reaches the server's method; None travels as 0, the default
    assert client.register(client.prepare_target(NodeRef(2)), _frame(), prior, prior_sigma_m=0.05).success
    assert method.sigmas == [None, pytest.approx(0.05)]
    refused = client.register(client.prepare_target(NodeRef(2)), _frame(), prior, prior_sigma_m=0.0)
    assert not refused.success and "prior_sigma_m must be a positive number of metres, got 0.0" in refused.message
    assert len(method.sigmas) == 2  # refused before it was sent


@ros
def test_service_client_failures_are_results_not_exceptions() -> None:
    srv = _srv()
    import rospy

    prior = rot_z(0.1, (0.2, 0.0, 0.0))
    target = NodeTarget("cmr", 1)

    def raises(req):
        raise rospy.ServiceException("service [/ltr2/cmr_server/register] unavailable")

    client, made, _ = _client(raises)
    for _ in range(2):
        r = client.register(target, _frame(), prior)
        assert not r.success and "service call failed: ServiceException" in r.message and "unavailable" in r.message
        np.testing.assert_array_equal(r.T_l_r, prior)
    assert len(made) == 2  # the failed proxy was dropped and rebuilt
    assert client.failures == 2

    def slow(req):
        time.sleep(2.0)
        return srv.RegisterResponse(success=True, T_l_r=matrix_to_row_major(np.eye(4)))

    client, _, _ = _client(slow, timeout_s=0.2)
    t0 = time.monotonic()
    r = client.register(target, _frame(), prior)
    assert time.monotonic() - t0 < 1.0
    assert not r.success and "no answer within 0.2 s" in r.message

    def nan_answer(req):
        return srv.RegisterResponse(success=True, T_l_r=[float("nan")] * 16, score=0.9)

    r = _client(nan_answer)[0].register(target, _frame(), prior)
    assert not r.success and "bad answer" in r.message and np.all(np.isfinite(r.T_l_r))

    def skewed(req):
        return srv.RegisterResponse(success=True, T_l_r=matrix_to_row_major(np.diag([2.0, 1.0, 1.0, 1.0])))

    r = _client(skewed)[0].register(target, _frame(), prior)
    assert not r.success and "not rigid" in r.message

    calls: list[int] = []
    client, _, _ = _client(lambda req: calls.append(1))
    r = client.register(target, _frame(), np.full((4, 4), np.nan))
    assert not r.success and "prior" in r.message and not calls  # refused before any call
    np.testing.assert_array_equal(r.T_l_r, np.eye(4))
    r = client.register(SimpleNamespace(stamp=1.0), _frame(), prior)
    assert not r.success and "node index" in r.message and not calls


@ros
def test_pose_tf_path_and_graph_messages() -> None:
    pytest.importorskip("rospy")
    pytest.importorskip("tf2_msgs.msg")
    pytest.importorskip("visualization_msgs.msg")
    import rospy

    from ltr2_ros.repeat_node import graph_markers, odometry_msg, teach_path_msg, tf_message, transform_matrix

    T = rot_z(0.7, (3.0, -1.0, 0.2))
    stamp = rospy.Time(1700000000, 500)
    cov = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    od = _roundtrip(odometry_msg(T, stamp, "route", "base_link", cov, 1.1))
    assert od.header.frame_id == "route" and od.child_frame_id == "base_link" and od.header.stamp == stamp
    assert od.pose.pose.position.x == pytest.approx(3.0) and od.twist.twist.linear.x == pytest.approx(1.1)
    np.testing.assert_allclose(np.reshape(od.pose.covariance, (6, 6)), cov)
    assert np.all(np.asarray(odometry_msg(T, stamp, "route", "base_link").pose.covariance) == 0.0)

    inv = tf_message("base_to_route", T, stamp, "route", "base_link", "odom").transforms[0]
    assert (inv.header.frame_id, inv.child_frame_id) == ("base_link", "route")
    np.testing.assert_allclose(transform_matrix(inv), np.linalg.inv(T), atol=1e-12)
    lit = tf_message("route_to_base", T, stamp, "route", "base_link", "odom").transforms[0]
    assert (lit.header.frame_id, lit.child_frame_id) == ("route", "base_link")
    np.testing.assert_allclose(transform_matrix(lit), T, atol=1e-12)
    T_ob = rot_z(0.2, (1.0, 0.5, 0.0))
    ro = tf_message("route_to_odom", T, stamp, "route", "base_link", "odom", T_ob).transforms[0]
    assert (ro.header.frame_id, ro.child_frame_id) == ("route", "odom")
    np.testing.assert_allclose(transform_matrix(ro) @ T_ob, T, atol=1e-12)  # T_route_odom T_odom_base
    assert tf_message("route_to_odom", T, stamp, "route", "base_link", "odom", None) is None
    assert tf_message("none", T, stamp, "route", "base_link", "odom") is None

    poses = np.stack([rot_z(0.0, (float(i), 0.5 * i, 0.0)) for i in range(4)])
    path = _roundtrip(teach_path_msg(poses, "route"))
    assert path.header.frame_id == "route" and len(path.poses) == 4 and path.header.stamp.to_sec() == 0.0
    assert path.poses[3].pose.position.y == pytest.approx(1.5)
    g = _roundtrip(graph_markers(poses, "route"))
    assert [m.id for m in g.markers] == [0, 1] and all(len(m.points) == 4 for m in g.markers)
    assert g.markers[0].type == g.markers[0].SPHERE_LIST and g.markers[1].type == g.markers[1].LINE_STRIP
    assert all(m.header.frame_id == "route" for m in g.markers)


# ----------------------------------------------------------------------------- recording the run


def _frame_result(k: int, registered: bool = True):
    from ltr2_ros.repeat import FrameResult

    T = rot_z(0.01 * k, (0.1 * k, 0.0, 0.0))
    return FrameResult(stamp=10.0 + 0.07 * k, frame_index=k, status=SimpleNamespace(state="ok", reason="ok"),
                       command=None, T_route_base=T, T_route_radar=T, target_node=1, registration_ok=registered,
                       registration_score=0.6, T_node_radar_prior=T, T_node_radar_registered=T if registered else None,
                       registration_node=1 if registered else -1, T_node_radar_start=T if registered else None)


class _Logs:
    def __init__(self) -> None:
        self.errors: list[str] = []
        self.infos: list[str] = []

    def recording(self, path, **kw):
        from ltr2_ros.repeat_node import RunRecording

        kw.setdefault("background", False)
        return RunRecording(path, log_error=self.errors.append, log_info=self.infos.append, **kw)


def test_the_node_records_its_run_into_the_route(tmp_path, tiny_route) -> None:
    from ltr2_gtsam.route_db import Route

    path = tmp_path / "r.db"
    tiny_route(path)
    logs = _Logs()
    rec = logs.recording(path, commit_every=3)
    rec.prepare()
    assert rec.arm({"kind": "node", "checkpoint": {"source": "shipped"}}) and rec.active and rec.run_id is None
    for k in range(7):
        rec.frame(_frame(), _frame_result(k, registered=k != 3))
    rec.finish({"end": "route end"})
    rec.frame(_frame(), _frame_result(8))  # after the end: nothing more is recorded
    assert not rec.active and rec.finished and not logs.errors
    with Route.open(path) as route:
        (run,) = route.runs()
        frames = route.run_frames(run["id"])
        radar = route.run_radar(run["id"], [0])
    assert run["complete"] and run["frames"] == 7 and run["meta"]["checkpoint"] == {"source": "shipped"}
    assert run["summary"] == {"end": "route end", "frames_recorded": 7}
    assert frames.success.tolist() == [True, True, True, False, True, True, True]
    assert frames.reg_node[3] == -1 and np.isnan(frames.poses["start"][3]).all()
    np.testing.assert_allclose(frames.poses["T_l_r"][5], _frame_result(5).T_node_radar_registered)
    assert radar[0].shape == (30, 5)


def test_a_recording_failure_is_logged_once_and_turns_recording_off(tmp_path, tiny_route) -> None:
    """Disk full mid-run: the frame callback never raises, the robot goes on, recording stops."""
    from ltr2_gtsam.route_db import Route, RouteError

    path = tmp_path / "r.db"
    tiny_route(path)
    logs = _Logs()
    rec = logs.recording(path, commit_every=2)
    assert rec.arm({"kind": "node"})
    rec.frame(_frame(), _frame_result(0))
    rec.frame(_frame(), _frame_result(1))  # committed

    def full(**kw):
        raise RouteError(f"{path}: run 1: writing frames failed (database or disk is full)")

    rec.recorder.add_frame = full
    for k in range(2, 6):
        rec.frame(_frame(), _frame_result(k))  # must not raise
    rec.finish({"end": "shutdown"})  # nothing to finish: already off
    assert not rec.active and not rec.finished
    assert len(logs.errors) == 1 and "disk is full" in logs.errors[0] and "recording is off" in logs.errors[0]
    with Route.open(path) as route:
        (run,) = route.runs()
    assert run["frames"] == 2 and not run["complete"]  # the committed frames stay, the run incomplete


def test_a_route_that_cannot_be_recorded_into_still_repeats(tmp_path, monkeypatch, tiny_route) -> None:
    import ltr2_gtsam.route_db as route_db
    from ltr2_gtsam.route_db import RouteError

    logs = _Logs()
    rec = logs.recording(tmp_path / "missing.db")
    with pytest.raises(RouteError, match="not found"):
        rec.prepare()  # not there yet: the node waits for it (~wait_for_route_s)
    path = tmp_path / "r.db"
    tiny_route(path)

    def read_only(p):
        raise RouteError(f"{p}: cannot add the run tables (attempt to write a readonly database)")

    monkeypatch.setattr(route_db, "prepare_run_tables", read_only)
    rec = logs.recording(path)
    rec.prepare()  # does not raise: the node opens the route for reading all the same
    assert not rec.arm({"kind": "node"}) and not rec.active
    assert len(logs.errors) == 1 and "readonly" in logs.errors[0]

    def no_run(*a, **kw):
        raise RouteError(f"{path}: cannot add a run (disk I/O error)")

    monkeypatch.setattr(route_db.RunRecorder, "start", no_run)
    for background in (False, True):
        rec = logs.recording(path, background=background)
        assert rec.arm({})
        for _ in range(3):
            rec.frame(_frame(), _frame_result(0))
            time.sleep(0.05)
        rec.finish({})
        assert not rec.active and "disk I/O error" in logs.errors[-1]
    off = logs.recording(path, enabled=False)
    off.prepare()
    assert not off.arm({}) and "~record: false" in logs.infos[-1]
    assert len(logs.errors) == 3


def test_no_frame_no_run_and_the_first_frames_wait_for_a_slow_start(tmp_path, monkeypatch, tiny_route) -> None:
    """A node started and stopped without driving leaves no (empty) run; frames that come
    while the run is being added in the background are recorded in order once it is."""
    import ltr2_gtsam.route_db as route_db
    from ltr2_gtsam.route_db import Route

    path = tiny_route(tmp_path / "r.db")
    logs = _Logs()
    idle = logs.recording(path)
    assert idle.arm({"kind": "node"})
    idle.finish({"end": "shutdown"})
    with Route.open(path) as route:
        assert route.runs() == []
    gate = threading.Event()
    real_start = route_db.RunRecorder.start

    def slow_start(*a, **kw):
        gate.wait(5.0)
        return real_start(*a, **kw)

    monkeypatch.setattr(route_db.RunRecorder, "start", slow_start)
    rec = logs.recording(path, background=True)
    assert rec.arm({"kind": "node"})
    for k in range(4):
        rec.frame(_frame(), _frame_result(k))  # returns at once: the start waits on the gate
    assert rec.recorder is None and len(rec._pending) == 4
    gate.set()
    rec._starter.join(5.0)
    rec.frame(_frame(), _frame_result(4))
    rec.finish({"end": "route end"})
    assert rec.finished and not logs.errors
    with Route.open(path) as route:
        (run,) = route.runs()
        frames = route.run_frames(run["id"])
    assert run["complete"] and run["frames"] == 5
    np.testing.assert_allclose(frames.stamp, [_frame_result(k).stamp for k in range(5)])


# ----------------------------------------------------------------------------- the checkpoint


def test_the_route_checkpoint_rule_and_the_server_report(tmp_path) -> None:
    from ltr2_cmr.finetune import FinetuneError
    from ltr2_cmr.finetune.checkpoints import shipped_checkpoint
    from ltr2_ros.repeat_node import choose_checkpoint, describe_checkpoint, server_status_topic

    no_history = SimpleNamespace(path=tmp_path / "r.db", active_checkpoint=lambda: None)
    assert choose_checkpoint(no_history, "icp", "x.pt", "y.pt") is None  # no network
    assert choose_checkpoint(no_history, "cmr", "x.pt", "y.pt").source == "explicit"
    assert choose_checkpoint(no_history, "cmr-gicp", "", "y.pt").source == "config"
    shipped = choose_checkpoint(no_history, "cmr", "", None)
    assert shipped.source == "shipped" and shipped.path == str(shipped_checkpoint())
    ck = tmp_path / "r.db.checkpoints" / "ft.pt"
    ck.parent.mkdir()
    ck.write_bytes(b"weights")
    entry = {"id": 2, "path": "r.db.checkpoints/ft.pt", "sha256": "", "active": True}
    routed = SimpleNamespace(path=tmp_path / "r.db", active_checkpoint=lambda: entry)
    choice = choose_checkpoint(routed, "cmr", "", "y.pt")
    assert (choice.source, choice.history_id, Path(choice.path)) == ("route", 2, ck)
    assert "the route's active checkpoint, history id 2" in describe_checkpoint(choice.as_dict())
    ck.unlink()
    with pytest.raises(FinetuneError, match="missing"):
        choose_checkpoint(routed, "cmr", "", None)
    assert server_status_topic("/ltr2/cmr_server/register") == "/ltr2/cmr_server/status"
    server = RegistrationServer(fake_route(), FakeMethod(), checkpoint=choice.as_dict())
    d = server.status("/r.db", "cpu")
    assert d["state"] == "ready" and d["checkpoint"]["source"] == "route" and d["nodes"] == 5
    failed = RegistrationServer(None, None, error="checkpoint: r.db: active checkpoint 2 is missing").status()
    assert failed["state"] == "failed" and "missing" in failed["error"] and failed["checkpoint"] is None


def test_a_missing_active_checkpoint_is_a_failed_server_load(tmp_path, tiny_route) -> None:
    from ltr2_gtsam.route_db import RouteWriter
    from ltr2_ros.cmr_server_node import load_server

    path = tmp_path / "r.db"
    tiny_route(path)
    with RouteWriter.append(path) as w:
        cid = w.add_checkpoint("r.db.checkpoints/gone.pt", "", "", "{}")
        w.set_active_checkpoint(cid)
    server = load_server(str(path), "cmr")
    assert server.targets is None and server.error.startswith("checkpoint: ") and "missing" in server.error
    assert "rollback" in server.error
