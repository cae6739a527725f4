"""The registration interface every LiDAR-teach / radar-repeat method shares (DESIGN.md §4, §5).

A method estimates ``T_l_r``: the 4x4 float64 transform that maps radar points (frame ``r``, the
repeat radar frame) into the LiDAR frame ``l`` of a teach node, starting from a prior
``T_l_r_prior`` (the repeat prior of eq. 9/12).

Contract of :meth:`Registration.register`:

- it accepts a :class:`~ltr2_core.frames.LidarFrame` or the object :meth:`Registration.prepare_target`
  returned for one (teach nodes are registered against many times, so callers cache the LiDAR
  side: downsampled cloud, KD-tree, covariances, voxel map);
- it never raises on bad data and never returns a non-finite pose: an empty or all-NaN cloud,
  fewer than ``min_radar_points`` radar points, a non-finite or non-rigid prior, a library
  failure... give ``success=False``, ``T_l_r`` = the prior (identity when the prior itself is not
  a finite 4x4) and a ``message`` naming the cause;
- success also needs ``fitness >= min_fitness``, a correction from the prior within
  ``max_correction_m``, and a turn within ``max_correction_deg`` (from the start of the
  correlative yaw search, ``yaw_search``, when that moved the prior: the search recovers
  headings beyond the limit, while its position move, at most its fine stage's grid, is not);
- it times itself with ``perf_counter``: ``time_ms`` is the whole call (validation, source
  preprocessing, the target preparation when a LidarFrame was passed, the alignment and the
  scoring); ``prepare_ms`` the part of it spent preparing the target (0 with a prepared target,
  whose own preparation time is :attr:`PreparedTarget.prepare_ms`). The per-frame cost at repeat
  time is ``time_ms - prepare_ms``.

Quality numbers, the same definition for every method so the tables compare like with like:
``fitness`` = fraction of the (finite) radar points whose nearest target point lies within
``max_correspondence_m`` after alignment; ``rmse`` = RMS of those inlier distances; ``score`` is
method-defined, in [0, 1], higher is better (each class documents it in ``score_doc``).
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ltr2_cmr.plane_config import CmrPlaneConfig  # registration.cmr_plane (also train.plane_steps)
from ltr2_cmr.registration.yaw_search import YawSearchConfig, build_field, yaw_search
from ltr2_core.config import default_config_dir, load_section
from ltr2_core.frames import LidarFrame, RadarFrame

# --------------------------------------------------------------------------- configuration


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class IcpConfig(_Model):
    """open3d point-to-point ICP."""


class GicpConfig(_Model):
    """open3d generalized ICP; covariances from the ``covariance_neighbours`` nearest points."""

    covariance_neighbours: int = Field(20, ge=5)  #: LiDAR target
    source_covariance_neighbours: int = Field(10, ge=5)  #: radar source (sparse: a small neighbourhood)
    epsilon: float = Field(1e-3, gt=0.0)  #: GICP plane model: covariance diag(epsilon, 1, 1) about the normal


class NdtConfig(_Model):
    """open3d ``registration_ndt`` (NormalDistributionsTransformOption)."""

    resolution_m: float = Field(1.0, gt=0.0)  #: voxel_size of the target's Gaussians
    min_points_per_voxel: int = Field(6, ge=3)
    #: one open3d NDT run per entry, each from the previous estimate: the max squared Mahalanobis
    #: distance of a residual (open3d's outlier_threshold; its default 9 alone has no capture range)
    outlier_thresholds: list[PositiveFloat] = Field(default_factory=lambda: [1.0e5, 9.0], min_length=1)
    covariance_regularization: float = Field(1e-3, gt=0.0)  #: min eigenvalue ratio of a voxel covariance
    neighbour_search: int = Field(1, ge=0, le=1)  #: 0 centre voxel only, 1 also the 6 face neighbours
    target: str = Field("downsampled", pattern="^(downsampled|raw)$")  #: which LiDAR cloud builds the voxels


class SmallGicpConfig(_Model):
    """small_gicp GICP (``align(..., registration_type="GICP")``)."""

    covariance_neighbours: int = Field(20, ge=5)  #: LiDAR target
    source_covariance_neighbours: int = Field(10, ge=5)  #: radar source


class VgicpConfig(_Model):
    """small_gicp VGICP against a GaussianVoxelMap of the target."""

    voxel_resolution_m: float = Field(1.0, gt=0.0)
    covariance_neighbours: int = Field(20, ge=5)  #: LiDAR points inserted into the voxel map
    source_covariance_neighbours: int = Field(10, ge=5)  #: radar source


class AdpgicpConfig(_Model):
    """GICP with the radar's measurement uncertainty as source covariances (ADPGICP-like).

    A detection is uniform within its resolution cell: sigma = resolution / sqrt(12) (0.86 m,
    0.5 deg, 1.0 deg from ``config/sensors/oculii_eagle.yaml``)."""

    range_sigma_m: float = Field(0.248, gt=0.0)
    azimuth_sigma_deg: float = Field(0.144, gt=0.0)
    elevation_sigma_deg: float = Field(0.289, gt=0.0)
    covariance_neighbours: int = Field(20, ge=5)  #: LiDAR neighbourhood of the target covariances
    #: take per-point sigmas from the driver's rangeAccu (m) / aziAccu / eleAccu (deg) extras when
    #: present and valid; the configured sigmas fill in elsewhere
    use_driver_accuracy: bool = False
    min_sigma_m: float = Field(0.02, gt=0.0)  #: floor of the lateral sigmas r*sigma at very short range


class CmrRefineConfig(_Model):
    """GICP from the CMR's pose (method ``cmr-gicp``; beyond the paper). The network is robust
    but ~0.3 m off per frame; GICP is precise once it starts that close. A refinement that moves
    the pose farther than the limits is not trusted and the network's pose stands."""

    max_correspondence_m: float = Field(1.0, gt=0.0)
    max_iterations: int = Field(30, ge=1)
    #: GICP moving the pose farther is not trusted: the network's pose stands
    max_correction_m: float = Field(0.5, gt=0.0)
    max_correction_deg: float = Field(3.0, gt=0.0)


