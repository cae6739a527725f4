"""Localization health and the safety state machine of the repeat."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from ltr2_ros.health import HealthConfig, HealthMonitor, HealthState

CFG = HealthConfig()
PERIOD = 1.0 / 14.0  # s, the Oculii's frame period


def _good(mon: HealthMonitor, stamp: float, **kw):
    args = dict(registration_ok=True, score=0.9, innovation_m=0.05, innovation_rad=math.radians(1.0),
                position_sigma_m=0.05, distance_since_last_accept_m=0.0)
    args.update(kw)
    return mon.update_frame(stamp, **args)


def _bad(mon: HealthMonitor, stamp: float, **kw):
    args = dict(registration_ok=True, score=0.1, innovation_m=0.05, innovation_rad=0.0,
                position_sigma_m=0.05, distance_since_last_accept_m=0.1)
    args.update(kw)
    return mon.update_frame(stamp, **args)


def _localized(cfg: HealthConfig = CFG, t0: float = 0.0) -> tuple[HealthMonitor, float]:
    """A monitor brought to OK the way the repeat does it: relocalization, then good frames."""
    mon = HealthMonitor(cfg)
    t = t0
    mon.relocalized(True, t)
    for _ in range(cfg.recover_after_successes):
        t += PERIOD
        st = _good(mon, t)
    assert st.state is HealthState.OK
    return mon, t


def test_starts_not_localized():
    st = HealthMonitor().status()
    assert st.state is HealthState.LOST and not st.may_drive and st.request_relocalization
    assert st.speed_scale == 0.0 and "not localized" in st.reason


def test_ok_lost_relocalized_degraded_ok_cycle():
    mon, t = _localized()
    mon.drain_transitions()
    st = _good(mon, t + PERIOD)
    assert (st.state, st.may_drive, st.speed_scale, st.request_relocalization) == (HealthState.OK, True, 1.0, False)
    t += PERIOD
    for k in range(1, CFG.lost_after_failures):
        t += PERIOD
        st = _bad(mon, t)
        assert st.state is HealthState.DEGRADED and st.may_drive and st.consecutive_failures == k
        assert f"bad frame {k}/{CFG.lost_after_failures}" in st.reason
    t += PERIOD
    st = _bad(mon, t)
    assert st.state is HealthState.LOST
    assert not st.may_drive and st.speed_scale == 0.0 and st.request_relocalization
    assert f"{CFG.lost_after_failures} consecutive" in st.reason
    # good frames alone do not leave LOST
    for _ in range(10):
        t += PERIOD
        st = _good(mon, t)
        assert st.state is HealthState.LOST and not st.may_drive
    st = mon.relocalized(False, t)
    assert st.state is HealthState.LOST and "relocalization failed" in st.reason
    st = mon.relocalized(True, t)
    assert st.state is HealthState.DEGRADED and st.may_drive and st.speed_scale == CFG.degraded_speed_scale
    assert not st.request_relocalization
    for k in range(1, CFG.recover_after_successes):
        t += PERIOD
        st = _good(mon, t)
        assert st.state is HealthState.DEGRADED and f"{k}/{CFG.recover_after_successes}" in st.reason
    t += PERIOD
    st = _good(mon, t)
    assert st.state is HealthState.OK and st.speed_scale == 1.0
    path = [(tr.from_state, tr.to_state) for tr in mon.transitions]
    assert path == [(HealthState.OK, HealthState.DEGRADED), (HealthState.DEGRADED, HealthState.LOST),
                    (HealthState.LOST, HealthState.DEGRADED), (HealthState.DEGRADED, HealthState.OK)]
    assert all(tr.stamp is not None and tr.reason for tr in mon.transitions)


def test_middling_frame_resets_the_recovery_count():
    mon, t = _localized()
    st = _good(mon, t + PERIOD, score=0.4)  # between min_score_degraded and min_score_ok
    assert st.state is HealthState.DEGRADED and st.speed_scale == 0.5 and "score 0.40 < 0.50" in st.reason
    assert st.consecutive_failures == 0
    _good(mon, t + 2 * PERIOD)
    _good(mon, t + 3 * PERIOD)
    st = _good(mon, t + 4 * PERIOD, position_sigma_m=0.5)  # smoother too uncertain
    assert st.state is HealthState.DEGRADED and "sigma" in st.reason and st.consecutive_successes == 0
    st = _good(mon, t + 5 * PERIOD, score=None)  # no score: never good
    assert st.state is HealthState.DEGRADED and "no registration score" in st.reason


def test_innovation_outliers_count_as_failures():
    mon, t = _localized()
    for k in range(CFG.lost_after_failures):
        kw = {"innovation_m": 0.8} if k % 2 else {"innovation_rad": math.radians(15.0)}
        st = _good(mon, t + (k + 1) * PERIOD, **kw)
    assert st.state is HealthState.LOST and "outlier" in st.reason


def test_dead_reckoning_beyond_the_limit_is_lost_even_without_scores():
    mon, t = _localized()
    st = mon.update_frame(t + PERIOD, registration_ok=False, score=None, innovation_m=None, innovation_rad=None,
                          position_sigma_m=None, distance_since_last_accept_m=2.9)
    assert st.state is HealthState.DEGRADED  # one failed frame, still within the distance
    st = mon.update_frame(t + 2 * PERIOD, registration_ok=False, score=None, innovation_m=None,
                          innovation_rad=None, position_sigma_m=None, distance_since_last_accept_m=3.2)
    assert st.state is HealthState.LOST and not st.may_drive and st.request_relocalization
    assert "dead reckoning 3.20 m" in st.reason and st.consecutive_failures == 2


def test_blind_frames_degrade_without_counting_as_failures_until_the_distance_runs_out():
    mon, t = _localized()
    st = mon.update_frame(t + PERIOD, registration_ok=False, score=None, distance_since_last_accept_m=0.1)
    assert st.consecutive_failures == 1
    for k in range(3 * CFG.lost_after_failures):  # far more blind frames than failures allowed
        st = mon.update_frame(t + (k + 2) * PERIOD, registration_ok=False, score=None,
                              distance_since_last_accept_m=0.1 * (k + 2), blind="only 9 finite points")
        assert st.state is HealthState.DEGRADED and st.may_drive, st.reason
        assert "no registration (only 9 finite points)" in st.reason
    assert st.consecutive_failures == 1  # neither a failure nor a success
    st = mon.update_frame(t + 40 * PERIOD, registration_ok=False, score=None,
                          distance_since_last_accept_m=CFG.max_dead_reckoning_m + 0.1, blind="only 9 finite points")
    assert st.state is HealthState.LOST and not st.may_drive and "dead reckoning" in st.reason


def test_stale_sensor_stops_with_the_gap_and_resumes_degraded():
    mon, t = _localized()
    assert mon.check_stale(t + 0.3).state is HealthState.OK
    st = mon.check_stale(t + 0.62)
    assert st.state is HealthState.STOPPED and not st.may_drive and st.speed_scale == 0.0
    assert st.reason == "stale radar: no accepted frame for 0.62 s"
    assert not st.reset_required and not st.request_relocalization
    st = _good(mon, t + 0.7)  # frames resume: drive again, slowly, until OK is re-earned
    assert st.state is HealthState.DEGRADED and st.may_drive
    assert [tr.to_state for tr in mon.transitions][-2:] == [HealthState.STOPPED, HealthState.DEGRADED]


def test_stale_before_any_frame_and_gap_does_not_clear_lost():
    mon = HealthMonitor()
    assert mon.check_stale(100.0).state is HealthState.LOST
    st = mon.check_stale(100.8)
    assert st.state is HealthState.STOPPED and "none received yet" in st.reason
    st = _good(mon, 101.0)
    assert st.state is HealthState.LOST and st.request_relocalization  # the gap is no way out of LOST


def test_stamps_going_back_are_rejected_frames_not_a_latched_stop():
    mon, t = _localized(t0=100.0)
    verdict = mon.screen_frame(t - 0.02)  # before the last accepted frame: out of order
    assert not verdict.ok and verdict.reason == "out_of_order" and not verdict.reset
    verdict = mon.screen_frame(t - 1.0)
    assert not verdict.ok and verdict.reason == "out_of_order"
    st = mon.status()
    assert st.state is HealthState.OK and st.may_drive and not st.reset_required  # nothing latched
    assert mon.screen_frame(t + PERIOD).ok  # the next good frame goes on
    assert _good(mon, t + PERIOD).state is HealthState.OK
    assert mon.resets == 0


def test_a_clock_jump_back_in_the_timer_resets_by_itself():
    mon, t = _localized(HealthConfig(stale_sensor_s=50.0), t0=100.0)
    assert mon.check_stale(t).state is HealthState.OK
    st = mon.check_stale(t - 3.0)
    assert st.state is HealthState.LOST and st.request_relocalization and not st.reset_required
    assert "clock jumped back 3.000 s" in st.reason and "reset" in st.reason
    assert mon.resets == 1 and "clock jumped back" in mon.last_reset
    assert mon.transitions[-1].to_state is HealthState.LOST and "clock jumped back" in mon.transitions[-1].reason
    # the new clock's frames are accepted and relocalize as at the start
    assert mon.screen_frame(t - 2.9, now=t - 2.9).ok
    assert mon.relocalized(True, t - 2.9).state is HealthState.DEGRADED


def test_latched_stop_for_route_end():
    mon, t = _localized()
    st = mon.stop("route end reached", t)
    assert st.state is HealthState.STOPPED and st.reset_required and "route end" in st.reason
    assert _good(mon, t + PERIOD).state is HealthState.STOPPED
    assert mon.transitions[-1].to_state is HealthState.STOPPED


def test_degraded_speed_scale_is_configurable_and_transitions_are_capped():
    cfg = HealthConfig(degraded_speed_scale=0.3, recover_after_successes=0)
    mon = HealthMonitor(cfg, max_transitions=3)
    assert mon.relocalized(True, 0.0).state is HealthState.OK  # no recovery frames asked for
    st = _good(mon, 0.1, score=0.45)
    assert st.state is HealthState.DEGRADED and st.speed_scale == pytest.approx(0.3)
    for k in range(10):
        _good(mon, 0.2 + 0.2 * k, score=0.45 if k % 2 else 0.9)
    assert len(mon.transitions) == 3
    assert len(mon.drain_transitions()) == 3 and mon.transitions == []


def test_config_is_strict():
    with pytest.raises(ValidationError):
        HealthConfig(min_score=0.5)
    with pytest.raises(ValidationError):
        HealthConfig(min_score_ok=0.3, min_score_degraded=0.5)
    assert HealthConfig.from_yaml_dict({"health": {"lost_after_failures": 7}}).lost_after_failures == 7


def test_dead_reckoning_along_a_weak_axis_beyond_its_limit_is_lost_even_when_registrations_are_good():
    mon, t = _localized()
    limit = CFG.max_weak_axis_dead_reckoning_m
    st = _good(mon, t + PERIOD, weak_axis_distance_m=limit - 1.0)
    assert st.state is HealthState.OK  # a corridor within the bound drives on
    st = _good(mon, t + 2 * PERIOD, weak_axis_distance_m=limit + 1.0)
    assert st.state is HealthState.LOST and not st.may_drive and st.request_relocalization
    assert f"dead reckoning {limit + 1.0:.1f} m" in st.reason and "degenerate" in st.reason
    # a relocalization against another degenerate node does not end it: still beyond, still lost
    mon.relocalized(True, t + 3 * PERIOD)
    st = _good(mon, t + 3 * PERIOD, weak_axis_distance_m=limit + 1.1)
    assert st.state is HealthState.LOST
    # one against a node that observes the axis does (the caller restarts the distance)
    mon.relocalized(True, t + 4 * PERIOD)
    st = _good(mon, t + 4 * PERIOD, weak_axis_distance_m=0.0)
    assert st.state is HealthState.DEGRADED and st.may_drive
