"""Sensor faults are frame faults, not mission faults.

A stamp that is no time, far ahead of or behind the clock, out of order; NaN per-point times
or powers; a radar without power; safety settings switched off by ``inf`` or a negative number.
Each fault case: the frame is rejected (or its bad points dropped) with the reason counted, and
the next good frame is processed as usual; only a clock that jumps back resets the repeat, by
itself.
"""

from __future__ import annotations

import math
import struct
from dataclasses import replace
from types import SimpleNamespace as NS

import numpy as np
import pytest
from pydantic import ValidationError
from test_repeat_pipeline import RATE, _drive, _pipeline, _radar_frame

from ltr2_cmr.adapters import StampError, lidar_from_pointcloud2, radar_from_pointcloud
from ltr2_cmr.deskew import deskew
from ltr2_core.frames import FrameError, LidarFrame, RadarFrame
from ltr2_core.se3 import from_xyz_yaw
from ltr2_core.validate import ConfigError, check_config
from ltr2_ros.health import REJECT_REASONS, HealthConfig, HealthMonitor, HealthState
from ltr2_ros.repeat_config import RepeatConfig, load_repeat_config
from ltr2_ros.repeat_node import ReasonLog, RepeatNodeParams, input_counts, status_dict
from ltr2_sim.config import load_sim_config

T0 = 1_700_000_000.0  # a ROS time (the simulator's bags start at such an epoch)
RCFG = load_sim_config().radar


# ----------------------------------------------------------------------------- message builders


def _header(t) -> NS:
    return NS(stamp=NS(to_sec=lambda: t), frame_id="oculii")


def _pcl(n: int = 40, t: float = T0, power=None, seed: int = 0, channels=("Doppler", "Power")) -> NS:
    """A duck-typed sensor_msgs/PointCloud of the Oculii (points and channels)."""
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(5, 30, n), rng.uniform(-10, 10, n), rng.uniform(-1, 3, n)])
    values = {"Doppler": rng.normal(0, 1, n), "Power": rng.uniform(5, 30, n) if power is None else power}
    return NS(header=_header(t), points=[NS(x=a, y=b, z=c) for a, b, c in xyz],
              channels=[NS(name=k, values=list(map(float, values[k]))) for k in channels])


def _xyzirt(times: np.ndarray, t: float = T0) -> NS:
    """A duck-typed rslidar XYZIRT PointCloud2, one point per entry of ``times``."""
    fields = [NS(name=n, offset=o, datatype=d, count=1) for n, o, d in
              (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("timestamp", 18, 8))]
    data = b"".join(struct.pack("<ffffHd", 10.0 + k, 0.5 * k, 0.1, 50.0, 3, float(ts)) for k, ts in enumerate(times))
    return NS(header=NS(stamp=NS(to_sec=lambda: t), frame_id="rslidar"), height=1, width=len(times), fields=fields,
              is_bigendian=False, point_step=26, row_step=26 * len(times), data=data, is_dense=False)


def _no_power_cfg():
    return RCFG.model_copy(update={"field_names": RCFG.field_names.model_copy(update={"power": None})})


# ----------------------------------------------------------------------------- adapters and deskew


@pytest.mark.parametrize("t", [math.nan, math.inf, -math.inf, -1.0])
def test_a_header_stamp_that_is_no_time_is_refused_with_its_own_error(t) -> None:
    with pytest.raises(StampError, match=r"PointCloud on /radar_enhanced_pcl: header stamp .*(not finite|negative)"):
        radar_from_pointcloud(_pcl(t=t), RCFG)
    with pytest.raises(StampError, match=r"PointCloud2 on /rslidar_points: header stamp"):
        lidar_from_pointcloud2(_xyzirt(np.array([T0]), t=t), load_sim_config().lidar)
    assert issubclass(StampError, FrameError) and StampError.reason == "invalid_stamp"
    assert len(radar_from_pointcloud(_pcl(t=T0), RCFG)) == 40  # a good stamp reads as before


