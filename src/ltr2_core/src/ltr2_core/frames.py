"""Sensor-agnostic frame types every LTR² pipeline consumes.

They live on the ground floor so every package can name them. Adapters
(``ltr2_cmr.adapters``) turn driver messages and dataset files into these; the
preprocessing, the Doppler ego-velocity, the registration methods and the CMR network
take them in. Pure numpy: no ROS types cross this boundary. Units are SI; Doppler is
the radial velocity of the target relative to the sensor, positive when receding.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class LidarFrame:
    """One LiDAR sweep: finite points only, in the sensor frame.

    ``ring`` is the laser index (row of the cylindrical image) where the driver gives it;
    ``timestamps`` the absolute per-point time (deskewing) where the driver gives it.
    """

    stamp: float  #: header stamp, seconds
    points: np.ndarray  #: (N, 3) float64
    intensity: np.ndarray  #: (N,) float64, driver units (0..255 for rslidar)
    frame_id: str = "rslidar"
    ring: np.ndarray | None = None  #: (N,) int, 0 = first ring of the driver
    timestamps: np.ndarray | None = None  #: (N,) float64 absolute seconds
    num_rings: int | None = None  #: rings of the sensor (image rows), when known

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class RadarFrame:
    """One 4D radar frame in the sensor frame, Doppler in the project's sign."""

    stamp: float
    points: np.ndarray  #: (N, 3) float64
    doppler: np.ndarray  #: (N,) m/s, positive receding
    power_db: np.ndarray  #: (N,) dB: SNR for the Oculii (and TJ4DRadSet), RCS (dBsm) for VoD
    frame_id: str = "oculii"
    power_kind: str = "snr_db"  #: "snr_db" or "rcs_dbsm"
    extras: dict[str, np.ndarray] = field(default_factory=dict)  #: other fields by name

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def range(self) -> np.ndarray:
        return np.linalg.norm(self.points, axis=1)


class FrameError(ValueError):
    """A driver message or file cannot become a frame (missing field, bad layout...)."""
