"""The live teach: record the sensor topics while a person drives, then build the route.

A thin rospy adapter over :func:`ltr2_ros.teach.build_route` (the same pipeline as
``ltr2 teach --bag B --out R.db``). The node records ``~topics`` with ``rosbag record``
(a subprocess in its own process group) into ``~bag``; when the drive ends (the ``~finish``
service, or the LiDAR topic silent for ``~idle_finish_s``) it stops the recorder, waits for
the indexed bag and builds the route from it in the node's main thread. With
``~rebuild_only`` it records nothing and builds the route from an existing ``~bag`` (after
an interrupted or failed build).

Private parameters (launch ``<arg>``s of ``launch/teach.launch``):

=====================  ====================  =================================================
``~route``             (required)            route database to write (``.db``)
``~bag``               ``""``                where to record; ``""``:
                                             ``$ROS_HOME/ltr2/teach_<date>.bag`` (``~/.ros``)
``~topics``            LiDAR, radar, tf,     list (or a whitespace/comma separated string) of
                       odom, ground truth    topics to record; see ``DEFAULT_TOPICS``
``~config``            ``""``                an ltr2.yaml; ``""``: the repository's
``~odometry``          ``""``                ``kiss-icp`` or ``topic:/odom``; ``""``: config
``~selection``         ``""``                ``adaptive`` or ``fixed:DIST_M,YAW_DEG``; ``""``:
                                             config
``~checkpoint``        ``""``                CMR checkpoint of stage 1; ``""``: config
``~overrides``         ``{}``                teach settings, nested (``{node_selection:
                                             {stage1_stride: 4}}``) or dotted keys
``~idle_finish_s``     ``0``                 finish when the LiDAR topic has been silent this
                                             many wall seconds after at least one message;
                                             ``0``: only the ``~finish`` service finishes
``~min_frames``        ``10``                refuse to build from fewer LiDAR frames
``~rebuild_only``      ``false``             do not record; build from the existing ``~bag``
``~overwrite``         ``false``             replace an existing ``~bag`` / ``~route``
``~exit_on_done``      ``true``              shut down after the build (done or failed)
``~compression``       ``lz4``               ``lz4``, ``bz2`` or ``none`` (rosbag record)
``~startup_timeout_s`` ``30``                wall seconds to wait for the recorder to
                                             subscribe every topic
``~stop_timeout_s``    ``10``                wall seconds to wait for the recorder to close
                                             the bag after SIGINT (then SIGTERM, SIGKILL)
=====================  ====================  =================================================

Interface: service ``~finish`` (``std_srvs/Trigger``): stop recording and build; it answers
at once (``building ...``) and the build runs in the main thread. Topic ``~status``
(``std_msgs/String``, latched, JSON): ``state`` (``starting``: the recorder is subscribing;
``recording``: every topic is subscribed; ``building``; ``done``; ``failed``), ``bag``,
``route``, ``message`` (one line), ``nodes``, ``length_m``, ``storage_mb`` (of the route,
once done), ``lidar_frames`` (LiDAR messages seen while recording, with ``~idle_finish_s``;
the bag's count once stopped), ``elapsed_s``.

Failures (bad parameters at start, a bag with too few LiDAR frames, ``TeachError``,
``RouteError``, a damaged bag) end in state ``failed`` with the one-line reason; the bag is
kept and the exact rebuild commands are logged (``roslaunch launch/teach.launch
rebuild_only:=true bag:=... route:=...`` and ``ltr2 teach --bag ... --out ...``).
Parameters are checked before recording starts, so a bad config, an existing route or a
topic list without the LiDAR fails before anybody drives.

Shutdown. The node handles SIGINT/SIGTERM itself (``disable_signals``): before ``~finish``
it stops the recorder cleanly (the bag is closed with its index) and logs that the route was
not built and how to build it; during a build it aborts the build (the route file stays
marked incomplete) and logs the rebuild command. It never builds inside a shutdown path:
roslaunch escalates SIGINT to SIGTERM after ~15 s and then SIGKILL. Should the node be
killed anyway, the recorder gets SIGINT from the kernel (``PR_SET_PDEATHSIG``) and closes
its bag; a bag left as ``<bag>.active`` (recorder killed) is reindexed by the next
``rebuild_only`` run or by ``~finish``.
"""

from __future__ import annotations

import ctypes
import datetime
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rosgraph
import rospy
from std_msgs.msg import String
from std_srvs.srv import Trigger, TriggerResponse

