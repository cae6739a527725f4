"""Data preprocessing of a LiDAR-radar pair for the CMR network (paper Sec. IV-A).

Three stages, each a plain function of numpy arrays, tied together by ``preprocess_pair``:

1. **LiDAR FOV cropping** (``crop_lidar_fov``): the radar's FOV, seen from the prior radar
   pose ``T_l_r_prior`` (radar frame into LiDAR frame), widened to ``theta_mask_deg`` in
   azimuth and to ``elevation_mask_deg`` in elevation, cut out of the 360° LiDAR sweep.
2. **Radar intensity alignment** (``pseudo_radar_intensity``, eq. 8): the radar power is
   taken out of dB to linear, ``P~ = sqrt(P) exp(-2 alpha d)``. Both modalities are then
   normalised *separately* (``normalize_intensity``).
3. **Cylindrical projection** (``CylindricalProjector``): geometry (x, y, z), intensity and
   a validity mask on an H x W image at the LiDAR's resolution (32 x 675 for the Helios).

Intensity normalisation (``PreprocessConfig.normalization``)
------------------------------------------------------------
Eq. 9 says the pseudo radar intensity is *proportional* to the LiDAR intensity for the
same material, independently of the position. A per-frame scale normalisation keeps that
proportionality, so the default is ``robust_max``: each frame's values are divided by
their ``percentile_high`` percentile (over finite, positive values) and clipped to [0, 1].
It is deterministic, needs no dataset statistics and ignores a few very bright outliers.
A log then min-max normalisation (``log_minmax``) is available, but note that it makes
raw and pseudo radar power the same up to the tiny attenuation term (log sqrt P = log P / 2,
and min-max removes the factor), so it undoes the alignment. ``fixed`` divides by a fixed
per-modality scale (per-dataset statistics) and clips. Non-finite inputs give 0.

Cylindrical image conventions (``CylindricalProjector``)
--------------------------------------------------------
- Columns: azimuth ``phi = atan2(y, x)`` in the LiDAR frame (x forward, y left),
  ``col = floor((pi - phi) / dtheta) mod W`` with ``dtheta = 2 pi / W``. Column 0 starts
  right behind the sensor (phi = +pi, behind-left), u grows **clockwise seen from above**
  (left, forward, right, behind-right), so the image reads like a panorama seen from the
  sensor: left of the image is left of the robot. Column ``c`` is centred on azimuth
  ``pi - (c + 0.5) dtheta``; with W = 675 the forward direction (phi = 0) is the centre of
  column 337, and the forward-looking radar lands in the middle of the image, never
  across the wrap. (This is the paper's ``u = atan2(y, x) / dtheta`` flipped and offset.)
- Rows: row 0 is the **highest** elevation (image up is up). With a ring table (the
  Helios's 32 non-uniform beams, ``ring_elevations_deg`` in ring order) a point with a
  ring index goes to that ring's row; a point without one (radar, or a driver without
  rings) goes to the row of the nearest ring elevation ``asin(z / r)``. Points more than
  ``row_margin_deg`` beyond the outermost rings are not projected. Without a ring table
  the rows split ``[fov_down_deg, fov_up_deg]`` evenly (HDL-64: 64 x 768).
- Each pixel keeps the **nearest** point (smallest range; ties: lowest point index).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ltr2_core.config import default_config_dir, load_section
from ltr2_core.frames import LidarFrame, RadarFrame

__all__ = [
    "NormalizationConfig",
    "PreprocessConfig",
    "load_preprocess_config",
    "default_config_dir",
    "check_transform",
    "crop_lidar_fov",
    "fov_mask",
    "radar_power_db",
    "radar_has_power",
    "pseudo_radar_intensity",
    "normalize_intensity",
    "Projection",
    "CylindricalProjector",
    "PreprocessedPair",
    "preprocess_pair",
    "collate_pairs",
]


# -- configuration ---------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class NormalizationConfig(_Model):
    """How each modality's intensity is brought to [0, 1] (separately, per frame)."""

    #: robust_max (x / p_high, keeps eq. 9's proportionality) | log_minmax | fixed
    method: Literal["robust_max", "log_minmax", "fixed"] = "robust_max"
    percentile_low: float = Field(1.0, ge=0.0, le=100.0)  #: log_minmax only
    percentile_high: float = Field(99.0, ge=0.0, le=100.0)  #: robust_max and log_minmax
    #: fixed: x / scale (per-dataset statistics); LiDAR driver units (rslidar 0..255)
    lidar_fixed_scale: float = Field(255.0, gt=0.0)
    #: fixed: pseudo radar units, sqrt(linear SNR): 500 is a 54 dB return (about p99 in the simulator)
    radar_fixed_scale: float = Field(500.0, gt=0.0)

    @model_validator(mode="after")
    def _check_percentiles(self) -> NormalizationConfig:
        if self.percentile_low >= self.percentile_high:
            raise ValueError("normalization.percentile_low must be below percentile_high")
        return self