def test_lidar_points_with_a_nan_time_are_dropped_counted_and_deskew_does_not_raise() -> None:
    times = T0 - 0.1 + 0.01 * np.arange(10)
    times[[2, 7]] = np.nan
    counts: dict[str, int] = {}
    f = lidar_from_pointcloud2(_xyzirt(times), load_sim_config().lidar, counts=counts)
    assert len(f) == 8 and counts == {"nonfinite_time": 2}
    assert np.all(np.isfinite(f.timestamps))
    np.testing.assert_allclose(f.points[:, 0], [10, 11, 13, 14, 15, 16, 18, 19])  # the right ones went
    # deskew of a frame that still holds NaN times (not from the adapter): those points are left out
    raw = LidarFrame(T0, np.ones((5, 3)), np.zeros(5), timestamps=np.array([T0, np.nan, T0 - 0.05, np.inf, T0]))
    out = deskew(raw, lambda ts: np.repeat(np.eye(4)[None], len(ts), axis=0))
    assert len(out) == 3 and np.all(np.isfinite(out.points))
    with pytest.raises(FrameError, match="reference time nan is not finite"):
        deskew(replace(raw, stamp=math.nan), lambda ts: np.repeat(np.eye(4)[None], len(ts), axis=0))


def test_radar_points_with_a_nan_or_inf_power_are_dropped_and_counted() -> None:
    power = np.linspace(5, 30, 40)
    power[[0, 5, 9]] = [np.nan, np.inf, -np.inf]
    counts: dict[str, int] = {}
    f = radar_from_pointcloud(_pcl(power=power), RCFG, counts=counts)
    assert len(f) == 37 and np.all(np.isfinite(f.power_db)) and counts == {"nonfinite_power": 3}


def test_a_radar_without_power_keeps_its_points() -> None:
    counts: dict[str, int] = {}
    f = radar_from_pointcloud(_pcl(channels=("Doppler",)), _no_power_cfg(), counts=counts)
    assert len(f) == 40 and np.all(np.isnan(f.power_db)) and counts == {}
    # a configured power field with no finite value (a relay of such a radar): kept, counted once
    g = radar_from_pointcloud(_pcl(power=np.full(40, np.nan)), RCFG, counts=counts)
    assert len(g) == 40 and counts == {"frames_without_power": 1}


def test_the_cmr_registers_a_radar_without_power_instead_of_failing_every_frame(campus_sim_frames) -> None:
    """Before: every frame failed with "no radar points inside the range gate"."""
    from ltr2_cmr.preprocess import preprocess_pair, radar_has_power
    from ltr2_cmr.registration import build_registration
    from ltr2_cmr.registration.base import pose_delta

    lidar, radar, T_nominal = campus_sim_frames
    blind = replace(radar, power_db=np.full(len(radar), np.nan))
    assert radar_has_power(radar) and not radar_has_power(blind)
    with_power = preprocess_pair(lidar, radar, T_nominal)
    without = preprocess_pair(lidar, blind, T_nominal)
    assert len(without.radar_points) == len(with_power.radar_points) > 100
    assert np.all(without.radar_values == 0.0) and np.any(with_power.radar_values > 0.0)
    for name in ("cmr", "cmr-no-intensity"):
        reg = build_registration(name)
        target = reg.prepare_target(lidar)
        a, b = reg.register(target, radar, T_nominal), reg.register(target, blind, T_nominal)
        assert b.success, f"{name}: {b.message}"
        assert pose_delta(T_nominal, b.T_l_r)[0] < 0.2, name  # the frames are 0.1 s apart at ~1 m/s
        if not reg.uses_intensity:  # the network without the input: the very same pose
            np.testing.assert_allclose(a.T_l_r, b.T_l_r, atol=1e-9)
    assert build_registration("cmr").uses_intensity


# ----------------------------------------------------------------------------- health: the stamp rules


def _monitor(cfg: HealthConfig | None = None) -> HealthMonitor:
    mon = HealthMonitor(cfg)
    assert mon.screen_frame(T0, now=T0).ok
    mon.relocalized(True, T0)
    for k in range(1, 4):
        t = T0 + k / RATE
        assert mon.screen_frame(t, now=t).ok
        mon.update_frame(t, True, 0.9, 0.0, 0.0, 0.05, 0.0)
    assert mon.status().state is HealthState.OK
    return mon