from ltr2_core.validate import as_bool, param_number

NODE_NAME = "ltr2_teach"
DEFAULT_TOPICS = [
    "/rslidar_points",  # LiDAR (rslidar_sdk)
    "/radar_enhanced_pcl",  # radar (Oculii, PointCloud)
    "/radar_enhanced_pcl2",  # radar (Oculii, PointCloud2)
    "/tf_static",
    "/tf",
    "/odom",
    "/ground_truth/odom",  # recorded when somebody publishes it (the simulator)
]
COMPRESSIONS = ("lz4", "bz2", "none")
LAUNCH_FILE = "launch/teach.launch"


class TeachNodeError(RuntimeError):
    """A failure the node reports in one line (state ``failed``)."""


def _topic_list(v: Any) -> list[str]:
    if isinstance(v, str):
        import yaml

        try:
            v = yaml.safe_load(v) if v.strip().startswith("[") else v.replace(",", " ").split()
        except yaml.YAMLError as exc:
            raise ValueError(f"~topics is not a YAML list: {' '.join(str(exc).split())}") from None
    if not isinstance(v, list | tuple) or not all(isinstance(t, str) for t in v):
        raise ValueError(f"~topics must be a list of topic names (got {v!r})")
    return [t.strip() for t in v if t.strip()]


def flatten_overrides(value: Any, prefix: str = "") -> dict[str, Any]:
    """``~overrides`` as dotted keys (one implementation: ``ltr2_core.config.flatten_overrides``)."""
    from ltr2_core.config import flatten_overrides as flatten

    return flatten(value, prefix, what="teach settings")


