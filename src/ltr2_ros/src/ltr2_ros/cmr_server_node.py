"""The registration server: a teach route's registration method behind the ``~register`` service.

``cmr_server_node`` loads a route (``Route.open``, complete routes only) and a registration
method (the CMR by default), and answers ``ltr2_ros/Register`` requests: the radar frame is
decoded, the teach node's target is prepared once and kept in an LRU cache
(:class:`ltr2_ros.route_targets.RouteTargets`, the repeat pipeline's own cache), the frame is
registered from the request's prior and the estimate returned. The repeat node uses it with
``~registration: service`` (client: :class:`ltr2_ros.registration_client.ServiceRegistration`),
so the network can run on another host (a GPU machine) than the robot's controller.

Private parameters (``launch/cmr_server.launch``):

=====================  ===========  ==========================================================
``~route``             (required)   route database (``ltr2 teach`` output)
``~wait_for_route_s``  ``0``        wait this long for the route to appear complete; 0: at once
``~method``            ``cmr``      registration method (``ltr2_cmr.registration.ALL_METHODS``)
``~checkpoint``        ``""``       CMR checkpoint; ``""``: the route's active one (``cmr``,
                                    ``cmr-gicp``), else the repeat config's, else shipped
``~config``            ``""``       ``ltr2.yaml`` (or its directory); ``""``: the repository's
``~cache_nodes``       ``0``        prepared node targets kept; ``0``: ``repeat.target_cache_nodes``
``~prefetch_nodes``    ``-1``       after a request for node n, prepare n+1.. in the background;
                                    ``-1``: ``repeat.prefetch_nodes``
``~device``            ``cpu``      torch device of the CMR (``cpu``, ``cuda`` or ``cuda:N``)
``~torch_threads``     ``1``        torch CPU threads (1: no oversubscription on a shared CPU;
                                    0: torch's default, all cores)
=====================  ===========  ==========================================================

Parameters are checked at start (:class:`CmrServerParams`): an unknown method, a device
torch does not name, a number that is not finite or out of its range, or a ``~checkpoint``
that is missing or cannot be loaded ends the node at once with one ``logfatal`` line naming
the parameter (and a ``failed`` ``~status``), exit status 2. A route that is missing or
incomplete is not a bad parameter: it is waited for, then reported to every client (below).

Checkpoint: the repeat node's rule (:func:`ltr2_ros.repeat_node.choose_checkpoint`): an
explicit ``~checkpoint``, the route's active (fine-tuned) one, the config's, the shipped one.
The server logs which and why and publishes it on ``~status`` (String, latched JSON:
``state`` ``ready`` or ``failed``, ``error``, ``method``, ``route``, ``nodes``, ``device``,
``checkpoint`` {path, source, history_id, sha256}, ``config_hash``); the repeat node records
it with the run. A route whose active checkpoint is missing or changed on disk is a failed
load (below). Before opening the route the server gives it the run tables the repeat node
records into (:func:`ltr2_gtsam.route_db.prepare_run_tables`; a v1 route's schema must not
change under an open reader); a read-only route is left as it is.

Errors never escape a request: a node out of range, an empty or malformed cloud, a bad
prior or a server that could not load its route or method give ``success=False`` and a
one-line ``message``; ``T_l_r`` is then the prior (identity when the prior is unusable).
"""

from __future__ import annotations

import json
import re
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ltr2_cmr.registration.base import check_rigid
from ltr2_core.validate import one_line, param_number

IDENTITY16 = [float(v) for v in np.eye(4).reshape(16)]
DEVICE_RE = re.compile(r"^(cpu|cuda(:\d+)?)$")