class RegistrationConfig(_Model):
    """``registration:`` section of ``config/ltr2.yaml`` (shared keys + one sub-model per method)."""

    max_correspondence_m: float = Field(1.5, gt=0.0)
    max_iterations: int = Field(50, ge=1)
    voxel_m: float = Field(0.3, ge=0.0)  #: LiDAR target downsampling (0: none); the radar never is
    min_radar_points: int = Field(8, ge=3)
    min_target_points: int = Field(20, ge=3)  #: LiDAR points left after downsampling
    #: CMR: LiDAR pixels of a target inside the radar's widened field of view. A route node's
    #: scan has 3400-6000 there (seven routes, measured); on a ramp's crest or beside parked
    #: cars a sweep can leave that sector empty but for a few dozen (docs/teach.md)
    min_target_pixels_in_view: int = Field(500, ge=1)
    min_fitness: float = Field(0.3, ge=0.0, le=1.0)  #: success needs this fraction of radar points matched
    max_correction_m: float = Field(2.0, gt=0.0)  #: larger jumps from the prior count as failures
    max_correction_deg: float = Field(20.0, gt=0.0)
    #: width of the residual kernel in the score: mean exp(-d^2 / 2 sigma^2) over the radar
    #: points, d <= max_correspondence_m
    score_sigma_m: float = Field(0.3, gt=0.0)
    rigid_tolerance: float = Field(1e-4, gt=0.0)  #: max |R^T R - I| and |det R - 1| of a rigid prior
    num_threads: int = Field(1, ge=1)  #: small_gicp threads (open3d follows OMP_NUM_THREADS)
    icp: IcpConfig = IcpConfig()
    gicp: GicpConfig = GicpConfig()
    ndt: NdtConfig = NdtConfig()
    gicp_sg: SmallGicpConfig = SmallGicpConfig()
    vgicp: VgicpConfig = VgicpConfig()
    adpgicp: AdpgicpConfig = AdpgicpConfig()
    cmr_refine: CmrRefineConfig = CmrRefineConfig()
    cmr_plane: CmrPlaneConfig = CmrPlaneConfig()
    #: correlative heading search in front of every method (``yaw_search.py``); off: the prior as given
    yaw_search: YawSearchConfig = YawSearchConfig()


