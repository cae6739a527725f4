"""The live ROS 1 face of the simulated campus: a thin adapter around ``Simulator``.

``SimNode`` owns a :class:`ltr2_sim.simulator.Simulator`, advances it in fixed steps of
sim time, and publishes every event it returns with the real drivers' topics and layouts
(:mod:`ltr2_sim.ros_messages`). It holds no simulation logic.

Private parameters (launch ``<arg>``s of ``launch/sim.launch``):

===========================  ==========  ===================================================
``~scenario``                ``smoke``   scenario name
``~seed``                    ``0``       world and noise seed
``~length``                  ``0``       route length in metres; ``<= 0``: scenario default
``~phase``                   ``teach``   ``teach`` / ``repeat`` / ... (scenario variant)
``~driver``                  ``pilot``   ``pilot`` (scripted teach drive) or ``cmd_vel``
                                         (the base follows ``/cmd_vel``)
``~rate``                    ``1.0``     realtime factor; ``0``: as fast as possible
``~lockstep``                ``false``   wait for ``/ltr2/frame_ack`` after each radar frame
``~lockstep_timeout_s``      ``5.0``     wall seconds to wait for one ack
``~lockstep_startup_s``      ``30.0``    wall seconds to wait for a consumer at start
``~lockstep_settle_s``       ``0.005``   wall pause after an ack (see the contract)
``~exit_on_finish``          ``false``   shut the node down when the route is done
``~stream_after_finish``     ``true``    keep simulating the stopped robot after the end
``~hold_on_finish``          ``true``    ``cmd_vel`` driver: stop the base at the route's end and
                                         ignore ``/cmd_vel`` from then on; ``false``: the base
                                         keeps following ``/cmd_vel`` (and lockstep goes on), so
                                         the controller decides where the repeat ends
``~clock_hz``                ``100``     sim-time step and ``/clock`` rate (Hz of sim time)
``~lidar_layout``            ``""``      ``XYZIRT`` / ``XYZI``; ``""``: the sim's config
``~lidar_width_is_rings``    (config)    rslidar_sdk ``ros_send_by_rows: false`` layout
``~wall_stamps``             (auto)      stamp with wall time; default: not /use_sim_time
===========================  ==========  ===================================================

Topics: ``/rslidar_points`` (PointCloud2), ``/radar_enhanced_pcl`` (PointCloud),
``/radar_enhanced_pcl2`` (PointCloud2), ``/odom`` (Odometry), ``/tf``, ``/tf_static``
(latched), ``/ground_truth/odom`` (Odometry, evaluation only), ``/sim/path`` (Path,
latched), ``/sim/status`` (String, latched: ``starting``, ``waiting_for_consumer``,
``running``, ``finished``; repeated at 1 Hz), and ``/clock`` when ``/use_sim_time`` is
true. Subscribes ``/cmd_vel`` (Twist; ``linear.x``, ``angular.z``) when ``~driver`` is
``cmd_vel``, and ``/ltr2/frame_ack`` (``std_msgs/Header``) when ``~lockstep`` is true.

Time. With ``/use_sim_time`` true the node *is* the clock: it advances the simulator by
``1/clock_hz`` s of sim time per step, publishes ``/clock`` (the step's end time) and then
the events of that step, whose stamps are therefore never ahead of ``/clock``. Message
stamps are ``types.SIM_EPOCH + sim seconds``. ``~rate`` paces steps against the wall
clock; when the simulator cannot keep up, sim time simply runs slower (the node re-anchors
instead of bursting to catch up), so every rate measured in ROS time stays exact. With
``/use_sim_time`` false no ``/clock`` is published and stamps are the wall time at start
plus sim seconds (``~wall_stamps``), so tf works for wall-clock consumers at rate 1.

Lockstep contract (``~lockstep: true``), for closed-loop runs that give the same result on
a slow or a fast machine:

1. At start the node publishes ``/tf_static``, ``/sim/path`` and ``/clock`` at t=0 and
   waits (up to ``~lockstep_startup_s`` wall seconds, status ``waiting_for_consumer``)
   until a consumer is connected: some node publishes on ``/ltr2/frame_ack`` and some node
   subscribes to ``/radar_enhanced_pcl`` or ``/radar_enhanced_pcl2``. A consumer should
   subscribe to the radar before it advertises the ack topic.
2. After publishing each radar frame (``/radar_enhanced_pcl`` and ``/radar_enhanced_pcl2``,
   same stamp) sim time stops: no ``/clock`` tick, no further events, until a
   ``std_msgs/Header`` arrives on ``/ltr2/frame_ack`` whose ``stamp`` equals that frame's
   header stamp (an ack of a later stamp also releases it: acks are monotone).
3. The consumer processes the frame, publishes its ``/cmd_vel`` for that frame *first*,
   then the ack. TCPROS gives no ordering across topics, so after the ack the node pauses
   ``~lockstep_settle_s`` wall seconds to let that ``/cmd_vel`` land; the command takes
   effect from the next sim step.
4. If no ack comes within ``~lockstep_timeout_s`` wall seconds the node logs a warning and
   continues (the run is then no longer deterministic). While no consumer is connected
   (it died or never came), frames are not waited for; a throttled warning says so.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import rospy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry, Path
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud, PointCloud2
from std_msgs.msg import Header, String
from tf2_msgs.msg import TFMessage

from ltr2_core.validate import as_bool, param_number

from . import ros_messages as rm
from .types import SIM_EPOCH, RadarScan

CMD_VEL_TOPIC = "/cmd_vel"
ACK_TOPIC = "/ltr2/frame_ack"
STATUS_TOPIC = "/sim/status"
CLOCK_TOPIC = "/clock"
DRIVERS = {"pilot": "pilot", "cmd_vel": "external", "external": "external"}


@dataclass
class SimNodeParams:
    """The node's parameters; :meth:`from_ros` reads them from the parameter server."""

    scenario: str = "smoke"
    seed: int = 0
    length_m: float | None = None
    phase: str = "teach"
    driver: str = "pilot"
    rate: float = 1.0
    lockstep: bool = False
    lockstep_timeout_s: float = 5.0
    lockstep_startup_s: float = 30.0
    lockstep_settle_s: float = 0.005
    exit_on_finish: bool = False
    stream_after_finish: bool = True
    hold_on_finish: bool = True
    clock_hz: float = 100.0
    lidar_layout: str = ""
    lidar_width_is_rings: bool | None = None
    use_sim_time: bool = True
    wall_stamps: bool | None = None

    def __post_init__(self) -> None:
        """Every parameter checked (type, finite, range); a ValueError of one line names it."""
        if self.driver not in DRIVERS:
            raise ValueError(f"~driver must be one of pilot, cmd_vel (got {self.driver!r})")
        self.seed = param_number("~seed", self.seed, int, ge=0)
        self.rate = param_number("~rate", self.rate, ge=0.0, le=1000.0)  # 0: as fast as possible
        self.clock_hz = param_number("~clock_hz", self.clock_hz, gt=0.0, le=10000.0)
        self.lockstep_timeout_s = param_number("~lockstep_timeout_s", self.lockstep_timeout_s, gt=0.0, le=3600.0)
        self.lockstep_startup_s = param_number("~lockstep_startup_s", self.lockstep_startup_s, ge=0.0, le=3600.0)
        self.lockstep_settle_s = param_number("~lockstep_settle_s", self.lockstep_settle_s, ge=0.0, le=10.0)
        if self.length_m is not None:  # 0 or absent: the scenario's own length
            self.length_m = param_number("~length", self.length_m, ge=0.0, le=100_000.0) or None

    @classmethod
    def from_ros(cls) -> SimNodeParams:
        d = cls()
        width = rospy.get_param("~lidar_width_is_rings", None)
        wall = rospy.get_param("~wall_stamps", None)
        return cls(
            scenario=str(rospy.get_param("~scenario", d.scenario)),
            seed=rospy.get_param("~seed", d.seed),
            length_m=rospy.get_param("~length", 0.0),
            phase=str(rospy.get_param("~phase", d.phase)),
            driver=str(rospy.get_param("~driver", d.driver)),
            rate=rospy.get_param("~rate", d.rate),
            lockstep=as_bool(rospy.get_param("~lockstep", d.lockstep), "~lockstep"),
            lockstep_timeout_s=rospy.get_param("~lockstep_timeout_s", d.lockstep_timeout_s),
            lockstep_startup_s=rospy.get_param("~lockstep_startup_s", d.lockstep_startup_s),
            lockstep_settle_s=rospy.get_param("~lockstep_settle_s", d.lockstep_settle_s),
            exit_on_finish=as_bool(rospy.get_param("~exit_on_finish", d.exit_on_finish), "~exit_on_finish"),
            stream_after_finish=as_bool(rospy.get_param("~stream_after_finish", d.stream_after_finish),
                                        "~stream_after_finish"),
            hold_on_finish=as_bool(rospy.get_param("~hold_on_finish", d.hold_on_finish), "~hold_on_finish"),
            clock_hz=rospy.get_param("~clock_hz", d.clock_hz),
            lidar_layout=str(rospy.get_param("~lidar_layout", d.lidar_layout)),
            lidar_width_is_rings=None if width in (None, "") else as_bool(width, "~lidar_width_is_rings"),
            use_sim_time=as_bool(rospy.get_param("/use_sim_time", False), "/use_sim_time"),
            wall_stamps=None if wall in (None, "") else as_bool(wall, "~wall_stamps"),
        )