@dataclass
class CmrServerParams:
    """The node's parameters (module doc), checked on construction: ValueError (one line,
    naming the parameter) for a value the server cannot run with."""

    route: str = ""
    method: str = "cmr"
    checkpoint: str = ""
    config: str = ""
    device: str = "cpu"
    cache_nodes: int = 0
    prefetch_nodes: int = -1
    wait_for_route_s: float = 0.0
    torch_threads: int = 1

    def __post_init__(self) -> None:
        from ltr2_cmr.registration import ALL_METHODS

        self.route, self.checkpoint, self.config = (str(v or "").strip() for v in
                                                    (self.route, self.checkpoint, self.config))
        self.method = str(self.method or "").strip()  # "": the repeat config's method
        if self.method and self.method not in ALL_METHODS:
            raise ValueError(f"~method must be one of {', '.join(ALL_METHODS)}, got {self.method!r}")
        self.device = str(self.device or "").strip().lower()
        if not DEVICE_RE.match(self.device):
            raise ValueError(f"~device must be cpu, cuda or cuda:N, got {self.device!r}")
        self.cache_nodes = int(param_number("~cache_nodes", self.cache_nodes, int, ge=1, le=100_000, off=0,
                                            off_means="repeat.target_cache_nodes"))
        self.prefetch_nodes = int(param_number("~prefetch_nodes", self.prefetch_nodes, int, ge=0, le=1000, off=-1,
                                               off_means="repeat.prefetch_nodes"))
        self.wait_for_route_s = float(param_number("~wait_for_route_s", self.wait_for_route_s, ge=0.0, le=86400.0))
        self.torch_threads = int(param_number("~torch_threads", self.torch_threads, int, ge=0, le=1024))

    def check_checkpoint(self) -> None:
        """An explicit ``~checkpoint`` must load for the method (before the route is waited for)."""
        from ltr2_cmr.registration import LEARNED_METHODS

        if not self.checkpoint:
            return
        from pathlib import Path

        from ltr2_cmr.cmr.checkpoint import CheckpointError, check_checkpoint

        if not Path(self.checkpoint).is_file():
            raise ValueError(f"~checkpoint {self.checkpoint}: no such file")
        if (self.method or "cmr") in LEARNED_METHODS:
            try:
                check_checkpoint(self.checkpoint, use_intensity=False if self.method == "cmr-no-intensity" else None)
            except CheckpointError as exc:
                raise ValueError(f"~checkpoint {exc}") from None

    @classmethod
    def from_ros(cls) -> CmrServerParams:
        import rospy

        d = cls()
        return cls(**{name: rospy.get_param(f"~{name}", getattr(d, name)) for name in (
            "route", "method", "checkpoint", "config", "device", "cache_nodes", "prefetch_nodes",
            "wait_for_route_s", "torch_threads")})