def load_registration_config(
    path: Path | str | None = None, overrides: dict[str, Any] | None = None
) -> RegistrationConfig:
    """Read the ``registration:`` section of ``ltr2.yaml``; apply dotted overrides.

    ``path`` is the YAML file or the directory holding ``ltr2.yaml`` (default: the repository's
    config dir or ``$LTR2_CONFIG_DIR``). Overrides are keyed relative to the section or with the
    ``registration.`` prefix: ``{"adpgicp.range_sigma_m": 0.3, "registration.voxel_m": 0.2}``.
    Unknown keys raise (``KeyError`` for overrides, pydantic's ``ValidationError`` for the file).
    """
    return load_section("registration", RegistrationConfig, path, overrides)


# --------------------------------------------------------------------------- results


@dataclass
class RegistrationResult:
    """Outcome of one registration; ``T_l_r`` is always a finite 4x4 float64."""

    T_l_r: np.ndarray  #: estimate (the prior, or identity, when it failed before aligning)
    score: float = 0.0  #: [0, 1], higher is better; meaning per method (``Registration.score_doc``)
    success: bool = False
    time_ms: float = 0.0  #: whole register() call
    fitness: float = 0.0  #: fraction of radar points with a target point within max_correspondence_m
    rmse: float = float("nan")  #: RMS distance of those inliers, m (NaN when none)
    iterations: int | None = None  #: None where the library does not report it (open3d)
    message: str = ""
    prepare_ms: float = 0.0  #: part of time_ms spent preparing the target (0 with a cached one)
    method: str = ""
    num_radar_points: int = 0  #: finite radar points used
    num_target_points: int = 0
    correction_m: float = float("nan")  #: |t| of inv(prior) @ T_l_r
    correction_deg: float = float("nan")  #: rotation angle of inv(prior) @ T_l_r
    search_yaw_deg: float = 0.0  #: heading change of the yaw search's start from the prior
    search_shift_m: float = 0.0  #: its planar offset
    converged: bool | None = None  #: where the library reports it (small_gicp)
    #: the pose the method itself started from (the prior, or the yaw search's start); None
    #: when it never ran. Fine-tuning replays the network from it (ltr2_cmr.finetune)
    T_start: np.ndarray | None = None


@dataclass
class PreparedTarget:
    """The cached LiDAR side of one teach node for one method (from ``prepare_target``)."""

    method: str
    points: np.ndarray  #: (M, 3) target points the method aligns to (downsampled)
    tree: cKDTree | None  #: over ``points``; fitness / rmse / score of every method
    payload: dict[str, Any] = field(default_factory=dict)  #: library objects (clouds, trees, voxel maps)
    prepare_ms: float = 0.0
    stamp: float = float("nan")
    error: str = ""  #: non-empty: the LiDAR frame was unusable; register() reports it

    @property
    def ok(self) -> bool:
        return not self.error

    def __len__(self) -> int:
        return int(self.points.shape[0])


# --------------------------------------------------------------------------- helpers