def _default_simulator_factory(**kwargs: Any) -> Any:
    from .simulator import Simulator

    return Simulator(**kwargs)


class SimNode:
    """Publishes a running :class:`Simulator` on the real drivers' topics (see module doc)."""

    def __init__(
        self,
        params: SimNodeParams,
        simulator_factory: Callable[..., Any] = _default_simulator_factory,
    ) -> None:
        self.p = params
        self._status_pub = rospy.Publisher(STATUS_TOPIC, String, queue_size=10, latch=True)
        self._set_status("starting")
        self._clock_pub = (
            rospy.Publisher(CLOCK_TOPIC, Clock, queue_size=10) if params.use_sim_time else None
        )
        self.epoch = SIM_EPOCH
        self._clock_t = 0.0
        # Building the world can take a while: meanwhile hold /clock at t=0, so nodes that
        # wait for sim time (publishtest, tf listeners) see a clock instead of none.
        building = threading.Event()
        heartbeat = threading.Thread(target=self._hold_clock, args=(building,), daemon=True)
        heartbeat.start()
        t0 = time.monotonic()
        try:
            self.sim = simulator_factory(
                scenario=params.scenario,
                seed=params.seed,
                length_m=params.length_m,
                phase=params.phase,
                driver=DRIVERS[params.driver],
            )
        finally:
            building.set()
            heartbeat.join()
        build_s = time.monotonic() - t0
        # one step is 1/clock_hz, but never less than one physics step of the simulator
        sim_cfg = getattr(self.sim, "cfg", None) or getattr(self.sim, "config", None)
        self.dt = max(1.0 / params.clock_hz, float(getattr(sim_cfg, "physics_dt_s", 0.0)))
        self.epoch = self._choose_epoch()
        self.lidar_layout, self.lidar_width_is_rings = self._lidar_layout()
        self.external = DRIVERS[params.driver] == "external"

        self._pubs: dict[str, rospy.Publisher] = {
            rm.LIDAR_TOPIC: rospy.Publisher(rm.LIDAR_TOPIC, PointCloud2, queue_size=10),
            rm.RADAR_PCL_TOPIC: rospy.Publisher(rm.RADAR_PCL_TOPIC, PointCloud, queue_size=50),
            rm.RADAR_PCL2_TOPIC: rospy.Publisher(rm.RADAR_PCL2_TOPIC, PointCloud2, queue_size=50),
            rm.ODOM_TOPIC: rospy.Publisher(rm.ODOM_TOPIC, Odometry, queue_size=100),
            rm.TF_TOPIC: rospy.Publisher(rm.TF_TOPIC, TFMessage, queue_size=100),
            rm.GROUND_TRUTH_TOPIC: rospy.Publisher(rm.GROUND_TRUTH_TOPIC, Odometry, queue_size=100),
        }
        self._tf_static_pub = rospy.Publisher(
            rm.TF_STATIC_TOPIC, TFMessage, queue_size=1, latch=True
        )
        self._path_pub = rospy.Publisher(rm.PATH_TOPIC, Path, queue_size=1, latch=True)

        # /cmd_vel: the callback only records the latest command; the main loop applies it
        # between steps, so the Simulator is only ever touched from one thread.
        self._cmd_lock = threading.Lock()
        self._cmd: tuple[float, float] | None = None
        self._cmd_sub = (
            rospy.Subscriber(
                CMD_VEL_TOPIC, Twist, self._on_cmd_vel, queue_size=10, tcp_nodelay=True
            )
            if self.external
            else None
        )

        self._ack_cond = threading.Condition()
        self._last_ack_ns = -1
        self._ack_sub = (
            rospy.Subscriber(ACK_TOPIC, Header, self._on_ack, queue_size=100, tcp_nodelay=True)
            if params.lockstep
            else None
        )

        self.finished = False
        self._sim_stopped = False  # after the end: only /clock advances
        self._clock_t = float(self.sim.time)
        self._last_status_wall = 0.0
        self._status = "starting"
        path = np.asarray(self.sim.path_xyz, dtype=np.float64).reshape(-1, 3)
        route_m = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        length = f"{params.length_m:.0f} m requested" if params.length_m else "scenario default"
        if params.use_sim_time:
            clock = f"/clock at {1.0 / self.dt:g} Hz of sim time"
        else:
            wall = self.epoch != SIM_EPOCH
            clock = "no /clock, " + ("wall-clock stamps" if wall else "sim stamps")
        rospy.loginfo(
            "ltr2 sim: scenario %s, seed %d, phase %s, route %.1f m (%s), %d path points; "
            "driver %s, rate %s, lockstep %s, %s; lidar %s, width = %s; built in %.1f s",
            params.scenario, params.seed, params.phase, route_m, length, len(path),
            params.driver, "max" if params.rate == 0 else f"{params.rate:g}x",
            f"on (ack timeout {params.lockstep_timeout_s:g} s)" if params.lockstep else "off",
            clock, self.lidar_layout, "rings" if self.lidar_width_is_rings else "columns", build_s,
        )

    # ------------------------------------------------------------------ setup helpers

    def _choose_epoch(self) -> float:
        wall = self.p.wall_stamps if self.p.wall_stamps is not None else not self.p.use_sim_time
        return time.time() - float(self.sim.time) if wall else SIM_EPOCH

    def _lidar_layout(self) -> tuple[str, bool]:
        sim_cfg = getattr(self.sim, "cfg", None) or getattr(self.sim, "config", None)
        cfg = getattr(sim_cfg, "lidar", None)  # the sensor file's layout, unless overridden
        layout = self.p.lidar_layout or getattr(cfg, "layout", "XYZIRT")
        width = self.p.lidar_width_is_rings
        if width is None:
            width = bool(getattr(cfg, "width_is_rings", True))
        return layout, width

    # ------------------------------------------------------------------ callbacks

    def _on_cmd_vel(self, msg: Twist) -> None:
        with self._cmd_lock:
            self._cmd = (float(msg.linear.x), float(msg.angular.z))

    def _on_ack(self, msg: Header) -> None:
        ns = msg.stamp.to_nsec()
        with self._ack_cond:
            if ns > self._last_ack_ns:
                self._last_ack_ns = ns
            self._ack_cond.notify_all()

    # ------------------------------------------------------------------ publishing

    def _set_status(self, status: str) -> None:
        self._status = status
        self._status_pub.publish(String(data=status))
        self._last_status_wall = time.monotonic()

    def _hold_clock(self, done: threading.Event) -> None:
        while not done.wait(0.1) and not rospy.is_shutdown():
            self._publish_clock(self._clock_t)

    def _publish_clock(self, t: float) -> None:
        self._clock_t = t
        if self._clock_pub is not None:
            self._clock_pub.publish(rm.clock_msg(t, self.epoch))

    def _publish_static(self) -> None:
        t = float(self.sim.time)
        self._tf_static_pub.publish(
            rm.static_tf_msg(self.sim.extrinsics, self.sim.T_world_odom, t, self.epoch)
        )
        self._path_pub.publish(rm.path_msg(self.sim.path_xyz, t, self.epoch))

    def _publish_events(self, events: list[Any]) -> None:
        for ev in events:
            for topic, msg in rm.event_messages(
                ev,
                epoch=self.epoch,
                lidar_layout=self.lidar_layout,
                lidar_width_is_rings=self.lidar_width_is_rings,
            ):
                self._pubs[topic].publish(msg)
            if self.p.lockstep and isinstance(ev, RadarScan) and not self._holding:
                self._wait_for_ack(rm.stamp_from_sim(ev.stamp, self.epoch))

    # ------------------------------------------------------------------ lockstep

    def _consumer_connected(self) -> bool:
        """Someone publishes acks and someone receives radar frames."""
        assert self._ack_sub is not None
        radar = (self._pubs[rm.RADAR_PCL_TOPIC].get_num_connections()
                 + self._pubs[rm.RADAR_PCL2_TOPIC].get_num_connections())
        return self._ack_sub.get_num_connections() > 0 and radar > 0

    def _wait_for_consumer(self) -> None:
        assert self._ack_sub is not None
        self._set_status("waiting_for_consumer")
        deadline = time.monotonic() + self.p.lockstep_startup_s
        rospy.loginfo("lockstep: waiting up to %.0f s for a consumer (radar subscriber and "
                      "%s publisher)", self.p.lockstep_startup_s, ACK_TOPIC)
        while not rospy.is_shutdown() and not self._consumer_connected():
            if time.monotonic() > deadline:
                rospy.logwarn("lockstep: no consumer (publisher of %s, subscriber of the radar) "
                              "after %.0f s; starting anyway", ACK_TOPIC,
                              self.p.lockstep_startup_s)
                return
            self._publish_clock(self._clock_t)  # late /clock subscribers see t=0, not nothing
            time.sleep(0.1)

    def _wait_for_ack(self, stamp: rospy.Time) -> None:
        assert self._ack_sub is not None
        if not self._consumer_connected():
            rospy.logwarn_throttle(
                10.0,
                f"lockstep: no consumer (a subscriber of the radar topics that publishes "
                f"{ACK_TOPIC}); not waiting for acks",
            )
            return
        want = stamp.to_nsec()
        deadline = time.monotonic() + self.p.lockstep_timeout_s
        with self._ack_cond:
            while self._last_ack_ns < want and not rospy.is_shutdown():
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    rospy.logwarn(
                        "lockstep: no %s for the radar frame at %.3f s within %.1f s; continuing",
                        ACK_TOPIC, stamp.to_sec(), self.p.lockstep_timeout_s,
                    )
                    return
                self._ack_cond.wait(min(remaining, 0.1))
        if self.p.lockstep_settle_s > 0.0:
            time.sleep(self.p.lockstep_settle_s)

    # ------------------------------------------------------------------ main loop

    def _apply_command(self) -> None:
        if not self.external:
            return
        with self._cmd_lock:
            cmd, self._cmd = self._cmd, None
        if self._holding:
            return
        if cmd is not None:
            self.sim.set_command(*cmd)

    @property
    def _holding(self) -> bool:
        """After the end, with ``~hold_on_finish`` (or the pilot): the base stays stopped."""
        return self.finished and (self.p.hold_on_finish or not self.external)

    def _on_finish(self) -> None:
        self.finished = True
        if self._holding and self.external:
            self.sim.set_command(0.0, 0.0)
        self._set_status("finished")
        rospy.loginfo("ltr2 sim: route finished at sim t=%.2f s", float(self.sim.time))

    def _step(self) -> float:
        """Advance the simulator one step, publish /clock then its events; new sim time."""
        if self.finished and self._sim_stopped:
            t = self._clock_t + self.dt
            self._publish_clock(t)
            return t
        try:
            events = self.sim.advance(self.dt)
        except Exception:
            if not self.finished:
                raise
            rospy.logwarn("ltr2 sim: the simulator cannot advance past the route's end; "
                          "publishing /clock only")
            self._sim_stopped = True
            return self._step()
        t = float(self.sim.time)
        self._publish_clock(t)
        self._publish_events(events)
        return t

    def _sleep_until(self, target: float) -> None:
        while not rospy.is_shutdown():
            remaining = target - time.monotonic()
            if remaining <= 0.0:
                return
            time.sleep(min(remaining, 0.1))

    def run(self) -> None:
        """Publish until shutdown (or until the route is done with ``~exit_on_finish``)."""
        self._publish_static()
        self._publish_clock(float(self.sim.time))
        if self.p.lockstep:
            self._wait_for_consumer()
        self._set_status("running")
        anchor_wall, anchor_sim = time.monotonic(), float(self.sim.time)
        behind_since: float | None = None
        report_wall, report_sim = anchor_wall, anchor_sim
        while not rospy.is_shutdown():
            if not self.finished and self.sim.finished:
                self._on_finish()
                if self.p.exit_on_finish:
                    rospy.signal_shutdown("route finished")
                    break
                # a base still following /cmd_vel must keep being simulated
                self._sim_stopped = self._holding and not self.p.stream_after_finish
                anchor_wall, anchor_sim = time.monotonic(), self._clock_t
            self._apply_command()
            t = self._step()

            now = time.monotonic()
            if now - self._last_status_wall >= 1.0:
                self._set_status(self._status)
            if now - report_wall >= 60.0:
                rospy.loginfo("ltr2 sim: t=%.1f s, %.2fx real time over the last minute",
                              t, (t - report_sim) / (now - report_wall))
                report_wall, report_sim = now, t

            # after the end there is nothing to hurry for: keep /clock at real time
            rate = self.p.rate if (self.p.rate > 0.0 or not self._holding) else 1.0
            if rate <= 0.0:
                continue
            target = anchor_wall + (t - anchor_sim) / rate
            if now - target > 0.25:
                # cannot keep up: let sim time run slower instead of bursting to catch up
                anchor_wall, anchor_sim = now, t
                if behind_since is None:
                    behind_since = now
                elif now - behind_since > 5.0 and not self.p.lockstep:
                    rospy.logwarn_throttle(30.0, f"ltr2 sim runs slower than {rate:g}x real time")
            else:
                if target > now:
                    behind_since = None
                self._sleep_until(target)


def main() -> None:
    """Entry point of ``rosrun ltr2_sim sim_node`` (remapping arguments from sys.argv)."""
    rospy.init_node("ltr2_sim")
    try:  # bad parameters (unknown scenario, bad length, ...) end the node with one line
        params = SimNodeParams.from_ros()
        node = SimNode(params)
    except ValueError as exc:
        rospy.logfatal("ltr2 sim: %s", exc)
        raise SystemExit(2) from None
    try:
        node.run()
    except rospy.ROSInterruptException:
        pass