def nest_overrides(flat: dict[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1}`` -> ``{"a": {"b": 1}}`` (what a rosparam dict can hold)."""
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    return out


def _is_default_config(path: str) -> bool:
    from ltr2_core.config import default_config_dir

    try:
        return Path(path).resolve() == (Path(default_config_dir()) / "ltr2.yaml").resolve()
    except OSError:
        return False


def default_bag_path(now: datetime.datetime | None = None) -> Path:
    """``$ROS_HOME/ltr2/teach_<date>.bag`` (ROS_HOME defaults to ``~/.ros``)."""
    home = Path(os.environ.get("ROS_HOME") or Path.home() / ".ros")
    stamp = (now or datetime.datetime.now()).strftime("%Y-%m-%d-%H-%M-%S")
    return home / "ltr2" / f"teach_{stamp}.bag"


@dataclass
class TeachNodeParams:
    """The node's parameters; :meth:`from_ros` reads them from the parameter server."""

    route: str = ""
    bag: str = ""
    topics: list[str] = field(default_factory=lambda: list(DEFAULT_TOPICS))
    config: str = ""
    odometry: str = ""
    selection: str = ""
    checkpoint: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    idle_finish_s: float = 0.0
    min_frames: int = 10
    rebuild_only: bool = False
    overwrite: bool = False
    exit_on_done: bool = True
    compression: str = "lz4"
    startup_timeout_s: float = 30.0
    stop_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if not str(self.route).strip():
            raise ValueError("~route is required: the route database to write, e.g. "
                             f"roslaunch {LAUNCH_FILE} route:=$HOME/routes/campus.db")
        self.route = os.path.abspath(os.path.expanduser(str(self.route).strip()))
        if Path(self.route).is_dir():
            raise ValueError(f"~route {self.route} is a directory; give the route file, e.g. {self.route}/route.db")
        bag = str(self.bag).strip()
        if not bag:
            if self.rebuild_only:
                raise ValueError("~rebuild_only needs ~bag: the teach bag to build the route from")
            bag = str(default_bag_path())
        bag = os.path.expanduser(bag)
        if bag.endswith(".bag.active"):
            bag = bag[: -len(".active")]
        if not bag.endswith(".bag"):
            bag += ".bag"  # what rosbag record -O would make of it anyway
        self.bag = os.path.abspath(bag)
        if str(self.config).strip():
            self.config = os.path.abspath(os.path.expanduser(str(self.config).strip()))
        if self.bag == self.route:
            raise ValueError(f"~bag and ~route are the same file ({self.bag})")
        if not self.topics:
            raise ValueError("~topics is empty")
        private = [t for t in self.topics if t.startswith("~")]
        if private:
            raise ValueError(f"~topics: private names are not supported ({', '.join(private)})")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"~compression must be one of {', '.join(COMPRESSIONS)} (got {self.compression!r})")
        # finite and in range: NaN passes every "< bound" test, inf waits forever
        self.idle_finish_s = float(param_number("~idle_finish_s", self.idle_finish_s, ge=0.0, le=86400.0))
        self.min_frames = int(param_number("~min_frames", self.min_frames, int, ge=2))
        self.startup_timeout_s = float(param_number("~startup_timeout_s", self.startup_timeout_s, gt=0.0,
                                                    le=86400.0))
        self.stop_timeout_s = float(param_number("~stop_timeout_s", self.stop_timeout_s, gt=0.0, le=86400.0))
        for name in ("rebuild_only", "overwrite", "exit_on_done"):
            setattr(self, name, as_bool(getattr(self, name), f"~{name}"))

    @classmethod
    def from_ros(cls) -> TeachNodeParams:
        d = cls(route="/unused.db", bag="/unused.bag")
        return cls(
            route=str(rospy.get_param("~route", "")),
            bag=str(rospy.get_param("~bag", "")),
            topics=_topic_list(rospy.get_param("~topics", list(DEFAULT_TOPICS))),
            config=str(rospy.get_param("~config", "") or ""),
            odometry=str(rospy.get_param("~odometry", "") or ""),
            selection=str(rospy.get_param("~selection", "") or ""),
            checkpoint=str(rospy.get_param("~checkpoint", "") or ""),
            overrides=flatten_overrides(rospy.get_param("~overrides", {})),
            # numbers and booleans are checked (named, finite, in range) by __post_init__
            idle_finish_s=rospy.get_param("~idle_finish_s", d.idle_finish_s),
            min_frames=rospy.get_param("~min_frames", d.min_frames),
            rebuild_only=rospy.get_param("~rebuild_only", d.rebuild_only),
            overwrite=rospy.get_param("~overwrite", d.overwrite),
            exit_on_done=rospy.get_param("~exit_on_done", d.exit_on_done),
            compression=str(rospy.get_param("~compression", d.compression)).strip().lower(),
            startup_timeout_s=rospy.get_param("~startup_timeout_s", d.startup_timeout_s),
            stop_timeout_s=rospy.get_param("~stop_timeout_s", d.stop_timeout_s),
        )

    def teach_overrides(self) -> dict[str, Any]:
        """``~overrides`` plus the dedicated parameters (which win)."""
        out = dict(self.overrides)
        for key, value in (("odometry.source", self.odometry), ("selection", self.selection),
                           ("checkpoint", self.checkpoint)):
            if value.strip():
                out[key] = value.strip()
        return out

    def rebuild_commands(self, overwrite: bool) -> list[str]:
        """The two equivalent commands that build the route from the kept bag."""
        launch = ["roslaunch", LAUNCH_FILE, "rebuild_only:=true", f"bag:={self.bag}", f"route:={self.route}"]
        cli = ["ltr2", "teach", "--bag", self.bag, "--out", self.route]
        for key, value, flag in (("odometry", self.odometry, "--odometry"), ("selection", self.selection,
                                 "--selection"), ("checkpoint", self.checkpoint, "--checkpoint")):
            if value.strip():
                launch.append(f"{key}:={value.strip()}")
                cli += [flag, value.strip()]
        if self.config and not _is_default_config(self.config):
            launch.append(f"config:={self.config}")
            cli += ["--config", self.config]
        if self.overrides:
            launch.append("overrides:=" + json.dumps(nest_overrides(self.overrides), separators=(",", ":")))
            for key, value in self.overrides.items():
                cli += ["--set", f"{key}={json.dumps(value) if not isinstance(value, str) else value}"]
        if overwrite:
            launch.append("overwrite:=true")
            cli.append("--overwrite")
        return [shlex.join(launch), shlex.join(cli)]