def finite_rows(points: Any) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 rows of ``points`` that are all finite, and their row indices.

    Anything unusable (None, wrong shape, non-numeric) gives an empty (0, 3) array.
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        return np.zeros((0, 3)), np.zeros(0, dtype=np.intp)
    if arr.ndim != 2 or arr.shape[1] < 3 or arr.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.intp)
    arr = arr[:, :3]
    idx = np.flatnonzero(np.all(np.isfinite(arr), axis=1))
    return np.ascontiguousarray(arr[idx]), idx


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point (the centroid) per ``voxel_m`` voxel, by open3d's voxel grid; (N, 3) float64.
    ``voxel_m <= 0`` or no points: the points as they are."""
    if voxel_m <= 0.0 or len(points) == 0:
        return points
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pcd.voxel_down_sample(voxel_m).points, dtype=np.float64)


def finite_points(points: Any) -> np.ndarray:
    """(N, 3) float64 rows of ``points`` that are all finite; (0, 3) for anything unusable."""
    return finite_rows(points)[0]


def check_rigid(T: Any, tol: float = 1e-4) -> str:
    """'' if ``T`` is a finite rigid 4x4 transform, otherwise why not."""
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return "prior is not numeric"
    if M.shape != (4, 4):
        return f"prior has shape {M.shape}, expected (4, 4)"
    if not np.all(np.isfinite(M)):
        return "prior is not finite (NaN/inf)"
    R = M[:3, :3]
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=tol):
        return f"prior is not rigid: last row {M[3].tolist()}"
    ortho = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if ortho > tol or abs(det - 1.0) > tol:
        return f"prior is not rigid: |R^T R - I| = {ortho:.3g}, det R = {det:.6g}"
    return ""


def safe_pose(T: Any) -> np.ndarray:
    """``T`` as a 4x4 float64 copy when it is finite 4x4, else identity (the fallback pose)."""
    try:
        M = np.array(T, dtype=np.float64)
    except (TypeError, ValueError):
        return np.eye(4)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        return np.eye(4)
    return M


def pose_delta(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (deg) of ``inv(T_a) @ T_b``."""
    Ra = T_a[:3, :3]
    dR = Ra.T @ T_b[:3, :3]
    dt = Ra.T @ (T_b[:3, 3] - T_a[:3, 3])
    ang = float(np.degrees(Rotation.from_matrix(dR).magnitude()))
    return float(np.linalg.norm(dt)), ang


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------- base class