@pytest.mark.parametrize("stamp, reason", [
    (math.nan, "invalid_stamp"), (math.inf, "invalid_stamp"), (-3.0, "invalid_stamp"), (None, "invalid_stamp"),
    (0.0, "past_stamp"), (T0 + 1e6, "future_stamp"), (T0 - 100.0, "past_stamp"), (T0 + 0.1, "out_of_order"),
    (T0 + 3 / RATE, "out_of_order"),  # a duplicate of the last frame
])
def test_each_bad_stamp_is_a_rejected_frame_and_nothing_latches(stamp, reason) -> None:
    mon = _monitor()
    now = T0 + 3.5 / RATE
    v = mon.screen_frame(stamp, now=now)
    assert (v.ok, v.reason) == (False, reason) and v.detail and not v.reset
    assert reason in REJECT_REASONS
    st = mon.status()
    assert st.state is HealthState.OK and st.may_drive and not st.reset_required
    assert mon.screen_frame(T0 + 4 / RATE, now=T0 + 4 / RATE).ok  # the next good frame
    assert mon.resets == 0


def test_without_a_clock_one_glitch_is_rejected_and_agreeing_frames_set_the_time() -> None:
    mon = _monitor()
    last = T0 + 3 / RATE
    assert mon.screen_frame(last + 1e6).reason == "future_stamp"
    assert mon.screen_frame(0.0).reason == "out_of_order"
    assert mon.screen_frame(last + 1 / RATE).ok  # the glitches changed nothing
    # a gap in the data: three frames in a row agree on the later time, the third is accepted
    gap = last + 30.0
    assert [mon.screen_frame(gap + k / RATE).ok for k in range(3)] == [False, False, True]
    assert mon.resets == 0
    # stamps that go back consistently: a restarted clock, reset by itself on the third
    verdicts = [mon.screen_frame(T0 + k / RATE) for k in range(3)]
    assert [v.ok for v in verdicts] == [False, False, True]
    assert "stamps went back" in verdicts[-1].reset and mon.resets == 1
    st = mon.status()
    assert st.state is HealthState.LOST and st.request_relocalization and not st.reset_required


def test_a_clock_that_jumps_back_resets_by_itself_in_the_frame_check_and_in_the_timer() -> None:
    mon = _monitor()
    v = mon.screen_frame(T0 - 50.0, now=T0 - 50.0)  # the bag restarted: the clock and its frames went back
    assert v.ok and "clock jumped back" in v.reset and mon.resets == 1
    assert mon.status().state is HealthState.LOST and mon.transitions[-1].reason.startswith("lost: clock jumped")
    mon = _monitor()
    st = mon.check_stale(T0 - 50.0)
    assert st.state is HealthState.LOST and "reset" in st.reason and mon.resets == 1
    assert mon.screen_frame(T0 - 49.9, now=T0 - 49.9).ok  # the new clock's frames go on
    # a latched route end is no obstacle: a bag played in a loop repeats the route again
    mon = _monitor()
    mon.stop("route end", T0 + 1.0)
    assert mon.check_stale(T0 - 50.0).state is HealthState.LOST and mon.resets == 1


def test_a_small_clock_wobble_and_a_frame_ahead_of_the_clock_are_no_jump() -> None:
    mon = _monitor()
    t = T0 + 4 / RATE
    assert mon.screen_frame(t, now=t - 0.05).ok  # the frame came before the clock message
    assert mon.check_stale(t - 0.05).state is HealthState.OK
    assert mon.check_stale(t - 0.5).state is HealthState.OK and mon.resets == 0  # within clock_jump_back_s


# ----------------------------------------------------------------------------- configs


@pytest.mark.parametrize("key, value", [
    ("stale_sensor_s", math.inf), ("stale_sensor_s", math.nan), ("stale_sensor_s", -0.5),
    ("max_dead_reckoning_m", math.inf), ("max_weak_axis_dead_reckoning_m", math.inf),
    ("max_innovation_m", math.nan), ("max_time_jump_back_s", -1.0), ("max_future_stamp_s", 0.0),
    ("max_future_stamp_s", math.inf), ("max_past_stamp_s", -2.0), ("clock_jump_back_s", math.inf),
    ("restart_after_frames", 0), ("lost_after_failures", 0),
])
def test_health_safety_bounds_refuse_inf_nan_and_negatives(key, value) -> None:
    with pytest.raises(ValidationError):
        HealthConfig(**{key: value})


