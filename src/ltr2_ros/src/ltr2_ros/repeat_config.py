"""The ``repeat`` section of config/ltr2.yaml: its schemas and their loader.

:class:`RepeatConfig` and its sub-sections (place recognition, the terrain prior, the wheel
odometry's noise) configure :class:`ltr2_ros.repeat.RepeatPipeline` (paper Sec. III-D,
DESIGN.md section 5 "Repeat"); :class:`RepeatError` is what a repeat that cannot start raises.
They live apart from the pipeline so that the CLI, the nodes and the tests can read and
validate a configuration without importing the pipeline's GTSAM graph.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, field_validator

from ltr2_cmr.degeneracy import DegeneracyConfig
from ltr2_gtsam.repeat_graph import RepeatGraphConfig
from ltr2_ros.health import HealthConfig
from ltr2_ros.tracking import TrackingConfig

__all__ = ["PlaceRecognitionConfig", "RepeatConfig", "RepeatError", "TerrainPriorConfig", "WheelNoiseConfig",
           "load_repeat_config"]


class RepeatError(RuntimeError):
    """The repeat cannot start (route of another sensor setup, missing checkpoint...)."""


class PlaceRecognitionConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    node_stride: int = Field(1, ge=1)  #: test every k-th node (1: all, as the paper)
    #: first localization: try nodes 0..N first (None: the whole route at once)
    start_window: int | None = Field(8, ge=1)
    #: in the start window, the first node scoring within this of the best wins: in a corridor
    #: every node scores alike and the best score put the start 8 m down the route
    start_score_margin: float = Field(0.1, ge=0.0)
    local_behind: int = Field(2, ge=0)  #: local relocalization tries these nodes behind the target ...
    local_ahead: int = Field(3, ge=0)  #: ... and these ahead, from the dead-reckoned pose
    max_local_correction_m: float = Field(1.0, gt=0.0)  #: a local relocalization may move the estimate this far
    #: ... and turn it this far (a 40 deg "fix" drove off the path)
    max_local_correction_deg: float = Field(10.0, gt=0.0)
    #: successive local relocalizations together may move the estimate this far (and turn it
    #: this far) until the robot has tracked ``relocalization_memory_m`` again: in parked-cars
    #: five relocalizations around one node, each inside the 1 m above, walked the estimate
    #: 6.5 m down the track and the robot off the path
    relocalization_budget_m: float = Field(1.0, ge=0.0)
    relocalization_budget_deg: float = Field(10.0, ge=0.0)
    relocalization_memory_m: float = Field(5.0, ge=0.0)
    #: after this many failed local attempts in a row (the robot stands still, so neither its
    #: dead reckoning nor its tracked distance grows) the budget is whole again; a search from
    #: the "robot at the node" prior instead put smoke's estimate 9.7 m off (measured)
    local_attempts_before_reset: int = Field(28, ge=1)
    max_dead_reckoning_m: float = Field(10.0, gt=0.0)  #: beyond this since the last fix: global place recognition
    min_score: float = Field(0.3, ge=0.0, le=1.0)  #: a candidate needs at least this registration score
    max_offset_m: float = Field(3.0, gt=0.0)  #: and to land within this distance of the node



class TerrainPriorConfig(BaseModel):
    """The ground as a measurement in the repeat graph (beyond the paper; 3-D routes only).

    With ``teach_attitude`` on a 3-D route, every frame gets a partial prior from the teach
    track where it is: tight in the base's roll, pitch and height above the ground, free in
    x, y and yaw. The radar barely observes the first three (a few degrees of elevation
    resolution), and the small CMR is confidently wrong in them on ramps: on ``slopes`` seed
    101 its pitch drifted 7 deg from the truth while the prediction held the terrain's.
    Registrations keep their six axes: taking only their yaw, x and y, or loosening their
    roll, pitch and z, were both measured worse (a corridor's along-track estimate walked
    1.25-1.40 m away, and ``slopes`` seed 101 failed at 9.6 m; docs/measured.md).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    sigma_roll_pitch_deg: float = Field(0.5, gt=0.0)  #: the teach track's tilt error plus a cross slope's
    sigma_z_m: float = Field(0.05, gt=0.0)


