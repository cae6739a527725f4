"""Correlative yaw search: a coarse start for any registration when the prior's heading is far
off (beyond the paper).

Why: every method here, the CMR network included, converges only from a prior within about
10° of the true heading (stop 25, held-out open loop: with 15° of extra yaw noise 41 % of the
CMR's pairs keep a yaw error over 2°, almost all of them those whose prior was more than 10°
off). A heading that far off happens after a dropped sensor, a wheel slip in place or a
relocalisation from place recognition. The search scores a grid of headings and small shifts
about the prior in a 2-D likelihood field of the teach scan (real-time correlative scan
matching, Olson 2009) and hands the best one to the method as its start.

- The field is built once per teach node (cached on the prepared target): the LiDAR points
  between ``band_m`` above the ground (the ground height is the median height of the points
  below the sensor in a ring around it) are marked on a ``cell_m`` grid, and each cell holds
  ``exp(-d^2 / 2 sigma_m^2)`` of its distance ``d`` to the nearest marked cell
  (``scipy.ndimage.distance_transform_edt``).
- A radar frame's points in the same height band (by the prior; yaw does not move them in
  height) are rotated about the radar by each candidate yaw, shifted by each candidate offset,
  and looked up in the field: a hypothesis' score is their mean value, and a heading's score
  that of its best offset. The prior's heading is one of them; another replaces it only when
  it scores ``min_gain + gain_per_deg * |turn|`` higher (a flat field, as in a featureless
  corridor, keeps the prior; an aliased heading far off must be clearly better). The offsets
  only score the headings unless ``apply_shift``: the start keeps the prior's position.

Written with numpy rather than a library's branch-and-bound matcher: the grid is small
(91 headings x 9 offsets x at most 100 points, about 1.5 ms), and the field is one scipy call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator


class YawSearchConfig(BaseModel):
    """``registration.yaw_search``: the correlative search in front of every method."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = False
    range_deg: float = Field(45.0, gt=0.0, le=180.0)  #: headings searched on each side of the prior
    step_deg: float = Field(1.0, gt=0.0)
    shift_m: float = Field(0.4, ge=0.0)  #: offsets searched on each side of the prior, x and y
    shift_step_m: float = Field(0.4, gt=0.0)
    cell_m: float = Field(0.25, gt=0.0)  #: likelihood-field resolution
    sigma_m: float = Field(0.4, gt=0.0)  #: likelihood-field width
    extent_m: float = Field(40.0, gt=0.0)  #: the field covers +-extent_m about the LiDAR
    band_m: tuple[float, float] = (0.4, 3.0)  #: height band above the ground, LiDAR and radar alike
    ground_ring_m: tuple[float, float] = (2.0, 12.0)  #: where the ground height is measured
    min_points: int = Field(10, ge=1)  #: fewer radar points in the band: no search
    max_points: int = Field(100, ge=1)  #: more: every n-th of them (the cost is linear in points)
    min_gain: float = Field(0.05, ge=0.0)  #: a heading must beat the prior's by this ...
    #: ... plus this per degree away from it: an aliased heading at the edge of the search
    #: scores a little above a poor prior in a crowd (stop 26, pedestrians: two 45° flips)
    gain_per_deg: float = Field(0.005, ge=0.0)
    #: hand the best hypothesis' offset on with its heading (false: the offsets only score the
    #: headings, each at its best offset, and the start keeps the prior's position)
    apply_shift: bool = False

    @field_validator("band_m", "ground_ring_m")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"needs (low, high) with low < high, got {v}")
        return v