def checked_teach_config(params: TeachNodeParams) -> Any:
    """The teach config of the node's parameters, checked whole before anything is recorded,
    and the checkpoint of its registration method loaded once to prove it can be. Refusals
    are one-line ValueErrors naming the parameter (``~overrides``, ``~selection``, ...)."""
    from ltr2_core.validate import ConfigError, Override, check_config
    from ltr2_ros.teach import TeachConfig, load_teach_config

    source = f"config {params.config}" if params.config else "config config/ltr2.yaml"

    def load(overrides: dict[str, Any]) -> Any:
        return load_teach_config(params.config or None, overrides)

    base = list(params.overrides.items())
    try:
        check_config(load, base, model=TeachConfig, section="teach", source=source, flag="~overrides")
        # the dedicated parameters win over ~overrides; each is named in its own refusal
        for key, name, value in (("odometry.source", "~odometry", params.odometry),
                                 ("selection", "~selection", params.selection),
                                 ("checkpoint", "~checkpoint", params.checkpoint)):
            if value.strip():
                check_config(load, [*base, Override(key, value.strip(), value.strip())], model=TeachConfig,
                             section="teach", source=source, flag=name)
        cfg = load(params.teach_overrides())
    except ConfigError as exc:
        raise ValueError(str(exc)) from None
    except OSError as exc:
        raise ValueError(f"~config {params.config}: {exc.strerror or exc}") from None
    _check_teach_checkpoint(cfg, "~checkpoint" if params.checkpoint.strip() else "teach.checkpoint")
    return cfg


def _check_teach_checkpoint(cfg: Any, name: str) -> None:
    """A learned stage-1 method's checkpoint must load (``ltr2_cmr.cmr.checkpoint.check_checkpoint``)."""
    from ltr2_cmr.registration import LEARNED_METHODS

    if cfg.registration_method not in LEARNED_METHODS:
        return
    from ltr2_cmr.cmr.checkpoint import CheckpointError, check_checkpoint
    from ltr2_cmr.registration.cmr import SHIPPED_CHECKPOINT

    path = Path(cfg.checkpoint) if cfg.checkpoint else SHIPPED_CHECKPOINT.with_name(
        LEARNED_METHODS[cfg.registration_method])
    if not path.is_file():
        raise ValueError(f"{name} {path}: no such file")
    try:
        check_checkpoint(path, use_intensity=False if cfg.registration_method == "cmr-no-intensity" else None)
    except CheckpointError as exc:
        raise ValueError(f"{name} {exc}") from None


# ---------------------------------------------------------------------------------- recorder


try:  # loaded here, not in the forked child (which should only call into it)
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):  # not Linux
    _PRCTL = None
_PR_SET_PDEATHSIG = 1
_SIGINT = int(signal.SIGINT)


def _die_with_parent() -> None:
    """In the recorder's process between fork and exec: SIGINT it when this node dies (even
    by SIGKILL), so the recorder closes its bag instead of recording forever."""
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, _SIGINT)


def _record_executable() -> list[str]:
    """rosbag's C++ recorder itself: the ``rosbag record`` Python wrapper of Debian's rosbag
    dies with a traceback on SIGINT before its child has closed the bag (it calls the
    previous handler, which may be ``SIG_IGN``), so waiting for the wrapper proves nothing."""
    try:
        from roslib.packages import find_node

        found = find_node("rosbag", "record")
        if found:
            return [found[0]]
    except Exception:  # noqa: BLE001 - fall back to the wrapper
        pass
    return ["rosbag", "record"]