class RegistrationServer:
    """The service's logic, without rospy: ``serve(request, response)`` fills the response.

    ``route`` and ``method`` may be None when loading failed; ``error`` then says why and
    every request is answered with it.
    """

    def __init__(self, route: Any, method: Any, cache_nodes: int = 12, prefetch_nodes: int = 0,
                 error: str = "", checkpoint: dict[str, Any] | None = None) -> None:
        from ltr2_ros.route_targets import RouteTargets

        self.route = route
        self.method = method
        self.error = error
        #: the network's checkpoint choice (path, source, history_id, sha256); None: no network
        self.checkpoint = checkpoint
        self.targets = RouteTargets(route, method, cache_nodes) if route is not None and method is not None else None
        self.prefetch_nodes = max(int(prefetch_nodes), 0)
        self._lock = threading.Lock()  # the cache and the method: one request (or prefetch) at a time
        self._wake = threading.Condition()
        self._prefetch_after: int | None = None
        self._worker: threading.Thread | None = None
        self._stop = False
        self.requests = 0
        self.failures = 0

    @property
    def nodes(self) -> int:
        return len(self.targets) if self.targets is not None else 0

    def status(self, route_path: str = "", device: str = "") -> dict[str, Any]:
        """The latched ``~status`` JSON (module doc)."""
        return {"state": "failed" if self.error else "ready", "error": self.error,
                "method": getattr(self.method, "name", ""), "route": route_path, "nodes": self.nodes,
                "device": device, "checkpoint": self.checkpoint,
                "config_hash": str(getattr(self.method, "config_hash", "") or "")}

    # -- requests ----------------------------------------------------------------------

    def serve(self, req: Any, resp: Any) -> Any:
        """Answer one request into ``resp`` (a RegisterResponse). Never raises."""
        t0 = time.perf_counter()
        self.requests += 1
        prior16 = _prior16(getattr(req, "T_l_r_prior", None))
        resp.T_l_r = list(prior16) if prior16 is not None else list(IDENTITY16)
        resp.success, resp.score, resp.fitness, resp.message = False, 0.0, 0.0, ""
        try:
            self._serve(req, resp, prior16)
        except Exception as exc:  # noqa: BLE001 - a request never takes the server down
            resp.success = False
            resp.T_l_r = list(prior16) if prior16 is not None else list(IDENTITY16)
            resp.message = f"internal error: {type(exc).__name__}: {' '.join(str(exc).split())}"
        if not resp.success:
            self.failures += 1
        resp.time_ms = float((time.perf_counter() - t0) * 1e3)
        return resp

    def _serve(self, req: Any, resp: Any, prior16: list[float] | None) -> None:
        from ltr2_core.frames import FrameError
        from ltr2_ros.registration_client import radar_frame_from_cloud

        if self.error or self.targets is None:
            resp.message = f"server not ready: {self.error or 'no route/method loaded'}"
            return
        node = int(getattr(req, "node", -1))
        if not 0 <= node < self.nodes:
            resp.message = f"node {node} out of range: the route has {self.nodes} nodes (0..{self.nodes - 1})"
            return
        if prior16 is None:
            resp.message = "T_l_r_prior must be 16 finite numbers (row-major 4x4)"
            return
        prior = np.asarray(prior16, dtype=np.float64).reshape(4, 4)
        why = check_rigid(prior)
        if why:
            resp.message = why
            return
        sigma = _prior_sigma(getattr(req, "prior_sigma_m", 0.0))
        if isinstance(sigma, str):
            resp.message = sigma
            return
        cloud = getattr(req, "radar", None)
        if cloud is None or int(getattr(cloud, "width", 0)) * int(getattr(cloud, "height", 0)) == 0:
            resp.message = "empty radar cloud"
            return
        try:
            frame = radar_frame_from_cloud(cloud)
        except FrameError as exc:
            resp.message = f"bad radar cloud: {exc}"
            return
        if len(frame) == 0:
            resp.message = "radar cloud has no finite points"
            return
        with self._lock:
            target = self.targets.target(node)
            res = self.method.register(target, frame, prior, prior_sigma_m=sigma)
        resp.success = bool(res.success)
        resp.T_l_r = [float(v) for v in np.asarray(res.T_l_r, dtype=np.float64).reshape(16)]
        resp.score = float(res.score) if np.isfinite(res.score) else 0.0
        resp.fitness = float(res.fitness) if np.isfinite(res.fitness) else 0.0
        resp.message = str(res.message)
        start = getattr(res, "T_start", None)  # recorded with the run (fine-tuning replays from it)
        resp.T_start = [] if start is None else [float(v) for v in np.asarray(start, dtype=np.float64).reshape(16)]
        self._schedule_prefetch(node)

    # -- background prefetch of the next nodes ---------------------------------------------

    def _schedule_prefetch(self, node: int) -> None:
        if self.prefetch_nodes <= 0 or self.targets is None:
            return
        with self._wake:
            self._prefetch_after = node
            if self._worker is None:
                self._worker = threading.Thread(target=self._prefetch_loop, name="ltr2-prefetch", daemon=True)
                self._worker.start()
            self._wake.notify()

    def _prefetch_loop(self) -> None:
        while True:
            with self._wake:
                while self._prefetch_after is None and not self._stop:
                    self._wake.wait()
                if self._stop:
                    return
                node, self._prefetch_after = self._prefetch_after, None
            for k in range(1, self.prefetch_nodes + 1):
                n = node + k
                if n >= self.nodes:
                    break
                with self._lock:  # one node at a time: a request waits at most one preparation
                    if n not in self.targets._cache:
                        try:
                            self.targets.target(n)
                        except Exception:  # noqa: BLE001 - the request for it will report the problem
                            pass

    def shutdown(self) -> None:
        with self._wake:
            self._stop = True
            self._wake.notify_all()