class PreprocessConfig(_Model):
    """``preprocess:`` section of ``config/ltr2.yaml`` (paper Sec. IV-A, Tab. param)."""

    #: full azimuth width of the LiDAR mask around the prior (the radar's FOV widened)
    theta_mask_deg: float = Field(135.0, gt=0.0, le=360.0)
    elevation_mask_deg: tuple[float, float] = (-30.0, 30.0)  #: widened elevation band, radar frame
    min_range_m: float = Field(0.0, ge=0.0)  #: from the prior radar pose (both modalities)
    max_range_m: float = Field(80.0, gt=0.0)  #: from the prior radar pose (both modalities)
    atmospheric_alpha_per_km: float = Field(0.03, ge=0.0)  #: alpha of eq. 8 (the pseudo radar intensity)
    image_rows: int = Field(32, gt=0)  #: the Helios-32's rings
    image_cols: int = Field(675, gt=0)  #: 360 deg / 675 columns
    #: non-uniform beams: a point's ring index picks its row (one row per ring) where it has one
    rows_by_ring: bool = True
    lidar_config: str = "sensors/helios32.yaml"  #: ring elevations come from here (config dir)
    ring_elevations_deg: list[float] | None = None  #: explicit ring table, overrides lidar_config
    fov_up_deg: float = 15.0  #: uniform rows when there is no ring table
    fov_down_deg: float = -55.0
    row_margin_deg: float = Field(2.0, ge=0.0)  #: beyond the outermost rings: not projected
    normalization: NormalizationConfig = NormalizationConfig()  #: each modality separately, per frame, to [0, 1]

    @model_validator(mode="after")
    def _check(self) -> PreprocessConfig:
        lo, hi = self.elevation_mask_deg
        if lo >= hi:
            raise ValueError("elevation_mask_deg must be [low, high] with low < high")
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        if self.fov_down_deg >= self.fov_up_deg:
            raise ValueError("fov_down_deg must be below fov_up_deg")
        return self


def load_preprocess_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None
                           ) -> PreprocessConfig:
    """Read the ``preprocess`` section of ``path`` (default ``<config dir>/ltr2.yaml``).

    ``path`` is the YAML file or the directory holding ``ltr2.yaml``. A missing section
    gives the paper's defaults.

    ``overrides`` are dotted keys relative to the section (``{"normalization.method":
    "fixed"}``; a leading ``preprocess.`` is accepted); an unknown key raises KeyError.
    """
    return load_section("preprocess", PreprocessConfig, path, overrides)


# -- transforms and FOV crop -----------------------------------------------------------


