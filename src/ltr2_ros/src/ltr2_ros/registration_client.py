"""Registration over a ROS service: the repeat's method runs in another process (or host).

:class:`ServiceRegistration` has the interface :class:`ltr2_ros.repeat.RepeatPipeline` uses of
a registration method (``name``, ``prepare_target``, ``register``), and sends each
registration to ``cmr_server_node`` as an ``ltr2_ros/Register`` request: the radar frame, the
teach node's index and the prior. The server holds the route's LiDAR side (the prepared,
cached node targets), so nothing but the node index crosses the wire for a target.

How the client learns the node index: ``RouteTargets.target(n)`` calls
``method.prepare_target(self.frame(n))`` with a frame, not an index. The repeat node builds
the pipeline with ``node_frames=NodeRefs(route)``, the constructor's hook for frames that
do not come from the route's scans: ``NodeRefs[n]`` is a :class:`NodeRef` carrying ``n``
(and the node's stamp) instead of a decoded LiDAR scan, and ``prepare_target`` turns it
into a :class:`NodeTarget`. No scan is decoded on the client and the core is unchanged.

Failures never raise: a missing server, a timeout, a broken connection or a malformed
answer give ``success=False`` with a message naming the cause and the prior as the pose,
so the health logic degrades and then stops the robot as for any failed registration.

The message conversions of the service (radar frame <-> PointCloud2 with fields
``x y z doppler power_db``, 4x4 <-> ``float64[16]`` row-major) live here and are used by
the server too.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ltr2_cmr.registration.base import RegistrationResult, check_rigid, safe_pose
from ltr2_core.frames import RadarFrame

#: Fields of the service's radar cloud, all FLOAT32, in this order.
RADAR_FIELDS: tuple[str, ...] = ("x", "y", "z", "doppler", "power_db")
#: The adapter config that reads them back (ltr2_cmr.adapters.radar_from_pointcloud2).
RADAR_CLOUD_CONFIG: dict[str, Any] = {
    "field_names": {"x": "x", "y": "y", "z": "z", "doppler": "doppler", "power": "power_db"},
    "doppler_sign": 1.0,  # already the project's sign
    "check_frame_id": False,
}


# ----------------------------------------------------------------------------- conversions


def matrix_to_row_major(T: Any) -> list[float]:
    """A 4x4 transform as 16 floats, row-major (the srv's ``float64[16]``)."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {M.shape}")
    return [float(v) for v in M.reshape(16)]


def matrix_from_row_major(values: Any) -> np.ndarray:
    """16 row-major values back to a 4x4 float64; ValueError when not 16 finite numbers."""
    try:
        a = np.asarray(list(values), dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("transform is not numeric") from None
    if a.shape != (16,):
        raise ValueError(f"transform has {a.size} values, expected 16")
    if not np.all(np.isfinite(a)):
        raise ValueError("transform is not finite (NaN/inf)")
    return a.reshape(4, 4)


def radar_cloud_msg(frame: RadarFrame, frame_id: str | None = None) -> Any:
    """The radar frame as the service's ``sensor_msgs/PointCloud2`` (x y z doppler power_db)."""
    import rospy
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    pts = np.asarray(frame.points, dtype=np.float64).reshape(-1, 3)
    n = pts.shape[0]
    arr = np.empty(n, dtype=[(name, "<f4") for name in RADAR_FIELDS])
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    arr["doppler"] = np.asarray(frame.doppler, dtype=np.float64).reshape(-1)[:n] if n else []
    power = np.asarray(frame.power_db, dtype=np.float64).reshape(-1)
    arr["power_db"] = power[:n] if power.size >= n else np.nan
    stamp = float(frame.stamp)
    ns = round(stamp * 1e9) if math.isfinite(stamp) else 0
    header = Header(stamp=rospy.Time(ns // 1_000_000_000, ns % 1_000_000_000),
                    frame_id=frame_id if frame_id is not None else str(frame.frame_id))
    fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, name in enumerate(RADAR_FIELDS)]
    finite = bool(np.all([np.isfinite(arr[f]).all() for f in RADAR_FIELDS])) if n else True
    return PointCloud2(header=header, height=1, width=n, fields=fields, is_bigendian=False,
                       point_step=4 * len(RADAR_FIELDS), row_step=4 * len(RADAR_FIELDS) * n,
                       data=arr.tobytes(), is_dense=finite)


def radar_frame_from_cloud(msg: Any, what: str = "register request") -> RadarFrame:
    """The service's radar cloud back as a RadarFrame (raises ltr2_cmr FrameError when malformed)."""
    from ltr2_cmr.adapters import radar_from_pointcloud2

    return radar_from_pointcloud2(msg, RADAR_CLOUD_CONFIG, topic=what)


# ----------------------------------------------------------------------------- node targets


@dataclass(frozen=True)
class NodeRef:
    """Stands in for a teach node's LiDAR frame: the node's index (and stamp), no points."""

    node_index: int
    stamp: float = float("nan")


class NodeRefs(Mapping):
    """``node_frames`` for RepeatPipeline: ``refs[n]`` is ``NodeRef(n)`` for every node of the route."""

    def __init__(self, route: Any) -> None:
        self._stamps = np.asarray(route.stamps, dtype=np.float64)

    def __getitem__(self, n: int) -> NodeRef:
        n = int(n)
        if not 0 <= n < len(self._stamps):
            raise KeyError(n)
        return NodeRef(n, float(self._stamps[n]))

    def __len__(self) -> int:
        return len(self._stamps)

    def __iter__(self) -> Iterator[int]:
        return iter(range(len(self._stamps)))


@dataclass
class NodeTarget:
    """What :meth:`ServiceRegistration.prepare_target` returns: the server prepares the node."""

    method: str
    node_index: int
    stamp: float = float("nan")
    prepare_ms: float = 0.0
    error: str = ""

    @property
    def ok(self) -> bool:
        return not self.error


# ----------------------------------------------------------------------------- the client


class ServiceTimeout(RuntimeError):
    """The service did not answer within the client's timeout."""


def _default_proxy_factory(service_name: str) -> Callable[[Any], Any]:
    import rospy

    from ltr2_ros.srv import Register

    return rospy.ServiceProxy(service_name, Register, persistent=True)


class ServiceRegistration:
    """A registration method behind the ``ltr2_ros/Register`` service (see module doc).

    ``proxy_factory(service_name)`` returns the callable that sends a request (default: a
    persistent ``rospy.ServiceProxy``); it is rebuilt after any failure, so a restarted
    server is picked up on the next frame. ``timeout_s`` bounds each call in wall seconds.
    """

    def __init__(self, service_name: str, timeout_s: float = 2.0, name: str = "cmr",
                 proxy_factory: Callable[[str], Callable[[Any], Any]] | None = None,
                 request_factory: Callable[[], Any] | None = None) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0 (got {timeout_s})")
        self.service_name = service_name
        self.timeout_s = float(timeout_s)
        self.name = name
        self._proxy_factory = proxy_factory or _default_proxy_factory
        self._request_factory = request_factory
        self._proxy: Callable[[Any], Any] | None = None
        self._lock = threading.Lock()
        self.calls = 0
        self.failures = 0
        self.last_error = ""

    # -- target side: the server holds it --------------------------------------------

    def prepare_target(self, frame: Any) -> NodeTarget:
        """A :class:`NodeTarget` for a :class:`NodeRef` (anything with ``node_index``). Never raises."""
        idx = getattr(frame, "node_index", None)
        try:
            stamp = float(getattr(frame, "stamp", float("nan")))
        except (TypeError, ValueError):
            stamp = float("nan")
        if idx is None:
            return NodeTarget(self.name, -1, stamp,
                              error="no node index: build the pipeline with node_frames=NodeRefs(route)")
        return NodeTarget(self.name, int(idx), stamp)

    # -- one registration ------------------------------------------------------------

    def register(self, target: Any, radar: RadarFrame, T_l_r_prior: Any,
                 prior_sigma_m: float | None = None) -> RegistrationResult:
        """Send one registration to the server. Never raises, never returns a non-finite pose.
        ``prior_sigma_m`` travels in the request (0 when None: the server's yaw search then
        weighs the prior with its own config's ``fine_prior_sigma_m``)."""
        t0 = time.perf_counter()
        fallback = safe_pose(T_l_r_prior)
        res = RegistrationResult(T_l_r=fallback.copy(), method=self.name)
        try:
            self._register(target, radar, T_l_r_prior, res, prior_sigma_m)
        except Exception as exc:  # noqa: BLE001 - the contract: a failure is a result
            res.success = False
            res.T_l_r = fallback.copy()
            res.message = f"{self.name}@{self.service_name}: failed: {type(exc).__name__}: {exc}"
        if not res.success:
            self.failures += 1
            self.last_error = res.message
        res.time_ms = (time.perf_counter() - t0) * 1e3
        return res

    def _register(self, target: Any, radar: RadarFrame, prior: Any, res: RegistrationResult,
                  prior_sigma_m: float | None = None) -> None:
        who = f"{self.name}@{self.service_name}"
        why = check_rigid(prior)
        if why:
            res.message = f"{who}: {why}"
            return
        if prior_sigma_m is not None and not (np.isfinite(prior_sigma_m) and prior_sigma_m > 0.0):
            res.message = f"{who}: prior_sigma_m must be a positive number of metres, got {prior_sigma_m!r}"
            return
        if not isinstance(target, NodeTarget):
            target = self.prepare_target(target)
        if not target.ok:
            res.message = f"{who}: {target.error}"
            return
        res.num_radar_points = len(radar.points)
        req = self._new_request()
        req.radar = radar_cloud_msg(radar)
        req.node = int(target.node_index)
        req.T_l_r_prior = matrix_to_row_major(prior)
        req.prior_sigma_m = 0.0 if prior_sigma_m is None else float(prior_sigma_m)
        try:
            resp = self._call(req)
        except ServiceTimeout:
            res.message = f"{who}: no answer within {self.timeout_s:g} s"
            return
        except Exception as exc:  # noqa: BLE001 - rospy.ServiceException, socket errors, a dead server
            res.message = f"{who}: service call failed: {type(exc).__name__}: {_one_line(exc)}"
            return
        try:
            T = matrix_from_row_major(resp.T_l_r)
        except ValueError as exc:
            res.message = f"{who}: bad answer: {exc}"
            return
        res.score = _finite_or(resp.score, 0.0)
        res.fitness = _finite_or(resp.fitness, 0.0)
        res.message = str(resp.message)
        res.prepare_ms = 0.0
        if check_rigid(T, 1e-3):
            res.message = f"{who}: bad answer: the returned T_l_r is not rigid"
            return
        res.T_l_r = T
        res.success = bool(resp.success)
        start = list(getattr(resp, "T_start", None) or [])  # an older server sends none
        if len(start) == 16:
            try:
                res.T_start = matrix_from_row_major(start)
            except ValueError:
                pass
        try:
            from ltr2_cmr.registration.base import pose_delta

            res.correction_m, res.correction_deg = pose_delta(np.asarray(prior, float), T)
        except Exception:  # noqa: BLE001 - diagnostics only
            pass

    def _new_request(self) -> Any:
        if self._request_factory is not None:
            return self._request_factory()
        from ltr2_ros.srv import RegisterRequest

        return RegisterRequest()

    def _call(self, req: Any) -> Any:
        """One call with a wall-clock timeout; a failed or stuck proxy is dropped."""
        with self._lock:
            if self._proxy is None:
                self._proxy = self._proxy_factory(self.service_name)
            proxy = self._proxy
        self.calls += 1
        box: dict[str, Any] = {}
        done = threading.Event()

        def run() -> None:
            try:
                box["resp"] = proxy(req)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                box["exc"] = exc
            finally:
                done.set()

        threading.Thread(target=run, name="ltr2-register-call", daemon=True).start()
        if not done.wait(self.timeout_s):
            self._drop(proxy)
            raise ServiceTimeout(self.service_name)
        if "exc" in box:
            self._drop(proxy)
            raise box["exc"]
        return box["resp"]

    def _drop(self, proxy: Any) -> None:
        with self._lock:
            if self._proxy is proxy:
                self._proxy = None
        close = getattr(proxy, "close", None)
        if callable(close):
            try:
                close()
            except Exception:  # noqa: BLE001 - closing a broken connection
                pass

    def close(self) -> None:
        with self._lock:
            proxy, self._proxy = self._proxy, None
        if proxy is not None:
            self._drop(proxy)


def _finite_or(x: Any, default: float) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return default
    return v if math.isfinite(v) else default


def _one_line(x: Any) -> str:
    return " ".join(str(x).split())


__all__ = ["NodeRef", "NodeRefs", "NodeTarget", "RADAR_CLOUD_CONFIG", "RADAR_FIELDS", "ServiceRegistration",
           "ServiceTimeout", "matrix_from_row_major", "matrix_to_row_major", "radar_cloud_msg",
           "radar_frame_from_cloud"]