class WheelNoiseConfig(BaseModel):
    """Wheel odometry noise per radar frame, for its between factor (beyond the paper).

    ``fixed``: ``fixed_sigmas`` whatever the motion. ``motion``: from the frame's own motion,
    as a skid-steer base errs: its heading error grows with the angle it turned (slip; the
    simulator's Scout turns 4 % +- 2 % less than its wheels say) and slowly with the distance
    (unequal wheels, bumps), its distance error with the distance. On a straight the fixed
    0.005 rad a frame is ~8x the motion model's, so the registrations alone steer the heading
    frame to frame. Used when a caller passes the wheel motion without a covariance
    (``process(wheel=(T, None))``): the node and ``ltr2 repeat`` do; a caller that knows better
    (an odometry message's covariance) passes its own.

    ``motion`` (with the graph's wheel floors at 0.01 deg / 0.001 m) was measured against
    ``fixed`` on the 3-D routes: ``riverbank`` seed 100, which failed 0.3 m before its end
    after its registrations drifted 8 deg in heading over the last 15 m, succeeds with it;
    on seed 101 ``slopes`` was lost at 6.5 m (a start that is marginal with either), and
    ``campus-long`` (ATE 0.079 -> 0.090 m), ``corridor`` (localization error 0.22 -> 0.68 m)
    and ``riverbank`` (0.230 -> 0.253 m) were worse. So ``fixed`` stays the default (docs/measured.md,
    Closed-loop repeat).
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["fixed", "motion"] = "fixed"
    #: roll pitch yaw (rad), x y z (m) per frame; roll, pitch and z are also ``motion``'s
    fixed_sigmas: tuple[PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat, PositiveFloat] = (
        0.02, 0.02, 0.005, 0.01, 0.01, 0.02)
    yaw_per_turned: float = Field(0.08, ge=0.0)  #: 1-sigma yaw error per radian turned
    yaw_deg_per_m: float = Field(0.2, ge=0.0)  #: 1-sigma yaw error per metre driven
    #: 1-sigma x and y error per metre driven: the 1 % slip the repeat does not calibrate, skids
    translation_per_m: float = Field(0.1, ge=0.0)
    floor_deg: float = Field(0.02, gt=0.0)  #: per frame, at rest too
    floor_m: float = Field(0.002, gt=0.0)

    def covariance(self, T_prev_now: np.ndarray) -> np.ndarray:
        """Covariance (GTSAM order: roll pitch yaw x y z) of one frame's wheel motion ``T_prev_now``."""
        sig = np.array(self.fixed_sigmas, dtype=float)
        if self.mode == "motion":
            dist = float(np.linalg.norm(T_prev_now[:2, 3]))
            turned = abs(math.atan2(T_prev_now[1, 0], T_prev_now[0, 0]))
            sig[2] = math.radians(self.floor_deg + self.yaw_deg_per_m * dist) + self.yaw_per_turned * turned
            sig[3] = sig[4] = self.floor_m + self.translation_per_m * dist
        return np.diag(sig**2)