@pytest.mark.parametrize("override, why", [
    ("health.stale_sensor_s", math.inf), ("blind_dead_reckoning_m", math.inf), ("min_radar_points", -5),
    ("blind_dead_reckoning_m", -1.0), ("max_frame_gap_s", math.nan),
])
def test_repeat_safety_settings_refuse_inf_and_negatives_in_one_line(override, why) -> None:
    with pytest.raises(ConfigError) as exc:
        check_config(lambda ov: load_repeat_config(None, ov), {override: why}, model=RepeatConfig, section="repeat",
                     flag="~overrides")
    msg = str(exc.value)
    assert "\n" not in msg and f"~overrides {override}=" in msg and ("must be" in msg or "finite" in msg), msg
    assert RepeatConfig().health.stale_sensor_s == 0.5 and RepeatConfig().min_radar_points == 20  # defaults


# ----------------------------------------------------------------------------- the pipeline


def _good(t: float, rng: np.random.Generator, v: float = 1.0) -> RadarFrame:
    return _radar_frame(t, v, 0.0, rng)


def _drive_clocked(pipe, world, rng, steps: int, t0: float) -> list:
    """Like ``_drive`` (unicycle integration of the commands), with the clock (``now``) at each
    frame's stamp."""
    out = []
    v = w = 0.0
    dt = 1.0 / RATE
    for k in range(steps):
        t = t0 + k * dt
        res = pipe.process(_radar_frame(t, v, w, rng), now=t)
        out.append(res)
        if res.command is not None:
            v, w = res.command.v, res.command.omega
        world.T_route_base = world.T_route_base @ from_xyz_yaw(v * dt * math.cos(w * dt / 2),
                                                               v * dt * math.sin(w * dt / 2), 0.0, w * dt)
    return out


T_LAST = T0 + 29 / RATE  # the last good frame of the run below


@pytest.mark.integration
@pytest.mark.parametrize("bad_stamp, reason", [
    (math.nan, "invalid_stamp"), (math.inf, "invalid_stamp"), (0.0, "past_stamp"), (T_LAST + 1e6, "future_stamp"),
    (T_LAST - 20.0, "past_stamp"), (T_LAST - 0.5 / RATE, "out_of_order"), (T_LAST, "out_of_order"),
])
def test_a_bad_frame_mid_run_is_rejected_counted_and_the_next_frame_drives_on(tmp_path, bad_stamp, reason) -> None:
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(21)
    res = _drive_clocked(pipe, world, rng, 30, T0)
    assert res[-1].status.may_drive and res[-1].command.v > 0.1
    t_last = T_LAST
    now = t_last + 0.5 / RATE
    before = (pipe.state.target, pipe.state.m, pipe.state.last_T_route_s.copy())
    bad = pipe.process(_good(bad_stamp, rng), now=now)
    assert bad.rejected == reason and bad.command is None and bad.message
    assert bad.status.may_drive and not bad.status.reset_required and bad.status.state == res[-1].status.state
    st = pipe.state  # untouched:
    assert (st.target, st.m) == before[:2] and np.array_equal(st.last_T_route_s, before[2])
    assert pipe.rejected == {reason: 1} and pipe.resets == 0
    row = bad.log_row()
    assert row["rejected"] == reason and "pose" not in row
    good = pipe.process(_good(t_last + 1 / RATE, rng, res[-1].command.v), now=t_last + 1 / RATE)
    assert not good.rejected and good.registration_ok and good.status.may_drive and good.command.v > 0.1


@pytest.mark.integration
def test_a_clock_that_jumps_back_resets_the_repeat_by_itself_and_it_drives_again(tmp_path) -> None:
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(22)
    _drive_clocked(pipe, world, rng, 30, T0)
    assert pipe.state.initialized and pipe.state.m > 0 and pipe.last_run is None
    target = pipe.state.target
    again = _drive_clocked(pipe, world, rng, 12, T0 - 100.0)  # rosbag play --loop: ROS time went back
    assert "clock jumped back" in again[0].reset and pipe.resets == 1 and not again[0].rejected
    assert pipe.last_run == {"finished": False, "target_node": target, "localized": True}  # the run before
    assert again[0].relocalized, "the first frame of the new clock localizes again"
    assert not any(r.rejected for r in again) and again[-1].status.may_drive
    assert pipe.rejected == {}
    # the stale timer sees it first: the same reset, then the frames go on
    t = T0 - 100.0 + 12 / RATE
    st = pipe.check_stale(t - 60.0)
    assert st.state is HealthState.LOST and pipe.resets == 2 and not pipe.state.initialized
    res = _drive_clocked(pipe, world, rng, 5, t - 60.0)
    assert res[0].relocalized and res[-1].status.may_drive