class Registration(abc.ABC):
    """One registration method. Subclasses implement ``_prepare`` and ``_align``."""

    name: str = ""
    #: what ``RegistrationResult.score`` means for this method
    score_doc: str = (
        "kernel-weighted inlier fraction: mean over the radar points of exp(-d^2 / (2 score_sigma_m^2)) "
        "for a nearest-target distance d <= max_correspondence_m (0 beyond); 1 = every radar point on "
        "a LiDAR point, comparable across the classical methods"
    )

    def __init__(self, cfg: RegistrationConfig | None = None):
        self.cfg = cfg if cfg is not None else RegistrationConfig()

    # -- target side -------------------------------------------------------------------

    def prepare_target(self, lidar: LidarFrame) -> PreparedTarget:
        """Cache the LiDAR side (downsampled cloud, KD-tree, covariances, voxel map). Never raises:
        an unusable frame gives a target with ``error`` set, which ``register`` reports."""
        t0 = time.perf_counter()
        try:
            stamp = float(getattr(lidar, "stamp", float("nan")))
        except (TypeError, ValueError):
            stamp = float("nan")
        pts = finite_points(getattr(lidar, "points", None))
        if pts.shape[0] == 0:
            return PreparedTarget(self.name, np.zeros((0, 3)), None, prepare_ms=_ms(t0), stamp=stamp,
                                  error="empty LiDAR frame (no finite points)")
        try:
            down = self._downsample(pts)
            if down.shape[0] < self.cfg.min_target_points:
                return PreparedTarget(self.name, down, None, prepare_ms=_ms(t0), stamp=stamp,
                                      error=f"too few LiDAR points: {down.shape[0]} after downsampling "
                                            f"(< min_target_points {self.cfg.min_target_points})")
            payload = self._prepare(down, pts)
            if self.cfg.yaw_search.enabled:
                payload["yaw_field"] = build_field(down, self.cfg.yaw_search)
            target = PreparedTarget(self.name, down, cKDTree(down), payload, stamp=stamp)
        except Exception as exc:  # a library failure must not escape: report it
            return PreparedTarget(self.name, np.zeros((0, 3)), None, prepare_ms=_ms(t0), stamp=stamp,
                                  error=f"target preparation failed: {type(exc).__name__}: {exc}")
        target.prepare_ms = _ms(t0)
        return target

    def _downsample(self, pts: np.ndarray) -> np.ndarray:
        """Voxel-grid downsampling of the LiDAR target, none when voxel_m is 0."""
        return voxel_downsample(pts, self.cfg.voxel_m)

    @abc.abstractmethod
    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        """Library objects of the target from the downsampled (and the raw finite) LiDAR points."""

    @abc.abstractmethod
    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray) -> tuple[np.ndarray, int | None, bool | None]:
        """Run the library on the finite radar points (rows ``radar_idx`` of the frame) from ``T_init``:
        (T_l_r estimate, iterations or None, converged or None)."""

    # -- the call ----------------------------------------------------------------------

    def register(self, lidar_or_target: LidarFrame | PreparedTarget, radar: RadarFrame,
                 T_l_r_prior: np.ndarray, prior_sigma_m: float | None = None) -> RegistrationResult:
        """Estimate ``T_l_r`` from the prior. Never raises, never returns a NaN pose.

        ``prior_sigma_m``: the caller's own knowledge of the prior's position error, per
        horizontal axis (the repeat's tracking prediction is centimetres off, a relocalisation's
        metres); it weighs the yaw search's fine stage against the scan. None: the config's
        ``yaw_search.fine_prior_sigma_m``."""
        t0 = time.perf_counter()
        fallback = safe_pose(T_l_r_prior)
        res = RegistrationResult(T_l_r=fallback.copy(), method=self.name)
        try:
            self._register(lidar_or_target, radar, T_l_r_prior, res, prior_sigma_m)
        except Exception as exc:  # last line of defence: a library or numeric failure is a result
            res.success = False
            res.T_l_r = fallback.copy()
            res.message = f"{self.name}: failed: {type(exc).__name__}: {exc}"
        if res.T_l_r.shape != (4, 4) or not np.all(np.isfinite(res.T_l_r)):
            res.T_l_r = fallback.copy()
            res.success = False
        res.time_ms = _ms(t0)
        return res

    def _register(self, lidar_or_target, radar, T_l_r_prior, res: RegistrationResult,
                  prior_sigma_m: float | None = None) -> None:
        cfg = self.cfg
        why = check_rigid(T_l_r_prior, cfg.rigid_tolerance)
        if why:
            res.message = f"{self.name}: {why}"
            return
        prior = np.asarray(T_l_r_prior, dtype=np.float64).copy()

        # Source first: it is cheap, and a bad radar frame need not cost a target preparation.
        radar_pts, radar_idx = finite_rows(getattr(radar, "points", None))
        n_raw = _num_rows(getattr(radar, "points", None))
        res.num_radar_points = int(radar_pts.shape[0])
        if radar_pts.shape[0] == 0:
            res.message = (f"{self.name}: empty radar frame" if n_raw == 0
                           else f"{self.name}: radar frame has no finite points ({n_raw} all NaN/inf)")
            return
        if radar_pts.shape[0] < cfg.min_radar_points:
            res.message = (f"{self.name}: too few radar points: {radar_pts.shape[0]} "
                           f"(< min_radar_points {cfg.min_radar_points})")
            return

        if isinstance(lidar_or_target, PreparedTarget):
            target = lidar_or_target
            if target.method != self.name:
                res.message = (f"{self.name}: target was prepared by '{target.method}'; "
                               f"prepare it with this method")
                return
        elif isinstance(lidar_or_target, LidarFrame) or hasattr(lidar_or_target, "points"):
            target = self.prepare_target(lidar_or_target)
            res.prepare_ms = target.prepare_ms
        else:
            res.message = f"{self.name}: target is neither a LidarFrame nor a prepared target"
            return
        res.num_target_points = len(target)
        if not target.ok:
            res.message = f"{self.name}: {target.error}"
            return

        start, skipped = prior, ""
        if cfg.yaw_search.enabled:
            if "yaw_field" not in target.payload:  # prepared with the search off
                target.payload["yaw_field"] = build_field(target.points, cfg.yaw_search)
            found = yaw_search(target.payload["yaw_field"], radar_pts, prior, cfg.yaw_search, prior_sigma_m)
            skipped = found.why  # the method starts from the prior; the message says why
            if found.moved:
                start = found.T_start
                res.search_yaw_deg = found.yaw_deg
                res.search_shift_m = float(np.hypot(*found.shift_m))
        # The frame and the finite rows' indices go along so a method can read per-point extras.
        res.T_start = np.array(start, dtype=np.float64)
        T_est, iters, converged = self._align(target, radar_pts, radar, radar_idx, start)
        res.iterations = iters
        res.converged = converged
        T_est = np.asarray(T_est, dtype=np.float64)
        if T_est.shape != (4, 4) or not np.all(np.isfinite(T_est)):
            res.message = f"{self.name}: the library returned a non-finite pose"
            return
        if check_rigid(T_est, 1e-3):
            res.message = f"{self.name}: the library returned a non-rigid pose"
            return
        res.T_l_r = T_est
        res.fitness, res.rmse, res.score = self.evaluate(target, radar_pts, T_est)
        res.correction_m, res.correction_deg = pose_delta(prior, T_est)
        # The turn limit bounds the method's own turn, from the yaw search's start when it moved
        # the prior (the search is there to recover headings beyond the limit; its own range
        # bounds it). The position limit bounds the whole move from the prior: the search's
        # fine stage moves the start by at most its grid, and an estimate that ends far from the
        # prior is as suspect whichever of the two took it there.
        moved_m = res.correction_m
        moved_deg = res.correction_deg if start is prior else pose_delta(start, T_est)[1]
        since = "" if start is prior else " from the yaw search's start"

        problems = []
        if res.fitness < cfg.min_fitness:
            problems.append(f"fitness {res.fitness:.2f} < min_fitness {cfg.min_fitness:.2f}")
        if moved_m > cfg.max_correction_m:
            problems.append(f"correction {moved_m:.2f} m > max_correction_m {cfg.max_correction_m}")
        if moved_deg > cfg.max_correction_deg:
            problems.append(f"correction{since} {moved_deg:.1f} deg > max_correction_deg "
                            f"{cfg.max_correction_deg}")
        res.success = not problems
        notes = "" if converged in (None, True) else f" (not converged in {iters} iterations)"
        if start is not prior:
            notes += f" (yaw search start {res.search_yaw_deg:+.1f} deg, {res.search_shift_m:.2f} m)"
        elif skipped:
            notes += f" (yaw search skipped: {skipped})"
        if problems:
            res.message = f"{self.name}: rejected: " + "; ".join(problems) + notes
        else:
            res.message = f"{self.name}: ok, fitness {res.fitness:.2f}, rmse {res.rmse:.3f} m" + notes

    def evaluate(self, target: PreparedTarget, radar_pts: np.ndarray, T_l_r: np.ndarray) -> tuple[float, float, float]:
        """(fitness, rmse, score) of radar points under ``T_l_r`` against the target points.

        The same as open3d's ``evaluate_registration`` (fitness, inlier_rmse), written on the cached
        scipy tree so every method is measured identically and no KD-tree is rebuilt per call.
        """
        d, _ = target.tree.query(transform_points(T_l_r, radar_pts), k=1,
                                 distance_upper_bound=self.cfg.max_correspondence_m)
        inl = np.isfinite(d)
        n = max(len(d), 1)
        fitness = float(np.count_nonzero(inl)) / n
        rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("nan")
        s = self.cfg.score_sigma_m
        score = float(np.sum(np.exp(-0.5 * (d[inl] / s) ** 2))) / n
        return fitness, rmse, min(max(score, 0.0), 1.0)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _num_rows(points: Any) -> int:
    try:
        arr = np.asarray(points)
    except (TypeError, ValueError):
        return 0
    return int(arr.shape[0]) if arr.ndim >= 1 else 0


__all__ = [
    "AdpgicpConfig",
    "GicpConfig",
    "IcpConfig",
    "NdtConfig",
    "PreparedTarget",
    "Registration",
    "RegistrationConfig",
    "RegistrationResult",
    "SmallGicpConfig",
    "VgicpConfig",
    "default_config_dir",
    "load_registration_config",
]