@dataclass
class LikelihoodField:
    """The cached 2-D field of one teach scan (LiDAR frame)."""

    field: np.ndarray  #: (N, N) float32, 1 on a structure, falling off with distance
    origin: float  #: x = y = origin at cell (0, 0)'s corner
    cell: float
    ground_z: float

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Field values at (..., 2) points; 0 outside the grid (its border cells are 0)."""
        n = self.field.shape[0]
        ij = np.clip(((xy - self.origin) * (1.0 / self.cell)).astype(np.int32), 0, n - 1)
        return self.field.ravel()[ij[..., 0] * n + ij[..., 1]]


def build_field(points: np.ndarray, cfg: YawSearchConfig) -> LikelihoodField | None:
    """The field of a LiDAR scan (M, 3) in its own frame; None when no point is in the band."""
    from scipy.ndimage import distance_transform_edt

    r = np.hypot(points[:, 0], points[:, 1])
    lo, hi = cfg.ground_ring_m
    ground = points[(r >= lo) & (r <= hi) & (points[:, 2] < 0.0), 2]
    if len(ground) == 0:
        return None
    ground_z = float(np.median(ground))
    z = points[:, 2] - ground_z
    keep = (z >= cfg.band_m[0]) & (z <= cfg.band_m[1])
    n = int(np.ceil(2.0 * cfg.extent_m / cfg.cell_m))
    origin = -0.5 * n * cfg.cell_m
    ij = np.floor((points[keep, :2] - origin) / cfg.cell_m).astype(np.int64)
    ij = ij[(ij >= 0).all(1) & (ij < n).all(1)]
    if len(ij) == 0:
        return None
    occupied = np.zeros((n, n), bool)
    occupied[ij[:, 0], ij[:, 1]] = True
    d = distance_transform_edt(~occupied) * cfg.cell_m
    field = np.exp(-0.5 * (d / cfg.sigma_m) ** 2).astype(np.float32)
    field[[0, -1], :] = field[:, [0, -1]] = 0.0  # so a point off the grid, clipped onto the border, scores 0
    return LikelihoodField(field, origin, cfg.cell_m, ground_z)


@dataclass
class YawSearchResult:
    T_start: np.ndarray  #: the start handed to the method (the prior when nothing beat it)
    yaw_deg: float  #: the heading change about the radar, 0 when the prior stands
    shift_m: tuple[float, float]  #: the offset in the LiDAR frame
    score: float  #: mean field value of the chosen hypothesis
    prior_score: float
    moved: bool
    why: str = ""  #: why no search ran ('' when it did)


def _grid(half: float, step: float) -> np.ndarray:
    n = int(np.floor(half / step + 1e-9))
    return np.arange(-n, n + 1) * step


def yaw_search(field: LikelihoodField | None, radar_pts: np.ndarray, T_prior: np.ndarray,
               cfg: YawSearchConfig) -> YawSearchResult:
    """The best of the grid of starts ``T_prior @ Rz(yaw)`` shifted by (dx, dy) in the LiDAR
    frame, for radar points (N, 3) in their own frame."""
    stay = YawSearchResult(T_prior, 0.0, (0.0, 0.0), float("nan"), float("nan"), False)
    if field is None:
        stay.why = "no structure in the teach scan's height band"
        return stay
    z = radar_pts @ T_prior[2, :3] + T_prior[2, 3] - field.ground_z
    pts = radar_pts[(z >= cfg.band_m[0]) & (z <= cfg.band_m[1]), :2]
    if len(pts) < cfg.min_points:
        stay.why = f"{len(pts)} radar points in the height band (< min_points {cfg.min_points})"
        return stay
    if len(pts) > cfg.max_points:
        pts = pts[:: int(np.ceil(len(pts) / cfg.max_points))]
    pts = pts.astype(np.float32)  # float32 throughout: the grid lookups need no more
    yaw_grid = _grid(cfg.range_deg, cfg.step_deg)  # degrees, float64
    yaws = np.radians(yaw_grid).astype(np.float32)
    shifts = _grid(cfg.shift_m, cfg.shift_step_m).astype(np.float32)
    offsets = np.stack(np.meshgrid(shifts, shifts, indexing="ij"), -1).reshape(-1, 2)  # (K, 2)
    c, s = np.cos(yaws), np.sin(yaws)
    # the points rotated about the radar by each yaw, in the radar frame's x, y: (Y, N, 2)
    rot = np.stack([c[:, None] * pts[:, 0] - s[:, None] * pts[:, 1],
                    s[:, None] * pts[:, 0] + c[:, None] * pts[:, 1]], -1)
    # then into the LiDAR frame by the prior's planar part (its roll and pitch are small and
    # move nothing in the plane to first order)
    A = T_prior[:2, :2].astype(np.float32)
    lid = rot @ A.T + T_prior[:2, 3].astype(np.float32)  # (Y, N, 2)
    scores = field.lookup(lid[:, None] + offsets[None, :, None]).mean(-1)  # (Y, K)
    j0, k0 = len(yaws) // 2, len(offsets) // 2  # yaw 0, offset (0, 0): the prior
    per_heading = scores.max(1)  # each heading at its best offset
    # the prior's heading at its best offset is what another heading must beat (offsets only
    # score headings, unless apply_shift), by a margin that grows with the turn
    prior_score = float(scores[j0, k0] if cfg.apply_shift else per_heading[j0])
    margin = cfg.min_gain + cfg.gain_per_deg * np.abs(yaw_grid)
    j = int(np.argmax(per_heading - margin))
    k = int(np.argmax(scores[j]))
    best = float(scores[j, k])
    if best < prior_score + margin[j] or (j == j0 and (not cfg.apply_shift or k == k0)):  # nothing to hand on
        return YawSearchResult(T_prior, 0.0, (0.0, 0.0), prior_score, prior_score, False)
    Rz = np.eye(4)
    a = float(np.radians(yaw_grid[j]))
    Rz[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]  # float64: the start must stay rigid
    T = T_prior @ Rz
    shift = offsets[k] if cfg.apply_shift else np.zeros(2)
    T[:2, 3] += shift
    return YawSearchResult(T, float(yaw_grid[j]), (float(shift[0]), float(shift[1])), best, prior_score, True)