def _prior16(values: Any) -> list[float] | None:
    try:
        a = np.asarray(list(values), dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.shape != (16,) or not np.all(np.isfinite(a)):
        return None
    return [float(v) for v in a]


def _prior_sigma(value: Any) -> float | None | str:
    """The request's ``prior_sigma_m``: None for 0 (the server's default), the value when it
    is a positive finite number, else the message that refuses the request."""
    try:
        sigma = float(value)
    except (TypeError, ValueError):
        return f"prior_sigma_m must be a number of metres, got {value!r}"
    if sigma == 0.0:
        return None
    if not (np.isfinite(sigma) and sigma > 0.0):
        return f"prior_sigma_m must be positive (0: the server's default), got {sigma!r}"
    return sigma


def load_server(route_path: str, method_name: str = "cmr", checkpoint: str = "", config: str = "",
                cache_nodes: int = 0, prefetch_nodes: int = -1, device: str = "cpu") -> RegistrationServer:
    """Open the route and build the method; a failure gives a server that reports it."""
    from ltr2_cmr.finetune import FinetuneError
    from ltr2_cmr.registration import build_registration, load_registration_config
    from ltr2_gtsam.route_db import Route, prepare_run_tables
    from ltr2_ros.repeat_config import load_repeat_config
    from ltr2_ros.repeat_node import choose_checkpoint

    route = None
    try:
        rcfg = load_repeat_config(config or None)
        if not route_path:
            raise ValueError("~route is not set (path of the route database)")
        try:
            prepare_run_tables(route_path)
        except Exception:  # noqa: BLE001 - read-only, or not there yet: Route.open says what matters
            pass
        route = Route.open(route_path, require_complete=True)
        name = method_name or rcfg.method
        choice = choose_checkpoint(route, name, checkpoint, rcfg.checkpoint)
        method = build_registration(name, load_registration_config(config or None),
                                    checkpoint=choice.path if choice is not None else (checkpoint or rcfg.checkpoint),
                                    device=device)
    except Exception as exc:  # noqa: BLE001 - reported to every client, and logged once
        if route is not None:
            route.close()
        why = f"checkpoint: {exc}" if isinstance(exc, FinetuneError) else f"{type(exc).__name__}: {exc}"
        return RegistrationServer(None, None, error=" ".join(why.split()))
    cache = cache_nodes if cache_nodes > 0 else rcfg.target_cache_nodes
    prefetch = prefetch_nodes if prefetch_nodes >= 0 else rcfg.prefetch_nodes
    return RegistrationServer(route, method, cache, prefetch,
                              checkpoint=choice.as_dict() if choice is not None else None)


def main() -> None:
    """Entry point of ``rosrun ltr2_ros cmr_server_node``."""
    import rospy

    rospy.init_node("cmr_server")
    from std_msgs.msg import String

    from ltr2_ros.repeat_node import describe_checkpoint
    from ltr2_ros.srv import Register, RegisterResponse

    status_pub = rospy.Publisher("~status", String, queue_size=1, latch=True)

    try:
        params = CmrServerParams.from_ros()
        params.check_checkpoint()
    except ValueError as exc:  # a bad parameter: one line, before anything is loaded
        msg = one_line(exc)
        rospy.logfatal("ltr2 cmr_server: %s", msg)
        status_pub.publish(String(data=json.dumps(RegistrationServer(None, None, error=msg).status())))
        time.sleep(1.0)  # let the latched status reach its subscribers
        rospy.signal_shutdown("bad parameters")
        sys.exit(2)
    if params.torch_threads > 0:
        import torch

        torch.set_num_threads(params.torch_threads)
    route, method, device, wait_s = params.route, params.method, params.device, params.wait_for_route_s
    t0 = time.monotonic()
    while True:
        server = load_server(route, method, params.checkpoint, params.config, params.cache_nodes,
                             params.prefetch_nodes, device)
        # a route still being built (or copied) appears later: only a missing/incomplete one is waited for
        waiting = "RouteError" in server.error and ("not found" in server.error or "incomplete" in server.error)
        if not waiting or time.monotonic() - t0 >= wait_s or rospy.is_shutdown():
            break
        time.sleep(0.5)
    if server.error:
        rospy.logerr("ltr2 cmr_server: %s (answering every request with this error)", server.error)
    else:
        rospy.loginfo("ltr2 cmr_server: %s on %s (%d nodes), %s, cache %d, prefetch %d; ready in %.1f s",
                      server.method.name, route, server.nodes, describe_checkpoint(server.checkpoint),
                      server.targets.cache_nodes, server.prefetch_nodes, time.monotonic() - t0)
    status_pub.publish(String(data=json.dumps(server.status(route, device))))

    def handle(req: Any) -> Any:
        return server.serve(req, RegisterResponse())

    rospy.Service("~register", Register, handle)
    rospy.on_shutdown(server.shutdown)
    rospy.spin()