def check_transform(T: np.ndarray, name: str = "T_l_r_prior") -> np.ndarray:
    """Return T as a (4, 4) float64 rigid transform or raise a ValueError that says why."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} has non-finite entries (NaN or inf): no prior pose to preprocess with")
    R = T[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-3 or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation is not orthonormal with det +1")
    if np.max(np.abs(T[3] - (0.0, 0.0, 0.0, 1.0))) > 1e-9:
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]")
    return T


def _points_in_radar(points_l: np.ndarray, T_l_r: np.ndarray) -> np.ndarray:
    """LiDAR-frame points expressed in the radar frame: p_r = T_l_r^-1 p_l."""
    R, t = T_l_r[:3, :3], T_l_r[:3, 3]
    return (points_l - t) @ R  # R^T (p - t), row-wise


def fov_mask(points_l: np.ndarray, T_l_r_prior: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """(N,) bool: LiDAR-frame points inside the widened radar FOV around the prior radar pose."""
    T = check_transform(T_l_r_prior)
    pts = np.asarray(points_l, dtype=float).reshape(-1, 3)
    finite = np.all(np.isfinite(pts), axis=1)
    p = _points_in_radar(np.where(finite[:, None], pts, 0.0), T)
    rng = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    half_az = np.deg2rad(cfg.theta_mask_deg) / 2.0
    el_lo, el_hi = np.deg2rad(cfg.elevation_mask_deg)
    return (finite & (np.abs(az) <= half_az) & (el >= el_lo) & (el <= el_hi)
            & (rng >= cfg.min_range_m) & (rng <= cfg.max_range_m) & (rng > 0.0))


def _subset(arr: np.ndarray | None, keep: np.ndarray) -> np.ndarray | None:
    return None if arr is None else np.asarray(arr)[keep]


def crop_lidar_fov(lidar: LidarFrame, T_l_r_prior: np.ndarray, cfg: PreprocessConfig) -> LidarFrame:
    """The LiDAR points inside the radar's FOV seen from the prior pose (widened, see module doc).

    Non-finite points are dropped too. Every per-point array (intensity, ring, timestamps)
    is cut the same way; the result is a new ``LidarFrame``.
    """
    keep = fov_mask(lidar.points, T_l_r_prior, cfg)
    return LidarFrame(
        stamp=lidar.stamp,
        points=np.asarray(lidar.points, dtype=float).reshape(-1, 3)[keep],
        intensity=np.asarray(lidar.intensity, dtype=float).reshape(-1)[keep],
        frame_id=lidar.frame_id,
        ring=_subset(lidar.ring, keep),
        timestamps=_subset(lidar.timestamps, keep),
        num_rings=lidar.num_rings,
    )


# -- radar intensity alignment ---------------------------------------------------------


def radar_power_db(radar: RadarFrame) -> np.ndarray:
    """The received power in dB (up to a constant) of every radar point.

    ``snr_db`` (Oculii) is a received power above the noise floor already. ``rcs_dbsm``
    (VoD, TJ4D) is a radar cross-section, which the radar equation turns into received power
    by ``- 40 log10(d)`` (eq. 4 up to the constant K'); d is clamped at 0.1 m.
    """
    p = np.asarray(radar.power_db, dtype=float).reshape(-1)
    if radar.power_kind == "rcs_dbsm":
        d = np.maximum(np.linalg.norm(np.asarray(radar.points, dtype=float).reshape(-1, 3), axis=1), 0.1)
        return p - 40.0 * np.log10(d)
    if radar.power_kind != "snr_db":
        raise ValueError(f"unknown radar power_kind '{radar.power_kind}' (snr_db or rcs_dbsm)")
    return p


def radar_has_power(radar: RadarFrame) -> bool:
    """Whether the frame carries power readings: some point has a finite power.

    A radar configured without a power field gives NaN throughout (``ltr2_cmr.adapters``, and
    the runs recorded from it); its points are kept with intensity 0, so the network runs
    without the intensity input instead of losing the whole frame.
    """
    p = np.asarray(radar.power_db, dtype=float).reshape(-1)
    return bool(np.isfinite(p).any()) or len(radar) == 0


def pseudo_radar_intensity(power_db: np.ndarray, range_m: np.ndarray, alpha_per_km: float = 0.03) -> np.ndarray:
    """Eq. 8: ``sqrt(P_lin) * exp(-2 alpha d)`` with ``P_lin = 10^(P_dB / 10)``.

    ``range_m`` in metres, ``alpha_per_km`` per kilometre (the paper's 0.03 km^-1).
    Non-finite inputs give NaN (``normalize_intensity`` turns them into 0).
    """
    p_db = np.asarray(power_db, dtype=float)
    d = np.asarray(range_m, dtype=float)
    alpha_per_m = float(alpha_per_km) / 1000.0
    with np.errstate(over="ignore", invalid="ignore"):
        return np.sqrt(10.0 ** (p_db / 10.0)) * np.exp(-2.0 * alpha_per_m * d)


def normalize_intensity(values: np.ndarray, cfg: NormalizationConfig | PreprocessConfig,
                        modality: Literal["lidar", "radar"] = "lidar") -> np.ndarray:
    """One frame's intensities to [0, 1] float32 (see module doc); non-finite values give 0.

    ``modality`` only picks the scale of the ``fixed`` method.
    """
    if isinstance(cfg, PreprocessConfig):
        cfg = cfg.normalization
    x = np.asarray(values, dtype=float).reshape(-1)
    out = np.zeros(x.shape, dtype=np.float32)
    ok = np.isfinite(x)
    pos = ok & (x > 0.0)
    if not np.any(pos):
        return out.reshape(np.shape(values))
    if cfg.method == "robust_max":
        scale = float(np.percentile(x[pos], cfg.percentile_high))
        out[ok] = np.clip(x[ok] / scale, 0.0, 1.0)
    elif cfg.method == "fixed":
        scale = cfg.lidar_fixed_scale if modality == "lidar" else cfg.radar_fixed_scale
        out[ok] = np.clip(x[ok] / scale, 0.0, 1.0)
    elif cfg.method == "log_minmax":
        y = np.log10(x[pos])
        lo, hi = np.percentile(y, [cfg.percentile_low, cfg.percentile_high])
        if hi - lo <= 1e-12:
            out[pos] = 1.0
        else:
            out[pos] = np.clip((y - lo) / (hi - lo), 0.0, 1.0)
    else:  # pragma: no cover - pydantic restricts the method
        raise ValueError(f"unknown normalization method '{cfg.method}'")
    return out.reshape(np.shape(values))


# -- cylindrical projection ------------------------------------------------------------


class Projection(NamedTuple):
    """Result of ``CylindricalProjector.project``."""

    geometry: np.ndarray  #: (H, W, 3) float32, xyz of the winning point, 0 where empty
    intensity: np.ndarray  #: (H, W) float32, value of the winning point, 0 where empty
    mask: np.ndarray  #: (H, W) bool, a point landed here
    pixels: np.ndarray  #: (N, 2) int64 (row, col) of every input point, -1 if not projected


class CylindricalProjector:
    """Points to an H x W cylindrical image and back (conventions in the module doc).

    ``elevations_deg`` lists the rows' elevations **in ring order** (ring 0 first, any
    order of angles); with ``rows_by_ring`` a point's ring index picks its row.
    """

    def __init__(self, rows: int, cols: int, elevations_deg: np.ndarray | list[float],
                 rows_by_ring: bool = True, row_margin_deg: float = 2.0):
        elev = np.deg2rad(np.asarray(elevations_deg, dtype=float).reshape(-1))
        if elev.size != rows:
            raise ValueError(f"{elev.size} ring elevations for {rows} image rows")
        if rows < 1 or cols < 1:
            raise ValueError("the image needs at least one row and one column")
        if not np.all(np.isfinite(elev)) or len(np.unique(elev)) != elev.size:
            raise ValueError("ring elevations must be finite and distinct")
        self.rows, self.cols = int(rows), int(cols)
        self.rows_by_ring = bool(rows_by_ring)
        self.dtheta = 2.0 * np.pi / self.cols
        order_desc = np.argsort(-elev, kind="stable")  # row -> ring
        self.row_to_ring = order_desc
        self.ring_to_row = np.empty(rows, dtype=np.int64)
        self.ring_to_row[order_desc] = np.arange(rows)
        self.row_elevation = elev[order_desc]  #: (H,) radians, decreasing
        self._asc = self.row_elevation[::-1]
        self._mids = 0.5 * (self._asc[:-1] + self._asc[1:])
        self.margin = np.deg2rad(row_margin_deg)

    # -- constructors --------------------------------------------------------------

    @classmethod
    def uniform(cls, rows: int, cols: int, fov_up_deg: float, fov_down_deg: float) -> CylindricalProjector:
        """Evenly spaced rows over [fov_down, fov_up] (row centres), e.g. an HDL-64."""
        step = (fov_up_deg - fov_down_deg) / rows
        centres = fov_up_deg - (np.arange(rows) + 0.5) * step
        return cls(rows, cols, centres[::-1], rows_by_ring=False, row_margin_deg=step / 2.0)

    @classmethod
    def from_config(cls, cfg: PreprocessConfig | None = None, config_dir: str | Path | None = None
                    ) -> CylindricalProjector:
        """From ``cfg`` and the LiDAR's sensor file (``cfg.lidar_config``, its ring elevations)."""
        cfg = cfg or load_preprocess_config()
        elev = cfg.ring_elevations_deg
        if elev is None and cfg.lidar_config:
            path = Path(cfg.lidar_config)
            if not path.is_absolute():
                path = Path(config_dir or default_config_dir()) / path
            try:
                with open(path) as f:
                    sensor = yaml.safe_load(f) or {}
            except FileNotFoundError as exc:
                raise FileNotFoundError(f"LiDAR config not found: {path}") from exc
            elev = sensor.get("ring_elevations_deg")
        if elev is None:
            return cls.uniform(cfg.image_rows, cfg.image_cols, cfg.fov_up_deg, cfg.fov_down_deg)
        if len(elev) != cfg.image_rows:
            raise ValueError(f"image_rows is {cfg.image_rows} but the LiDAR has {len(elev)} rings")
        return cls(cfg.image_rows, cfg.image_cols, elev, rows_by_ring=cfg.rows_by_ring,
                   row_margin_deg=cfg.row_margin_deg)

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    # -- angles <-> pixels ---------------------------------------------------------

    def column_of(self, azimuth: np.ndarray) -> np.ndarray:
        """Column of an azimuth (radians, atan2(y, x)): ``floor((pi - az) / dtheta) mod W``."""
        c = np.floor((np.pi - np.asarray(azimuth, dtype=float)) / self.dtheta).astype(np.int64)
        return np.mod(c, self.cols)

    def column_azimuth(self, cols: np.ndarray) -> np.ndarray:
        """Azimuth (radians) of a column's centre: ``pi - (c + 0.5) dtheta``, wrapped to (-pi, pi]."""
        az = np.pi - (np.asarray(cols, dtype=float) + 0.5) * self.dtheta
        return np.arctan2(np.sin(az), np.cos(az))

    def row_of_elevation(self, elevation: np.ndarray) -> np.ndarray:
        """Row of the nearest ring elevation; -1 beyond the outermost rings by more than the margin."""
        el = np.asarray(elevation, dtype=float)
        k = np.searchsorted(self._mids, el)  # index in ascending order
        row = (self.rows - 1 - k).astype(np.int64)
        out = (el > self._asc[-1] + self.margin) | (el < self._asc[0] - self.margin) | ~np.isfinite(el)
        row[out] = -1
        return row

    def pixels_of(self, points: np.ndarray, ring: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) int64 (row, col) of each point; -1 where it is not projected (non-finite, r = 0)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        n = pts.shape[0]
        pix = np.full((n, 2), -1, dtype=np.int64)
        if n == 0:
            return pix
        finite = np.all(np.isfinite(pts), axis=1)
        p = np.where(finite[:, None], pts, 0.0)
        r = np.linalg.norm(p, axis=1)
        ok = finite & (r > 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            el = np.arcsin(np.clip(p[:, 2] / np.where(r > 0, r, 1.0), -1.0, 1.0))
        row = self.row_of_elevation(np.where(ok, el, np.nan))
        if ring is not None and self.rows_by_ring:
            ring = np.asarray(ring).reshape(-1).astype(np.int64)
            if ring.shape[0] != n:
                raise ValueError(f"ring has {ring.shape[0]} entries for {n} points")
            has_ring = (ring >= 0) & (ring < self.rows)
            row = np.where(has_ring & ok, self.ring_to_row[np.clip(ring, 0, self.rows - 1)], row)
        col = self.column_of(np.arctan2(p[:, 1], p[:, 0]))
        good = ok & (row >= 0)
        pix[good, 0] = row[good]
        pix[good, 1] = col[good]
        return pix

    def index_image(self, points: np.ndarray, ring: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) int64 index of the nearest point per pixel (-1 where empty) and the (N, 2) pixels."""
        pix = self.pixels_of(points, ring)
        index = np.full(self.shape, -1, dtype=np.int64)
        sel = np.flatnonzero(pix[:, 0] >= 0)
        if sel.size:
            r = np.linalg.norm(np.asarray(points, dtype=float).reshape(-1, 3)[sel], axis=1)
            flat = pix[sel, 0] * self.cols + pix[sel, 1]
            order = np.lexsort((sel, r, flat))  # by pixel, then range, then point index
            flat_sorted = flat[order]
            first = np.ones(order.size, dtype=bool)
            first[1:] = flat_sorted[1:] != flat_sorted[:-1]
            winners = sel[order[first]]
            index.reshape(-1)[flat_sorted[first]] = winners
        return index, pix

    def project(self, points: np.ndarray, values: np.ndarray | None = None,
                ring: np.ndarray | None = None) -> Projection:
        """Geometry (xyz), intensity (``values``) and mask images, nearest point per pixel."""
        return self.project_with_index(points, values, ring)[0]

    def project_with_index(self, points: np.ndarray, values: np.ndarray | None = None,
                           ring: np.ndarray | None = None) -> tuple[Projection, np.ndarray]:
        """``project`` plus the (H, W) index image of the winning points (-1 where empty)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        index, pix = self.index_image(pts, ring)
        mask = index >= 0
        geometry = np.zeros((*self.shape, 3), dtype=np.float32)
        intensity = np.zeros(self.shape, dtype=np.float32)
        geometry[mask] = pts[index[mask]]
        if values is not None:
            vals = np.asarray(values, dtype=float).reshape(-1)
            if vals.shape[0] != pts.shape[0]:
                raise ValueError(f"{vals.shape[0]} values for {pts.shape[0]} points")
            v = vals[index[mask]]
            intensity[mask] = np.where(np.isfinite(v), v, 0.0)
        return Projection(geometry, intensity, mask, pix), index

    def unproject(self, rows: np.ndarray, cols: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """(N, 3) points at the pixels' centre directions (row elevation, column azimuth) and range."""
        rows = np.asarray(rows, dtype=np.int64)
        el = self.row_elevation[rows]
        az = self.column_azimuth(cols)
        r = np.asarray(ranges, dtype=float)
        ce = np.cos(el)
        return np.stack([r * ce * np.cos(az), r * ce * np.sin(az), r * np.sin(el)], axis=-1)

    def unproject_image(self, geometry: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """(M, 3) pixel-centre points of a geometry image's valid pixels, at their ranges."""
        rows, cols = np.nonzero(mask)
        return self.unproject(rows, cols, np.linalg.norm(geometry[rows, cols].astype(float), axis=1))


# -- the pair --------------------------------------------------------------------------


@dataclass
class PreprocessedPair:
    """What the CMR network consumes for one (LiDAR, radar) pair. All images are H x W.

    Images are float32 (masks bool, index images int32), everything in the **LiDAR
    frame**: the radar points were mapped by ``T_l_r_prior``. Index images point into the
    per-point arrays (``lidar_points`` / ``radar_points``), -1 where a pixel is empty.
    ``radar_doppler`` is the radar's own radial velocity (positive receding, w.r.t. the
    radar), which a rigid transform does not change.
    """

    lidar_stamp: float
    radar_stamp: float
    T_l_r_prior: np.ndarray  #: (4, 4) float64
    lidar_geometry: np.ndarray  #: (H, W, 3)
    lidar_intensity: np.ndarray  #: (H, W) normalised LiDAR intensity
    lidar_mask: np.ndarray  #: (H, W) bool
    lidar_index: np.ndarray  #: (H, W) int32
    radar_geometry: np.ndarray  #: (H, W, 3)
    radar_intensity: np.ndarray  #: (H, W) normalised pseudo radar intensity
    radar_mask: np.ndarray  #: (H, W) bool
    radar_index: np.ndarray  #: (H, W) int32
    radar_doppler: np.ndarray  #: (H, W) m/s, 0 where empty
    lidar_points: np.ndarray  #: (N, 3) cropped LiDAR points
    lidar_values: np.ndarray  #: (N,) normalised LiDAR intensity
    radar_points: np.ndarray  #: (M, 3) radar points in the LiDAR frame (range-gated)
    radar_values: np.ndarray  #: (M,) normalised pseudo radar intensity
    radar_doppler_points: np.ndarray  #: (M,)
    radar_raw_power_db: np.ndarray  #: (M,) the driver's power (after the RCS conversion)
    meta: dict[str, Any] = field(default_factory=dict)

    IMAGE_FIELDS = ("lidar_geometry", "lidar_intensity", "lidar_mask", "lidar_index", "radar_geometry",
                    "radar_intensity", "radar_mask", "radar_index", "radar_doppler")

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.lidar_mask.shape)  # type: ignore[return-value]

    def images(self) -> dict[str, np.ndarray]:
        """The image arrays by name (HWC as stored), plus ``T_l_r_prior``."""
        out = {name: getattr(self, name) for name in self.IMAGE_FIELDS}
        out["T_l_r_prior"] = self.T_l_r_prior
        return out

    def to_torch(self, device: Any = None) -> dict[str, Any]:
        """Channel-first torch tensors without a batch axis: geometry (3, H, W), others (1, H, W)."""
        import torch  # optional dependency

        out: dict[str, Any] = {}
        for name, arr in self.images().items():
            if arr.ndim == 3:
                arr = np.moveaxis(arr, -1, 0)
            elif arr.ndim == 2 and name != "T_l_r_prior":
                arr = arr[None]
            out[name] = torch.from_numpy(np.ascontiguousarray(arr)).to(device)
        return out


def collate_pairs(pairs: list[PreprocessedPair]) -> dict[str, np.ndarray]:
    """Stack the image fields of several pairs (same image size) on a leading batch axis."""
    if not pairs:
        raise ValueError("collate_pairs needs at least one pair")
    shapes = {p.shape for p in pairs}
    if len(shapes) != 1:
        raise ValueError(f"pairs have different image sizes: {sorted(shapes)}")
    return {name: np.stack([p.images()[name] for p in pairs]) for name in pairs[0].images()}


def preprocess_pair(lidar: LidarFrame, radar: RadarFrame, T_l_r_prior: np.ndarray,
                    cfg: PreprocessConfig | None = None, projector: CylindricalProjector | None = None
                    ) -> PreprocessedPair:
    """Sec. IV-A on one pair: crop, align intensities, normalise separately, project both.

    The radar points are mapped into the LiDAR frame by the prior and kept within
    ``[min_range_m, max_range_m]`` of the radar; the LiDAR is cropped to the widened radar
    FOV (``crop_lidar_fov``); the LiDAR rows come from its rings, the radar's from the
    nearest ring elevation. Raises ValueError for a non-finite or non-rigid prior.
    """
    cfg = cfg or load_preprocess_config()
    T = check_transform(T_l_r_prior)
    projector = projector or CylindricalProjector.from_config(cfg)

    cropped = crop_lidar_fov(lidar, T, cfg)
    lidar_values = normalize_intensity(cropped.intensity, cfg, "lidar")
    lp, lidar_index = projector.project_with_index(cropped.points, lidar_values, cropped.ring)

    r_pts = np.asarray(radar.points, dtype=float).reshape(-1, 3)
    power_db = radar_power_db(radar) if len(r_pts) else np.zeros(0)
    doppler = np.asarray(radar.doppler, dtype=float).reshape(-1)
    if not (len(power_db) == len(doppler) == len(r_pts)):
        raise ValueError(f"radar frame: {len(r_pts)} points, {len(power_db)} powers, {len(doppler)} Dopplers")
    rng = np.linalg.norm(r_pts, axis=1)
    # a frame without power readings keeps its points (intensity 0, see radar_has_power)
    power_ok = np.isfinite(power_db) if radar_has_power(radar) else np.ones(len(r_pts), dtype=bool)
    keep = (np.all(np.isfinite(r_pts), axis=1) & power_ok
            & (rng >= cfg.min_range_m) & (rng <= cfg.max_range_m) & (rng > 0.0))
    r_pts, power_db, doppler, rng = r_pts[keep], power_db[keep], doppler[keep], rng[keep]
    pseudo = pseudo_radar_intensity(power_db, rng, cfg.atmospheric_alpha_per_km)
    radar_values = normalize_intensity(pseudo, cfg, "radar")
    r_in_l = r_pts @ T[:3, :3].T + T[:3, 3]
    rp, radar_index = projector.project_with_index(r_in_l, radar_values)
    doppler_img = np.zeros(projector.shape, dtype=np.float32)
    doppler_img[rp.mask] = np.nan_to_num(doppler[radar_index[rp.mask]])

    f32 = np.float32
    return PreprocessedPair(
        lidar_stamp=float(lidar.stamp),
        radar_stamp=float(radar.stamp),
        T_l_r_prior=T.copy(),
        lidar_geometry=lp.geometry,
        lidar_intensity=lp.intensity,
        lidar_mask=lp.mask,
        lidar_index=lidar_index.astype(np.int32),
        radar_geometry=rp.geometry,
        radar_intensity=rp.intensity,
        radar_mask=rp.mask,
        radar_index=radar_index.astype(np.int32),
        radar_doppler=doppler_img,
        lidar_points=cropped.points.astype(f32),
        lidar_values=lidar_values.astype(f32),
        radar_points=r_in_l.astype(f32),
        radar_values=radar_values.astype(f32),
        radar_doppler_points=doppler.astype(f32),
        radar_raw_power_db=power_db.astype(f32),
        meta={"normalization": cfg.normalization.method, "lidar_points_in": len(lidar),
              "radar_points_in": len(radar), "lidar_frame": lidar.frame_id, "radar_frame": radar.frame_id},
    )