class BagRecorder:
    """``rosbag record -O BAG TOPICS`` in its own process group; ``stop`` leaves an indexed bag."""

    def __init__(self, bag: Path, topics: Sequence[str], compression: str, node_name: str) -> None:
        self.bag = Path(bag)
        self.active = self.bag.with_name(self.bag.name + ".active")
        self.topics = list(topics)
        self.compression = compression
        self.node_name = node_name  # base name; the recorder lives in this node's namespace
        self.proc: subprocess.Popen | None = None

    def command(self) -> list[str]:
        cmd = [*_record_executable(), "-O", str(self.bag), "--tcpnodelay"]
        if self.compression != "none":
            cmd.append(f"--{self.compression}")
        return [*cmd, *self.topics, f"__name:={self.node_name}"]

    def start(self) -> None:
        self.proc = subprocess.Popen(self.command(), start_new_session=True, preexec_fn=_die_with_parent,
                                     stdin=subprocess.DEVNULL)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def _signal(self, sig: int) -> None:
        assert self.proc is not None
        try:
            os.killpg(self.proc.pid, sig)  # the group: rosbag's wrapper (if used) and the recorder
        except ProcessLookupError:
            pass

    def stop(self, timeout_s: float) -> int | None:
        """SIGINT, wait ``timeout_s``; then SIGTERM, then SIGKILL. Returns the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self._signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                rospy.logwarn("ltr2 teach: rosbag record did not stop within %.0f s of SIGINT; SIGTERM", timeout_s)
                self._signal(signal.SIGTERM)
                try:
                    self.proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    rospy.logwarn("ltr2 teach: rosbag record ignores SIGTERM; SIGKILL (the bag stays .active)")
                    self._signal(signal.SIGKILL)
                    self.proc.wait(5.0)
        # the recorder renames BAG.active to BAG after writing the index; give a slow disk a moment
        deadline = time.monotonic() + 2.0
        while self.active.exists() and not self.bag.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.proc.returncode


def reindex_active(bag: Path) -> None:
    """Turn a left-over ``BAG.active`` (recorder killed) into an indexed ``BAG``."""
    active = bag.with_name(bag.name + ".active")
    with tempfile.TemporaryDirectory(prefix=".ltr2-reindex-", dir=bag.parent) as tmp:
        proc = subprocess.run(["rosbag", "reindex", "--output-dir", tmp, str(active)], capture_output=True, text=True)
        fixed = Path(tmp) / active.name
        if proc.returncode != 0 or not fixed.is_file():
            why = " ".join((proc.stderr or proc.stdout or f"exit {proc.returncode}").split())[-300:]
            raise TeachNodeError(f"rosbag reindex {active} failed: {why}")
        os.replace(fixed, bag)
    active.unlink()


# ---------------------------------------------------------------------------------- the node


class TeachNode:
    """Records while the person drives, then builds the route (see the module docstring)."""

    def __init__(self, params: TeachNodeParams) -> None:
        from ltr2_core.sensors import load_sensor_config
        from ltr2_ros.teach import teach_radar_topic

        self.p = params
        self.bag = Path(params.bag)
        self.route = Path(params.route)
        self.t0 = time.monotonic()
        self._lock = threading.Lock()
        self._status: dict[str, Any] = {"state": "starting", "bag": str(self.bag), "route": str(self.route),
                                        "message": "", "nodes": None, "length_m": None, "storage_mb": None,
                                        "lidar_frames": None, "elapsed_s": 0.0}
        self._status_pub = rospy.Publisher("~status", String, queue_size=1, latch=True)
        self._finish = threading.Event()
        self._finish_reason = ""
        self._lidar_count = 0
        self._lidar_last = 0.0
        self.recorder: BagRecorder | None = None
        self._build_started = False

        self.cfg = checked_teach_config(params)
        self._check_selection()
        sensors = load_sensor_config()
        self.lidar_topic = self.cfg.lidar_topic or sensors.lidar.topic
        self.radar_topic = teach_radar_topic(self.cfg, sensors)
        self._preflight()

        self._srv = rospy.Service("~finish", Trigger, self._on_finish)
        self._sub = None
        if not params.rebuild_only and params.idle_finish_s > 0.0:
            self._sub = rospy.Subscriber(self.lidar_topic, rospy.AnyMsg, self._on_lidar, queue_size=10)

    # ------------------------------------------------------------------ checks

    def _check_selection(self) -> None:
        from ltr2_ros.teach import TeachError, parse_selection

        try:
            parse_selection(self.cfg.selection)
        except TeachError as exc:
            raise ValueError(str(exc)) from None

    def _preflight(self) -> None:
        """Everything that would make the build fail for sure, before anybody drives."""
        p = self.p
        if self.route.exists() and not self._incomplete_route():
            if not p.overwrite:
                raise ValueError(f"route {self.route} already exists (overwrite:=true replaces it)")
            if not self._is_route_or_empty():
                raise ValueError(f"{self.route} exists and is not an LTR2 route; refusing to overwrite it")
        try:
            self.route.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"cannot create {self.route.parent}: {exc.strerror or exc}") from None
        if p.rebuild_only:
            if not self.bag.is_file() and not self.bag.with_name(self.bag.name + ".active").is_file():
                raise ValueError(f"~rebuild_only: no teach bag at {self.bag}")
            return
        resolved = {rosgraph.names.resolve_name(t, rospy.get_namespace()) for t in p.topics}
        needed = [self.lidar_topic, self.radar_topic, "/tf_static"]
        if self.cfg.odometry.topic:
            needed.append(self.cfg.odometry.topic)
        missing = [t for t in needed if t not in resolved]
        if missing:
            raise ValueError(f"~topics lacks {', '.join(missing)}, which the route is built from "
                             f"(topics: {', '.join(p.topics)})")
        active = self.bag.with_name(self.bag.name + ".active")
        for f in (self.bag, active):
            if f.exists():
                if not p.overwrite:
                    raise ValueError(f"teach bag {f} already exists (overwrite:=true replaces it, "
                                     f"rebuild_only:=true builds the route from it)")
                if not f.is_file():
                    raise ValueError(f"teach bag {f} exists and is not a file")
        try:
            self.bag.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=self.bag.parent, prefix=".ltr2-probe-"):
                pass
        except OSError as exc:
            raise ValueError(f"cannot write {self.bag}: {exc.strerror or exc}") from None
        if p.overwrite:
            for f in (self.bag, active):
                f.unlink(missing_ok=True)

    def _is_route_or_empty(self) -> bool:
        """What the route database agrees to replace (``overwrite``): a route or an empty file."""
        from ltr2_gtsam.route_db import Route, RouteError

        try:
            if self.route.is_file() and self.route.stat().st_size == 0:
                return True
            with Route.open(self.route):
                return True
        except (RouteError, OSError):
            return False

    def _incomplete_route(self) -> bool:
        """An LTR2 route left incomplete by an interrupted build: replacing it loses nothing."""
        from ltr2_gtsam.route_db import Route, RouteError

        try:
            with Route.open(self.route) as r:
                return not r.complete
        except (RouteError, OSError):
            return False

    # ------------------------------------------------------------------ status

    def set_status(self, state: str | None = None, message: str | None = None, **fields: Any) -> None:
        with self._lock:
            if state is not None:
                self._status["state"] = state
            if message is not None:
                self._status["message"] = " ".join(str(message).split())
            self._status.update(fields)
            if self._sub is not None:
                self._status["lidar_frames"] = self._lidar_count
            self._status["elapsed_s"] = round(time.monotonic() - self.t0, 1)
            text = json.dumps(self._status)
        self._status_pub.publish(String(data=text))

    @property
    def state(self) -> str:
        with self._lock:
            return str(self._status["state"])

    # ------------------------------------------------------------------ callbacks

    def _on_lidar(self, _msg: Any) -> None:
        self._lidar_count += 1
        self._lidar_last = time.monotonic()

    def _on_finish(self, _req: Any) -> TriggerResponse:
        state = self.state
        if state in ("done", "failed"):
            with self._lock:
                message = self._status["message"]
            return TriggerResponse(success=state == "done", message=f"{state}: {message}")
        if state == "building" or self._finish.is_set():
            return TriggerResponse(success=True, message=f"building: already building {self.route}")
        self._finish_reason = "~finish called"
        self._finish.set()
        return TriggerResponse(success=True, message=f"building the route {self.route} from {self.bag} "
                                                     f"(watch {rospy.resolve_name('~status')})")

    # ------------------------------------------------------------------ recording

    def _recorder_name(self) -> str:
        return rosgraph.names.ns_join(rospy.get_namespace(), self.recorder.node_name)

    def _recorder_subscribed(self) -> bool:
        """The master lists the recorder as a subscriber of every topic."""
        try:
            _, subs, _ = rosgraph.Master(rospy.get_name()).getSystemState()
        except Exception:  # noqa: BLE001 - the master is busy; try again
            return False
        name = self._recorder_name()
        have = {topic for topic, nodes in subs if name in nodes}
        return all(rosgraph.names.resolve_name(t, rospy.get_namespace()) in have for t in self.p.topics)

    def _record(self) -> None:
        """Start the recorder and wait until a finish request (or the LiDAR going silent)."""
        p = self.p
        base = rospy.get_name().rsplit("/", 1)[-1]
        self.recorder = BagRecorder(self.bag, p.topics, p.compression, f"{base}_record")
        self.recorder.start()
        rospy.loginfo("ltr2 teach: recording %d topics to %s (%s): %s", len(p.topics), self.bag, p.compression,
                      " ".join(p.topics))
        deadline = time.monotonic() + p.startup_timeout_s
        while not self._recorder_subscribed():
            if not self.recorder.running:
                raise TeachNodeError(f"rosbag record exited at start (exit status {self.recorder.returncode})")
            if self._finish.is_set():
                break
            if time.monotonic() > deadline:
                rospy.logwarn("ltr2 teach: the recorder has not subscribed every topic after %.0f s; "
                              "recording anyway", p.startup_timeout_s)
                break
            time.sleep(0.1)
        how = f"rosservice call {rospy.resolve_name('~finish')}"
        if p.idle_finish_s > 0.0:
            how += f", or stop the LiDAR ({self.lidar_topic}) for {p.idle_finish_s:g} s"
        self.set_status("recording", f"recording to {self.bag}; finish with {how}")
        rospy.loginfo("ltr2 teach: drive the route; when done: %s", how)
        last_report = time.monotonic()
        while not self._finish.wait(0.2):
            now = time.monotonic()
            if not self.recorder.running:
                why = f"rosbag record exited unexpectedly (exit status {self.recorder.returncode})"
                self._ensure_indexed(why)
                raise TeachNodeError(f"{why}; {self.bag} holds what was recorded")
            if p.idle_finish_s > 0.0 and self._lidar_count > 0 and now - self._lidar_last > p.idle_finish_s:
                self._finish_reason = f"no LiDAR message on {self.lidar_topic} for {p.idle_finish_s:g} s"
                self._finish.set()
                break
            if now - last_report >= 5.0:
                self.set_status()  # refresh lidar_frames and elapsed_s
                last_report = now
            if rospy.is_shutdown():
                raise KeyboardInterrupt
        rospy.loginfo("ltr2 teach: finishing (%s)", self._finish_reason)

    def _stop_recorder(self) -> None:
        """Stop the recorder; ``self.bag`` is then an indexed bag (or TeachNodeError)."""
        if self.recorder is None:
            return
        rc = self.recorder.stop(self.p.stop_timeout_s)
        self._ensure_indexed(f"rosbag record ended with exit status {rc}")

    def _ensure_indexed(self, why: str = "") -> None:
        active = self.bag.with_name(self.bag.name + ".active")
        if active.exists() and not self.bag.exists():
            rospy.logwarn("ltr2 teach: %s is not indexed (%s); rosbag reindex", active, why or "left .active")
            reindex_active(self.bag)
        if not self.bag.is_file():
            raise TeachNodeError(f"rosbag record wrote no bag at {self.bag} ({why})")

    def _count_lidar(self) -> int:
        from ltr2_cmr import bagio
        from ltr2_core.frames import FrameError

        try:
            with bagio.Bag(self.bag) as b:
                index = b.index()
        except FrameError as exc:
            raise TeachNodeError(str(exc)) from None
        return index[self.lidar_topic].count if self.lidar_topic in index else 0

    # ------------------------------------------------------------------ building

    def _heartbeat(self, stop: threading.Event, phase: list[str]) -> None:
        while not stop.wait(30.0):
            rospy.loginfo("ltr2 teach: still building (%s, %.0f s)", phase[0], time.monotonic() - self._build_t0)
            self.set_status()

    def _build(self) -> dict:
        from ltr2_ros.teach import build_route

        n = self._count_lidar()
        self.set_status(lidar_frames=n)
        if n < self.p.min_frames:
            raise TeachNodeError(f"{self.bag} has {n} LiDAR frame(s) on {self.lidar_topic}, fewer than "
                                 f"min_frames={self.p.min_frames}; was the LiDAR driver running?")
        overwrite = self.p.overwrite or self._incomplete_route()
        self.set_status("building", f"building {self.route} from {self.bag} ({n} LiDAR frames, "
                                    f"odometry {self.cfg.odometry.source}, selection {self.cfg.selection})")
        rospy.loginfo("ltr2 teach: building %s from %s (%d LiDAR frames)", self.route, self.bag, n)
        phase = ["starting"]
        stop = threading.Event()
        self._build_t0 = time.monotonic()
        beat = threading.Thread(target=self._heartbeat, args=(stop, phase), daemon=True)
        beat.start()

        def log(line: str) -> None:
            phase[0] = line
            rospy.loginfo("ltr2 teach: %s", line)

        self._build_started = True
        try:
            return build_route(self.bag, self.route, self.cfg, overwrite=overwrite, progress=False, log=log)
        finally:
            stop.set()

    def _fail(self, message: str) -> int:
        overwrite = self.route.exists()
        self.set_status("failed", message)
        rospy.logerr("ltr2 teach: FAILED: %s", message)
        if self.bag.is_file() or self.bag.with_name(self.bag.name + ".active").is_file():
            cmds = self.p.rebuild_commands(overwrite)
            rospy.logerr("ltr2 teach: the bag %s is kept; fix the cause, then build the route with\n    %s\n"
                         "  or\n    %s", self.bag, *cmds)
        return 1

    def run(self) -> int:
        """Record (unless ``~rebuild_only``), build, report; the exit status of the node."""
        from ltr2_core.frames import FrameError
        from ltr2_gtsam.route_db import RouteError
        from ltr2_ros.teach import TeachError

        try:
            if self.p.rebuild_only:
                self.set_status("building", f"rebuilding {self.route} from {self.bag}")
                self._ensure_indexed()
            else:
                self.set_status("starting", f"starting rosbag record into {self.bag}")
                self._record()
                self.set_status("building", "stopping the recorder")
                self._stop_recorder()
            info = self._build()
        except (TeachError, RouteError, FrameError, TeachNodeError) as exc:
            return self._fail(str(exc))
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # noqa: BLE001 - a bug: still report it in one line, keep the bag
            rospy.logerr("ltr2 teach: unexpected error:\n%s", traceback.format_exc())
            return self._fail(f"{type(exc).__name__}: {exc}")
        msg = (f"route {self.route}: {info['nodes']} nodes, {info['length_m']:.1f} m, "
               f"{info['storage_mb']:.2f} MB, built in {info.get('build_s', 0):.0f} s")
        self.set_status("done", msg, nodes=info["nodes"], length_m=info["length_m"], storage_mb=info["storage_mb"])
        rospy.loginfo("ltr2 teach: done: %s (selection %s, odometry %s); the bag %s is kept", msg,
                      info.get("selection"), self.cfg.odometry.source, self.bag)
        return 0

    def on_interrupt(self) -> int:
        """Ctrl-C / SIGTERM: close the bag cleanly; never build here (roslaunch escalates to SIGKILL)."""
        for sig in (signal.SIGINT, signal.SIGTERM):  # one clean stop; roslaunch's SIGKILL still ends it
            signal.signal(sig, signal.SIG_IGN)
        state = self.state
        if state in ("done", "failed"):
            return 0 if state == "done" else 1
        active = self.bag.with_name(self.bag.name + ".active")
        if self._build_started:
            cmds = self.p.rebuild_commands(self.route.exists())
            message = f"interrupted while building: {self.route} is incomplete or missing; the bag is kept"
            self.set_status("failed", message)
            rospy.logwarn("ltr2 teach: %s. Rebuild the route with\n    %s\n  or\n    %s", message, *cmds)
            return 130
        if self.recorder is not None:
            rospy.logwarn("ltr2 teach: interrupted before finish; stopping rosbag record")
            self.recorder.stop(min(self.p.stop_timeout_s, 8.0))
        if self.bag.is_file():
            closed = f"the bag {self.bag} is closed and indexed"
        elif active.is_file():
            closed = f"the bag {active} was not closed (rebuild_only:=true reindexes it)"
        else:
            closed = "no bag was written"
        message = f"interrupted before finish: the route was NOT built; {closed}"
        self.set_status("failed", message)
        if self.bag.is_file() or active.is_file():
            cmds = self.p.rebuild_commands(self.route.exists())
            rospy.logwarn("ltr2 teach: %s. Build the route with\n    %s\n  or\n    %s", message, *cmds)
        else:
            rospy.logwarn("ltr2 teach: %s", message)
        return 130


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main() -> None:
    """Entry point of ``rosrun ltr2_ros teach_node`` (remapping arguments from sys.argv)."""
    # The node handles SIGINT/SIGTERM itself: the build runs in this thread and must be
    # abortable, and the recorder must be stopped before the node goes (see module doc).
    rospy.init_node(NODE_NAME, disable_signals=True)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    sys.exit(_run())


def _run() -> int:
    node = None
    try:
        try:
            node = TeachNode(TeachNodeParams.from_ros())
        except ValueError as exc:  # bad parameters: one line, before anything is recorded
            rospy.logfatal("ltr2 teach: %s", exc)
            pub = rospy.Publisher("~status", String, queue_size=1, latch=True)
            pub.publish(String(data=json.dumps({"state": "failed", "message": " ".join(str(exc).split())})))
            time.sleep(1.0)
            return 2
        rc = node.run()
        if node.p.exit_on_done:
            time.sleep(1.0)  # let the latched final status reach its subscribers
            return rc
        rospy.loginfo("ltr2 teach: exit_on_done is false; staying up (Ctrl-C to quit)")
        while not rospy.is_shutdown():
            time.sleep(0.2)
        return rc
    except KeyboardInterrupt:
        return node.on_interrupt() if node is not None else 130
    finally:
        rospy.signal_shutdown("ltr2 teach finished")