@pytest.mark.integration
def test_without_a_clock_the_pipeline_checks_against_the_last_frame(tmp_path) -> None:
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(23)
    res = _drive(pipe, world, rng, steps=30)
    t = 30 / RATE
    assert pipe.process(_good(t + 1e6, rng)).rejected == "future_stamp"
    assert pipe.process(_good(t - 1.0, rng)).rejected == "out_of_order"
    after = _drive(pipe, world, rng, steps=5, t0=t, v0=res[-1].command.v)
    assert not any(r.rejected for r in after) and after[-1].status.may_drive
    assert pipe.rejected == {"future_stamp": 1, "out_of_order": 1}


@pytest.mark.integration
def test_nan_powers_are_dropped_and_a_frame_without_power_is_processed(tmp_path) -> None:
    pipe, world, _, _ = _pipeline(tmp_path)
    rng = np.random.default_rng(24)
    res = _drive(pipe, world, rng, steps=20)

    def nan_power(k, f):
        p = f.power_db.copy()
        p[:10] = np.nan
        return RadarFrame(f.stamp, f.points, f.doppler, p if k % 2 else np.full(len(f), np.nan))

    more = _drive(pipe, world, rng, steps=6, t0=20 / RATE, hook=nan_power, v0=res[-1].command.v)
    assert all(r.registration_ok and not r.rejected for r in more)
    assert [r.radar_points for r in more] == [150, 140] * 3  # 10 dropped where some power is finite
    assert pipe.dropped_points == {"nonfinite_power": 30}


# ----------------------------------------------------------------------------- the node's pure parts


@pytest.mark.parametrize("kw, name", [
    ({"stale_check_hz": math.inf}, "~stale_check_hz"), ({"stale_check_hz": 0.0}, "~stale_check_hz"),
    ({"idle_rate_hz": -1.0}, "~idle_rate_hz"), ({"wait_for_route_s": math.nan}, "~wait_for_route_s"),
    ({"tf_timeout_s": "soon"}, "~tf_timeout_s"), ({"torch_threads": 1.5}, "~torch_threads"),
    ({"server_wait_s": -3.0}, "~server_wait_s"), ({"service_timeout_s": math.inf}, "~service_timeout_s"),
    ({"radar_topic": ""}, "~radar_topic"), ({"use_wheel_odometry": "maybe"}, "~use_wheel_odometry"),
])
def test_the_node_parameters_are_checked_at_start_in_one_line(kw, name) -> None:
    with pytest.raises(ValueError) as exc:
        RepeatNodeParams(**kw)
    assert str(exc.value).startswith(name) and "\n" not in str(exc.value)
    p = RepeatNodeParams(stale_check_hz="20", torch_threads=2.0, record="false")  # launch arguments come as text
    assert (p.stale_check_hz, p.torch_threads, p.record) == (20.0, 2, False)


def test_rejections_are_logged_per_reason_throttled_and_counted_in_the_status() -> None:
    clock = [0.0]
    log = ReasonLog(5.0, clock=lambda: clock[0])
    assert log.line("future_stamp", "a") == "a"
    assert log.line("past_stamp", "b") == "b"  # another reason is not hidden by the first
    assert log.line("future_stamp", "a") is None
    clock[0] = 6.0
    assert log.line("future_stamp", "a") == "a (2 since the last report)"
    pipe = NS(rejected={"future_stamp": 2, "past_stamp": 1}, dropped_points={"nonfinite_power": 4}, resets=1,
              last_reset="clock jumped back 3.000 s")
    inputs = input_counts(pipe, {"reason": "future_stamp", "message": "m", "stamp": None})
    d = status_dict("ok", "ok: score 0.6", inputs=inputs)
    assert d["inputs"]["rejected"] == {"future_stamp": 2, "past_stamp": 1} and d["inputs"]["rejected_total"] == 3
    assert d["inputs"]["dropped_points"] == {"nonfinite_power": 4} and d["inputs"]["resets"] == 1
    import json

    assert json.loads(json.dumps(d, allow_nan=False)) == d
