"""Classical LiDAR-teach / radar-repeat registration baselines (the paper's open-loop tables).

Source = the radar frame (sparse, ~300 points, never downsampled), target = the teach node's LiDAR
frame (voxel-downsampled at ``voxel_m``, cached by ``prepare_target``). Every method wraps one
library call; the maths is the libraries':

========== ====================================================================================
icp        open3d ``registration_icp`` with ``TransformationEstimationPointToPoint``
gicp       open3d ``registration_generalized_icp``; both covariances from the GICP plane model
           (diag(epsilon, 1, 1) about the normal of the ``covariance_neighbours`` nearest points)
ndt        open3d ``registration_ndt`` (``NormalDistributionsTransformOption``)
gicp_sg    small_gicp ``align(target, source, target_tree, registration_type="GICP")``
vgicp      small_gicp ``align(GaussianVoxelMap, source)`` (VGICP)
adpgicp    open3d ``registration_generalized_icp`` with explicit covariances: the radar's
           range/azimuth/elevation uncertainty for the source, LiDAR neighbourhood covariances
           for the target (ADPGICP-like, Zhang et al. 2023, 4D radar SLAM)
========== ====================================================================================

``score`` (all methods here): the kernel-weighted inlier fraction of :class:`Registration`
(``score_doc``), so the classical methods rank the same way.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import open3d as o3d
import small_gicp
from scipy.spatial.transform import Rotation

from ltr2_cmr.registration.base import (
    AdpgicpConfig,
    PreparedTarget,
    Registration,
)
from ltr2_core.frames import RadarFrame

_reg = o3d.pipelines.registration


def _o3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def _icp_criteria(max_iterations: int) -> Any:
    return _reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=max_iterations)


# --------------------------------------------------------------------------- open3d


class IcpRegistration(Registration):
    """Point-to-point ICP (open3d). open3d builds its KD-tree of the target inside every call
    (not exposed in its API), so the cache holds the downsampled cloud only."""

    name = "icp"

    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        return {"pcd": _o3d_cloud(down)}

    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray):
        r = _reg.registration_icp(
            _o3d_cloud(radar), target.payload["pcd"], self.cfg.max_correspondence_m, T_init,
            _reg.TransformationEstimationPointToPoint(), _icp_criteria(self.cfg.max_iterations))
        return np.asarray(r.transformation), None, None


class GicpRegistration(Registration):
    """Generalized ICP (open3d ``registration_generalized_icp``).

    Normals (``covariance_neighbours`` nearest points) are estimated for both clouds here so the
    configured neighbourhood is used (open3d's own fallback is a fixed 20); open3d turns them into
    the GICP plane-model covariances R diag(epsilon, 1, 1) R^T in each call. The target's normals
    are cached; the per-call conversion to covariances is a cheap O(N) pass.
    """

    name = "gicp"

    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        pcd = _o3d_cloud(down)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(self.cfg.gicp.covariance_neighbours))
        return {"pcd": pcd}

    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray):
        src = _o3d_cloud(radar)
        src.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(self.cfg.gicp.source_covariance_neighbours))
        r = _reg.registration_generalized_icp(
            src, target.payload["pcd"], self.cfg.max_correspondence_m, T_init,
            _reg.TransformationEstimationForGeneralizedICP(self.cfg.gicp.epsilon),
            _icp_criteria(self.cfg.max_iterations))
        return np.asarray(r.transformation), None, None


class NdtRegistration(Registration):
    """3D NDT (open3d 0.20 ``registration_ndt(source, target, option, init)``), gated coarse to fine.

    open3d's NDT minimises squared Mahalanobis distances to the voxel Gaussians and drops a residual
    above ``outlier_threshold``. A voxel on a surface has a normal sigma of a few cm, so the
    default threshold 9 rejects every radar point more than ~0.1 m off a surface: from a 0.25 m /
    3 deg prior it barely moves. ``ndt.outlier_thresholds`` runs the library once per threshold,
    each from the previous estimate (default: a wide gate to capture, then the tight default to
    refine). The voxel Gaussians are built inside every call (open3d exposes no NDT map object to
    cache). ``ndt.target`` picks the downsampled (default) or the raw finite LiDAR cloud.
    ``max_correspondence_m`` does not enter NDT; it defines the fitness only.
    """

    name = "ndt"

    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        c = self.cfg.ndt
        options = [
            _reg.NormalDistributionsTransformOption(
                voxel_size=c.resolution_m, min_points_per_voxel=c.min_points_per_voxel,
                covariance_regularization=c.covariance_regularization, max_iteration=self.cfg.max_iterations,
                outlier_threshold=float(th), neighbor_search_type=c.neighbour_search)
            for th in c.outlier_thresholds
        ]
        return {"pcd": _o3d_cloud(raw if c.target == "raw" else down), "options": options}

    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray):
        src = _o3d_cloud(radar)
        T = T_init
        for option in target.payload["options"]:
            T = np.asarray(_reg.registration_ndt(src, target.payload["pcd"], option, T).transformation)
        return T, None, None


# --------------------------------------------------------------------------- small_gicp


def _sg_target(down: np.ndarray, neighbours: int, threads: int) -> tuple[Any, Any]:
    """small_gicp cloud + KD-tree + neighbourhood covariances of the (already downsampled) target.

    Not ``preprocess_points``: that would voxelize again with its own grid; every method aligns to
    the same open3d-downsampled cloud.
    """
    pc = small_gicp.PointCloud(down)
    tree = small_gicp.KdTree(pc, num_threads=threads)
    small_gicp.estimate_covariances(pc, tree, num_neighbors=neighbours, num_threads=threads)
    return pc, tree


def _sg_source(radar: np.ndarray, neighbours: int, threads: int) -> Any:
    pc = small_gicp.PointCloud(radar)
    small_gicp.estimate_covariances(pc, num_neighbors=min(neighbours, max(len(radar) - 1, 5)), num_threads=threads)
    return pc


class SmallGicpRegistration(Registration):
    """GICP by small_gicp (``align(..., registration_type="GICP")`` on cached target cloud + tree)."""

    name = "gicp_sg"

    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        pc, tree = _sg_target(down, self.cfg.gicp_sg.covariance_neighbours, self.cfg.num_threads)
        return {"pc": pc, "tree": tree}

    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray):
        cfg = self.cfg
        src = _sg_source(radar, cfg.gicp_sg.source_covariance_neighbours, cfg.num_threads)
        r = small_gicp.align(
            target.payload["pc"], src, target.payload["tree"], init_T_target_source=T_init,
            registration_type="GICP", max_correspondence_distance=cfg.max_correspondence_m,
            num_threads=cfg.num_threads, max_iterations=cfg.max_iterations)
        return np.asarray(r.T_target_source), int(r.iterations), bool(r.converged)


class VgicpRegistration(Registration):
    """Voxelized GICP by small_gicp: the target is a cached ``GaussianVoxelMap``
    (``vgicp.voxel_resolution_m``), the source keeps per-point neighbourhood covariances."""

    name = "vgicp"

    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        pc, _ = _sg_target(down, self.cfg.vgicp.covariance_neighbours, self.cfg.num_threads)
        vmap = small_gicp.GaussianVoxelMap(self.cfg.vgicp.voxel_resolution_m)
        vmap.insert(pc)
        return {"voxelmap": vmap}

    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray):
        cfg = self.cfg
        src = _sg_source(radar, cfg.vgicp.source_covariance_neighbours, cfg.num_threads)
        r = small_gicp.align(
            target.payload["voxelmap"], src, init_T_target_source=T_init,
            max_correspondence_distance=cfg.max_correspondence_m, num_threads=cfg.num_threads,
            max_iterations=cfg.max_iterations)
        return np.asarray(r.T_target_source), int(r.iterations), bool(r.converged)


# --------------------------------------------------------------------------- ADPGICP


def radar_covariances(points: np.ndarray, range_sigma_m: np.ndarray | float, azimuth_sigma_rad: np.ndarray | float,
                      elevation_sigma_rad: np.ndarray | float, min_sigma_m: float = 0.0) -> np.ndarray:
    """(N, 3, 3) covariances of radar detections in the radar frame from their measurement model.

    Each point p = r (cos e cos a, cos e sin a, sin e) has independent range / azimuth / elevation
    errors, i.e. sigmas (sigma_r, r sigma_a, r sigma_e) along its line-of-sight basis (r_hat, a_hat,
    e_hat) = columns of Rz(a) Ry(-e):  Sigma = R diag(sigma_r^2, (r sigma_a)^2, (r sigma_e)^2) R^T.
    The lateral sigmas are floored at ``min_sigma_m`` so a close detection stays non-degenerate.
    """
    p = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    R = Rotation.from_euler("ZY", np.column_stack([az, -el])).as_matrix()  # intrinsic: Rz(az) @ Ry(-el)
    s_r = np.broadcast_to(np.asarray(range_sigma_m, dtype=np.float64), r.shape)
    s_a = np.maximum(r * np.asarray(azimuth_sigma_rad, dtype=np.float64), min_sigma_m)
    s_e = np.maximum(r * np.asarray(elevation_sigma_rad, dtype=np.float64), min_sigma_m)
    D = np.column_stack([s_r**2, s_a**2, s_e**2])
    return np.einsum("nij,nj,nkj->nik", R, D, R)


def _extra_sigmas(radar_frame: RadarFrame, idx: np.ndarray, key: str, fallback: float, scale: float) -> np.ndarray:
    """Per-point driver accuracy (``extras[key]`` x ``scale``) where positive and finite, else ``fallback``."""
    out = np.full(idx.shape[0], fallback, dtype=np.float64)
    vals = (getattr(radar_frame, "extras", None) or {}).get(key)
    if vals is None:
        return out
    vals = np.asarray(vals, dtype=np.float64).reshape(-1)
    if vals.shape[0] <= (int(idx.max()) if idx.size else -1):
        return out
    v = vals[idx] * scale
    ok = np.isfinite(v) & (v > 0)
    out[ok] = v[ok]
    return out


class AdpgicpRegistration(Registration):
    """ADPGICP-like GICP: source covariances from the radar's measurement uncertainty.

    Source (radar) covariances: :func:`radar_covariances` with ``adpgicp.range_sigma_m``,
    ``azimuth_sigma_deg``, ``elevation_sigma_deg`` (or the driver's rangeAccu / aziAccu / eleAccu
    per point with ``use_driver_accuracy``), built in the radar frame. open3d's GICP transforms the
    source cloud with the prior before the first iteration and with each update afterwards, and
    ``PointCloud.transform`` rotates covariances too (R Sigma R^T), so the radar covariances enter
    the first iteration in the LiDAR frame through the prior and follow the estimate after that.

    Target (LiDAR) covariances: the sample covariance of each downsampled point's
    ``covariance_neighbours`` nearest neighbours (open3d ``estimate_covariances``), in m^2 like the
    radar's, not the unit-scaled plane model of plain GICP: the combined Ct + R Cs R^T then
    weights each residual by the radar's physical uncertainty (and stays invertible because the
    radar covariance is positive definite).

    Why open3d and not small_gicp: small_gicp 1.0.1's Python ``PointCloud`` exposes covariances
    read-only (``cov(i)`` / ``covs()`` return copies; only ``estimate_covariances`` writes them),
    so external covariances cannot be given to it; open3d's ``registration_generalized_icp`` uses a
    cloud's own ``covariances`` when it has them.
    """

    name = "adpgicp"

    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        pcd = _o3d_cloud(down)
        pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(self.cfg.adpgicp.covariance_neighbours))
        return {"pcd": pcd}

    def source_covariances(self, radar: np.ndarray, radar_frame: RadarFrame | None = None,
                           radar_idx: np.ndarray | None = None) -> np.ndarray:
        """(N, 3, 3) radar-frame covariances of the finite radar points ``radar``."""
        c: AdpgicpConfig = self.cfg.adpgicp
        s_r = np.full(len(radar), c.range_sigma_m)
        s_a = np.full(len(radar), np.radians(c.azimuth_sigma_deg))
        s_e = np.full(len(radar), np.radians(c.elevation_sigma_deg))
        if c.use_driver_accuracy and radar_frame is not None and radar_idx is not None:
            s_r = _extra_sigmas(radar_frame, radar_idx, "rangeAccu", c.range_sigma_m, 1.0)
            s_a = _extra_sigmas(radar_frame, radar_idx, "aziAccu", np.radians(c.azimuth_sigma_deg), np.pi / 180)
            s_e = _extra_sigmas(radar_frame, radar_idx, "eleAccu", np.radians(c.elevation_sigma_deg), np.pi / 180)
        return radar_covariances(radar, s_r, s_a, s_e, c.min_sigma_m)

    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray):
        src = _o3d_cloud(radar)
        src.covariances = o3d.utility.Matrix3dVector(self.source_covariances(radar, radar_frame, radar_idx))
        r = _reg.registration_generalized_icp(
            src, target.payload["pcd"], self.cfg.max_correspondence_m, T_init,
            _reg.TransformationEstimationForGeneralizedICP(), _icp_criteria(self.cfg.max_iterations))
        return np.asarray(r.transformation), None, None


__all__ = [
    "AdpgicpRegistration",
    "GicpRegistration",
    "IcpRegistration",
    "NdtRegistration",
    "SmallGicpRegistration",
    "VgicpRegistration",
    "radar_covariances",
]
