"""Plain data records that the simulator produces and every writer consumes.

Only numpy arrays and these small dataclasses cross package boundaries (DESIGN.md §4).
All poses are 4x4 float64 ``T_a_b`` matrices mapping points in frame b into frame a.
Times are seconds (float) on the simulation clock, which starts at ``SIM_EPOCH``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Simulation time zero expressed as a UNIX time, so bags carry plausible stamps.
SIM_EPOCH = 1_700_000_000.0


@dataclass
class LidarScan:
    """One 360° sweep of the spinning LiDAR in the ``rslidar`` frame.

    Arrays are column-major in the rslidar_sdk sense: ``points[c, r]`` is the return of
    ring ``r`` in firing column ``c``. Missing returns are NaN (the driver keeps them).
    """

    stamp: float  #: header stamp: time of the last column (rslidar_sdk default)
    points: np.ndarray  #: (C, R, 3) float32, NaN where no return
    intensity: np.ndarray  #: (C, R) float32 in 0..255
    column_times: np.ndarray  #: (C,) float64 absolute firing time of each column
    frame_id: str = "rslidar"

    @property
    def num_columns(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_rings(self) -> int:
        return int(self.points.shape[1])


@dataclass
class RadarScan:
    """One frame of the 4D radar in the ``oculii`` frame (forward-left-up).

    ``doppler`` is the radial velocity of the target relative to the sensor, positive
    when receding (project convention). The ``label_*`` arrays are simulator ground
    truth for tests and evaluation; no writer puts them into a driver message.
    """

    stamp: float
    xyz: np.ndarray  #: (N, 3) float32
    doppler: np.ndarray  #: (N,) float32, m/s
    range: np.ndarray  #: (N,) float32, m
    power_db: np.ndarray  #: (N,) float32, SNR in dB
    alpha_deg: np.ndarray  #: (N,) float32 azimuth, degrees, positive to the left
    beta_deg: np.ndarray  #: (N,) float32 elevation, degrees, positive up
    range_accu: np.ndarray  #: (N,) float32, 1-sigma range accuracy, m
    azi_accu: np.ndarray  #: (N,) float32, degrees
    ele_accu: np.ndarray  #: (N,) float32, degrees
    doppler_accu: np.ndarray  #: (N,) float32, m/s
    label_moving: np.ndarray  #: (N,) bool, detection on a moving object
    label_ghost: np.ndarray  #: (N,) bool, multipath ghost
    label_clutter: np.ndarray  #: (N,) bool, clutter / false alarm
    frame_id: str = "oculii"

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass
class OdomSample:
    """Wheel odometry of the base, as scout_ros publishes it on ``/odom``."""

    stamp: float
    T_odom_base: np.ndarray  #: (4, 4)
    linear: np.ndarray  #: (3,) body-frame linear velocity, m/s
    angular: np.ndarray  #: (3,) body-frame angular velocity, rad/s
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass
class GroundTruthSample:
    """True pose of the base in the world; for evaluation only, never for control."""

    stamp: float
    T_world_base: np.ndarray  #: (4, 4)
    linear: np.ndarray  #: (3,) body-frame linear velocity, m/s
    angular: np.ndarray  #: (3,) body-frame angular velocity, rad/s
    frame_id: str = "world"
    child_frame_id: str = "base_link"


@dataclass
class Extrinsics:
    """Static sensor mounting on the base."""

    T_base_lidar: np.ndarray
    T_base_radar: np.ndarray
    base_frame: str = "base_link"
    lidar_frame: str = "rslidar"
    radar_frame: str = "oculii"


SimEvent = LidarScan | RadarScan | OdomSample | GroundTruthSample


@dataclass
class RecordingSummary:
    """What a recording produced, for the CLI and the speed benchmark."""

    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)
    distance_m: float = 0.0
    reached_end: bool = False

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second (> 1 means faster than real time)."""
        return self.sim_seconds / self.wall_seconds if self.wall_seconds > 0 else float("inf")