class RepeatConfig(BaseModel):
    """``repeat`` section of config/ltr2.yaml."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    method: str = "cmr"  #: registration method (cmr, cmr-gicp, cmr-no-intensity, icp, gicp, ndt, adpgicp, ...)
    checkpoint: str | None = None  #: CMR checkpoint (default: the method's shipped one, ltr2_cmr.registration)
    switch_delta_m: float = Field(0.12, ge=0.0)  #: δ (paper Tab. param), between base poses
    switch_when_behind: bool = True  #: also switch once the node lies behind the robot
    max_switch_per_frame: int = Field(2, ge=1)  #: nodes the target may advance per radar frame
    #: a target node whose scan gives the method no target (no LiDAR point in the radar's field of
    #: view: a ramp's crest) is stood in for by the first usable node up to this many ahead, then
    #: the one behind; 0: register against the target only
    stand_in_nodes: int = Field(2, ge=0)
    radar_rate_hz: float = Field(14.0, gt=0.0)  #: nominal; the motion uses the measured frame interval
    min_radar_points: int = Field(20, ge=1)  #: fewer finite points: no registration, no Doppler
    #: a frame with fewer points, all of them finite (a sparse scene: a ramp's crest pitches the
    #: radar at the sky), is dead-reckoned on the wheel odometry at degraded speed for at most
    #: this far in a row (beyond the paper; 0: such frames count as failures). Without wheel
    #: odometry, or with non-finite points (a faulty sensor), they count as failures as before.
    blind_dead_reckoning_m: float = Field(2.0, ge=0.0)
    max_frame_gap_s: float = Field(0.5, gt=0.0)  #: a longer gap: the motion prior is not trusted (loose between)
    #: per frame, the Doppler yaw-rate's floor (see _motion): the yaw rate from a 0.3 m lever arm
    #: is weak (crowds)
    doppler_yaw_sigma_floor_deg: float = Field(1.5, gt=0.0)
    #: per frame, roll and pitch change in the Doppler motion (not observed by the Doppler): the
    #: registrations carry them. Ramps pitch the robot by ~1 deg a frame at 1.2 m/s (1.5 did not
    #: save the slopes).
    doppler_roll_pitch_sigma_deg: float = Field(0.115, gt=0.0)
    #: beyond the paper: the motion prediction takes roll, pitch and height from the teach
    #: track where the robot is (``ltr2_cmr.lidar_attitude.TeachAttitude``), on a route whose
    #: track has them (not a planar one); the Doppler does not measure them and ramps change them
    teach_attitude: bool = True
    terrain_prior: TerrainPriorConfig = Field(default_factory=TerrainPriorConfig)
    wheel_noise: WheelNoiseConfig = Field(default_factory=WheelNoiseConfig)
    #: a registration farther than this from the motion prediction is rejected
    max_correction_m: float = Field(0.6, gt=0.0)
    max_correction_deg: float = Field(8.0, gt=0.0)
    #: the tracking prediction's position error per axis, handed to the registration (its yaw
    #: search's fine stage weighs the start against the scan with it, ``Registration.register``);
    #: place recognition and relocalisation, whose priors are metres off, leave the search's own
    #: ``fine_prior_sigma_m``. Smoke closed loop: docs/cmr_trials.md (yaw search settings)
    tracking_prior_sigma_m: float = Field(0.05, gt=0.0)
    #: register only the points the Doppler consensus calls static (its outliers are moving
    #: people and cars, and ghosts). Off: with the shipped network, trained on whole frames, it
    #: made `pedestrians` fail at 41 m instead of succeeding (measured before the wheel gate; docs/repeat.md)
    drop_moving_points: bool = False
    #: gate the Doppler RANSAC by the velocity the wheel odometry implies (``prior_gate_mps`` of
    #: the Doppler config): people walking beside the robot in a sparse scene outnumber the
    #: static points and inlier count alone picks them (riverbank: 1.2-2.1 m/s fitted at 0.2-1.1 m/s)
    doppler_wheel_gate: bool = True
    target_cache_nodes: int = Field(12, ge=1)  #: prepared node targets kept (LRU); CMR features are ~MB each
    prefetch_nodes: int = Field(2, ge=0)  #: prepare the next nodes ahead of the switch
    prefetch_background: bool = True  #: prepare upcoming nodes in the background, outside the frames' latency
    #: where: "process" for methods whose preparation holds the GIL (the CMR's LiDAR branch: on a
    #: thread it made the frame's own registration 2.5x slower, measured), a thread for the rest
    prefetch_worker: Literal["process", "thread"] = "process"
    #: once the first frame is localized, collect and freeze every object alive (``gc.freeze``):
    #: the collector then never rescans the start-up's ~300 k objects (torch, the route, the
    #: simulator). Without it a full collection took 35-120 ms, inside whichever frame ran it (measured).
    freeze_gc_at_start: bool = True
    place_recognition: PlaceRecognitionConfig = Field(default_factory=PlaceRecognitionConfig)
    #: along a direction a node's scan does not constrain (corridors), registrations keep the
    #: prior's translation and count as no information (``ltr2_cmr.degeneracy``)
    degeneracy: DegeneracyConfig = Field(default_factory=DegeneracyConfig)
    graph: RepeatGraphConfig = Field(default_factory=RepeatGraphConfig)
    health: HealthConfig = Field(default_factory=HealthConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)

    @field_validator("method")
    @classmethod
    def _check_method(cls, v: str) -> str:
        from ltr2_cmr.registration import check_method_name

        return check_method_name(v)


def load_repeat_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> RepeatConfig:
    """The ``repeat`` section of config/ltr2.yaml (or ``path``) with dotted overrides
    (:func:`ltr2_core.config.load_section`)."""
    from ltr2_core.config import load_section

    return load_section("repeat", RepeatConfig, path, overrides)
