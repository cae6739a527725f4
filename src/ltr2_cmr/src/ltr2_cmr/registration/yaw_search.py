"""Correlative yaw search: a coarse start for any registration when the prior's heading is far
off (beyond the paper).

Why: every method here, the CMR network included, converges only from a prior within about
10° of the true heading (held-out open loop: with 15° of extra yaw noise 41 % of the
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
- The fine stage (``fine_shift_m`` > 0) then corrects the start's position: offsets
  within +-0.8 m at 0.1 m and headings within +-2 deg about the heading stage's start are
  scored in a sharper field (sigma 0.2 m on 0.1 m cells), and the start moves to their
  posterior mean under a Gaussian prior of the prior's own position error. Why: the CMR
  network keeps much of a prior's position error (0.28 m left from priors over
  0.6 m off), so its result is only as good as its start.

Both fields are stored as uint8 (1/255 steps): 0.1 MB and 0.64 MB per teach node, which a
prepared target carries through the repeat's prefetch process.

Written with numpy rather than a library's branch-and-bound matcher: the grids are small
(91 headings x 9 offsets, then 9 headings x 289 offsets, at most 100 points), and a field is
one scipy call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class YawSearchConfig(BaseModel):
    """``registration.yaw_search``: the correlative search in front of every method (beyond the
    paper). Headings +-range_deg about the prior, each at its best offset within +-shift_m, are
    scored in a 2-D likelihood field of the teach scan; the best replaces the prior's heading
    when it scores min_gain + gain_per_deg * |turn| more (docs/cmr.md, "Correlative yaw
    search"). About 1.6 ms a frame, 2.5 ms with the fine stage."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = False
    range_deg: float = Field(45.0, gt=0.0, le=180.0)  #: headings searched on each side of the prior
    step_deg: float = Field(1.0, gt=0.0)
    shift_m: float = Field(0.4, ge=0.0)  #: offsets searched on each side of the prior, x and y
    shift_step_m: float = Field(0.4, gt=0.0)
    cell_m: float = Field(0.25, gt=0.0)  #: likelihood-field resolution
    sigma_m: float = Field(0.4, gt=0.0)  #: likelihood-field width
    extent_m: float = Field(40.0, gt=0.0)  #: the field covers +-extent_m about the LiDAR
    band_m: tuple[float, float] = (0.4, 3.0)  #: height band above the ground, LiDAR and radar alike
    #: where the ground height is measured (the median height below the sensor, this far out)
    ground_ring_m: tuple[float, float] = (2.0, 12.0)
    min_points: int = Field(10, ge=1)  #: fewer radar points in the band: no search
    max_points: int = Field(100, ge=1)  #: more: every n-th of them (the cost is linear in points)
    min_gain: float = Field(0.05, ge=0.0)  #: a heading must beat the prior's by this ...
    #: ... plus this per degree away from it: an aliased heading at the edge of the search
    #: scores a little above a poor prior in a crowd (pedestrians: two 45° flips)
    gain_per_deg: float = Field(0.005, ge=0.0)
    #: hand the best hypothesis' offset on with its heading (false: the offsets only score the
    #: headings, each at its best offset, and the start keeps the prior's position; handing the
    #: 0.4 m-grid offset on was 0.01 m worse at 0 deg)
    apply_shift: bool = False
    #: the fine stage after the heading (``fine_shift_m`` 0: off): offsets within +-fine_shift_m
    #: at fine_step_m and headings within +-fine_yaw_deg at fine_yaw_step_deg about the heading
    #: stage's start, scored in a second, sharper field (fine_sigma_m, fine_cell_m); the start
    #: moves to their posterior mean, exp((score - best) / fine_temperature) times a Gaussian
    #: prior of fine_prior_sigma_m per axis on the offset
    fine_shift_m: float = Field(0.0, ge=0.0)
    fine_step_m: float = Field(0.1, gt=0.0)
    fine_yaw_deg: float = Field(2.0, ge=0.0)
    fine_yaw_step_deg: float = Field(0.5, gt=0.0)
    fine_sigma_m: float = Field(0.2, gt=0.0)
    fine_cell_m: float = Field(0.1, gt=0.0)
    fine_temperature: float = Field(0.01, gt=0.0)  #: mean-field score per e-fold of likelihood
    fine_prior_sigma_m: float = Field(0.25, gt=0.0)  #: the prior's expected position error per axis

    @model_validator(mode="after")
    def _fine_step_on_cells(self) -> YawSearchConfig:
        cells = self.fine_step_m / self.fine_cell_m
        if abs(cells - round(cells)) > 1e-6:  # the fine offsets are whole-cell index shifts
            raise ValueError(f"fine_step_m ({self.fine_step_m}) must be a whole number of fine_cell_m "
                             f"({self.fine_cell_m})")
        return self

    @field_validator("band_m", "ground_ring_m")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] < v[1]:
            raise ValueError(f"needs (low, high) with low < high, got {v}")
        return v


@dataclass
class LikelihoodField:
    """The cached 2-D field of one teach scan (LiDAR frame)."""

    field: np.ndarray  #: (N, N), 1 on a structure, falling off with distance (float32, or uint8 in 1/255)
    origin: float  #: x = y = origin at cell (0, 0)'s corner
    cell: float
    ground_z: float
    fine: LikelihoodField | None = None  #: the fine stage's sharper field of the same points

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Field values at (..., 2) points; 0 outside the grid (its border cells are 0)."""
        n = self.field.shape[0]
        ij = np.clip(((xy - self.origin) * (1.0 / self.cell)).astype(np.int32), 0, n - 1)
        values = self.field.ravel()[ij[..., 0] * n + ij[..., 1]]
        return values * np.float32(1.0 / 255.0) if values.dtype == np.uint8 else values


def build_field(points: np.ndarray, cfg: YawSearchConfig) -> LikelihoodField | None:
    """The field of a LiDAR scan (M, 3) in its own frame (with its fine stage's sharper one when
    that is on); None when no point is in the band."""
    r = np.hypot(points[:, 0], points[:, 1])
    lo, hi = cfg.ground_ring_m
    ground = points[(r >= lo) & (r <= hi) & (points[:, 2] < 0.0), 2]
    if len(ground) == 0:
        return None
    ground_z = float(np.median(ground))
    z = points[:, 2] - ground_z
    xy = points[(z >= cfg.band_m[0]) & (z <= cfg.band_m[1]), :2]
    coarse = _rasterise(xy, cfg.extent_m, cfg.cell_m, cfg.sigma_m, ground_z)
    if coarse is not None and cfg.fine_shift_m > 0.0:
        coarse.fine = _rasterise(xy, cfg.extent_m, cfg.fine_cell_m, cfg.fine_sigma_m, ground_z)
    return coarse


def _rasterise(xy: np.ndarray, extent: float, cell: float, sigma: float, ground_z: float) -> LikelihoodField | None:
    """The field exp(-d^2 / 2 sigma^2) of points (M, 2) on a (2 extent / cell)^2 grid, in uint8
    (a quarter of float32's memory; 1/255 is far below any score difference used); None when no
    point falls on it."""
    from scipy.ndimage import distance_transform_edt

    n = int(np.ceil(2.0 * extent / cell))
    origin = -0.5 * n * cell
    ij = np.floor((xy - origin) / cell).astype(np.int64)
    ij = ij[(ij >= 0).all(1) & (ij < n).all(1)]
    if len(ij) == 0:
        return None
    occupied = np.zeros((n, n), bool)
    occupied[ij[:, 0], ij[:, 1]] = True
    field = np.exp(-0.5 * (distance_transform_edt(~occupied) * (cell / sigma)) ** 2)
    field[[0, -1], :] = field[:, [0, -1]] = 0.0  # so a point off the grid, clipped onto the border, scores 0
    return LikelihoodField(np.round(field * 255.0).astype(np.uint8), origin, cell, ground_z)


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


def _scores(field: LikelihoodField, pts: np.ndarray, T: np.ndarray, yaw_deg: np.ndarray,
            offsets: np.ndarray) -> np.ndarray:
    """Mean field value (Y, K) of the points (N, 2, radar frame) at the starts ``T @ Rz(yaw)``
    shifted by each offset (K, 2) in the LiDAR frame."""
    lid = _into_lidar(pts, T, yaw_deg)
    return field.lookup(lid[:, None] + offsets[None, :, None]).mean(-1)


def _into_lidar(pts: np.ndarray, T: np.ndarray, yaw_deg: np.ndarray) -> np.ndarray:
    """Radar points (N, 2) rotated about the radar by each yaw, then into the LiDAR frame by the
    start's planar part (its roll and pitch are small and move nothing in the plane to first
    order): (Y, N, 2) float32."""
    yaws = np.radians(yaw_deg).astype(np.float32)
    c, s = np.cos(yaws), np.sin(yaws)
    rot = np.stack([c[:, None] * pts[:, 0] - s[:, None] * pts[:, 1],
                    s[:, None] * pts[:, 0] + c[:, None] * pts[:, 1]], -1)
    return rot @ T[:2, :2].astype(np.float32).T + T[:2, 3].astype(np.float32)


def _scores_on_cells(field: LikelihoodField, pts: np.ndarray, T: np.ndarray, yaw_deg: np.ndarray,
                     cells: np.ndarray) -> np.ndarray:
    """``_scores`` for offsets of whole cells (K, 2), in float64: each rotated point's cell is
    found once and the offsets become integer shifts of its flat index (the fine grid has 30x
    the coarse one's hypotheses). A point whose shifted cells would leave the grid scores 0,
    as off the grid in ``lookup``."""
    lid = _into_lidar(pts, T, yaw_deg)
    n = field.field.shape[0]
    ij = np.floor((lid - field.origin) * (1.0 / field.cell)).astype(np.int64)
    pad = int(np.abs(cells).max())
    inside = ((ij >= pad) & (ij < n - pad)).all(-1)  # (Y, N)
    flat = np.where(inside, ij[..., 0] * n + ij[..., 1], pad * n + pad)  # parked on a valid cell, masked below
    shifts = cells[:, 0] * n + cells[:, 1]  # (K,)
    values = field.field.ravel()[flat[:, None, :] + shifts[None, :, None]]  # (Y, K, N)
    scale = 1.0 / 255.0 if values.dtype == np.uint8 else 1.0
    return (values * inside[:, None, :]).sum(-1, dtype=np.float64) * (scale / pts.shape[0])


def _offsets(half: float, step: float) -> np.ndarray:
    shifts = _grid(half, step).astype(np.float32)
    return np.stack(np.meshgrid(shifts, shifts, indexing="ij"), -1).reshape(-1, 2)  # (K, 2), (0, 0) in the middle


def _moved(T: np.ndarray, yaw_deg: float, shift: np.ndarray) -> np.ndarray:
    """``T @ Rz(yaw)`` shifted in the LiDAR frame, in float64 (the start must stay rigid)."""
    a = float(np.radians(yaw_deg))
    Rz = np.eye(4)
    Rz[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    out = T @ Rz
    out[:2, 3] += np.asarray(shift, dtype=np.float64)
    return out


def yaw_search(field: LikelihoodField | None, radar_pts: np.ndarray, T_prior: np.ndarray,
               cfg: YawSearchConfig, prior_sigma_m: float | None = None) -> YawSearchResult:
    """The best of the grid of starts ``T_prior @ Rz(yaw)`` shifted by (dx, dy) in the LiDAR
    frame, for radar points (N, 3) in their own frame; then, when ``fine_shift_m`` > 0, the
    posterior mean of the fine grid about it, with ``prior_sigma_m`` (default
    ``cfg.fine_prior_sigma_m``) as the start's position error per axis."""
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
    offsets = _offsets(cfg.shift_m, cfg.shift_step_m)
    scores = _scores(field, pts, T_prior, yaw_grid, offsets)  # (Y, K)
    j0, k0 = len(yaw_grid) // 2, len(offsets) // 2  # yaw 0, offset (0, 0): the prior
    per_heading = scores.max(1)  # each heading at its best offset
    # the prior's heading at its best offset is what another heading must beat (offsets only
    # score headings, unless apply_shift), by a margin that grows with the turn
    prior_score = float(scores[j0, k0] if cfg.apply_shift else per_heading[j0])
    margin = cfg.min_gain + cfg.gain_per_deg * np.abs(yaw_grid)
    j = int(np.argmax(per_heading - margin))
    k = int(np.argmax(scores[j]))
    best = float(scores[j, k])
    found = YawSearchResult(T_prior, 0.0, (0.0, 0.0), prior_score, prior_score, False)
    if not (best < prior_score + margin[j] or (j == j0 and (not cfg.apply_shift or k == k0))):
        shift = offsets[k] if cfg.apply_shift else np.zeros(2)
        found = YawSearchResult(_moved(T_prior, yaw_grid[j], shift), float(yaw_grid[j]),
                                (float(shift[0]), float(shift[1])), best, prior_score, True)
    if cfg.fine_shift_m > 0.0 and field.fine is not None:
        sigma = cfg.fine_prior_sigma_m if prior_sigma_m is None else float(prior_sigma_m)
        if not (np.isfinite(sigma) and sigma > 0.0):
            raise ValueError(f"prior_sigma_m must be finite and > 0, got {prior_sigma_m}")
        found = _fine_stage(field.fine, pts, found, cfg, sigma)
    return found


def _fine_stage(fine: LikelihoodField, pts: np.ndarray, found: YawSearchResult,
                cfg: YawSearchConfig, prior_sigma_m: float) -> YawSearchResult:
    """The heading stage's start moved to the posterior mean of the fine grid about it.

    The mean, not the best cell: along a corridor or a row of parked cars many offsets score
    about as well as the truth, and the best of them is as likely to be an alias as right; the
    mean stays near the start along such a direction and goes to the peak across it (Olson's
    correlative matching reads its covariance off the same grid). The Gaussian prior stands for
    the start's own error: a lone peak far out must score much better to pull the start there.
    Measured on held-out open-loop pairs (docs/cmr.md): the start's position error falls
    from 0.311 to 0.134 m mean, where the best cell with a fixed gain reached 0.160 m."""
    yaw_grid = _grid(cfg.fine_yaw_deg, cfg.fine_yaw_step_deg)
    step = int(round(cfg.fine_step_m / fine.cell))  # whole cells (the config's check): integer index shifts
    cells = _offsets(cfg.fine_shift_m / fine.cell, step).astype(np.int64)  # (K, 2)
    offsets = cells * fine.cell  # float64, metres
    scores = _scores_on_cells(fine, pts, found.T_start, yaw_grid, cells)  # (Y, K)
    log_post = ((scores - scores.max()) / cfg.fine_temperature
                - 0.5 * (offsets ** 2).sum(1)[None] / prior_sigma_m ** 2)
    w = np.exp(log_post - log_post.max())
    w /= w.sum()
    d_yaw = float(w.sum(1) @ yaw_grid)
    d_xy = w.sum(0) @ offsets
    if abs(d_yaw) < 1e-3 and float(np.hypot(*d_xy)) < 1e-3:
        return found
    T = _moved(found.T_start, d_yaw, d_xy)
    shift = (found.shift_m[0] + float(d_xy[0]), found.shift_m[1] + float(d_xy[1]))
    return YawSearchResult(T, found.yaw_deg + d_yaw, shift, float((w * scores).sum()), found.prior_score, True)
