"""The CMR network behind the common registration interface (methods ``cmr``, ``cmr-no-intensity``,
``cmr-gicp``: the network's pose refined by GICP, beyond the paper).

``prepare_target`` crops the LiDAR frame with the *nominal* radar pose (the extrinsic
``T_l_r`` of the robot, widened to θ_mask), projects it and runs the LiDAR side of the
network once (``CMRNet.encode_lidar``): a teach node's features are computed once and
reused for every radar frame and every prior. ``register`` maps the radar by the prior,
projects it and runs ``forward_radar`` (with ``registration.cmr_plane``'s point-to-plane steps
on the network's pose when they are on); the estimate is ``T = ΔT @ T_prior``. The same
geometric score as the classical methods (kernel-weighted inlier fraction against the
LiDAR points) makes the methods comparable.

A radar without power readings (a layout configured without a power field: its frames carry
NaN power throughout, ``ltr2_cmr.preprocess.radar_has_power``) is registered with the radar
intensity input zeroed, every point kept; ``cmr-no-intensity`` (``uses_intensity`` False) is
the network trained without that input, the others see it out of their training range.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ltr2_cmr.registration import DEFAULT_CHECKPOINT
from ltr2_cmr.registration.base import PreparedTarget, Registration, RegistrationConfig, pose_delta
from ltr2_core.frames import LidarFrame, RadarFrame

#: The default checkpoint shipped in the repository (``ltr2_cmr.registration.DEFAULT_CHECKPOINT``).
SHIPPED_CHECKPOINT: Path = DEFAULT_CHECKPOINT


def nominal_T_l_r() -> np.ndarray:
    """The robot's extrinsic radar pose in the LiDAR frame, from config/sensors/scout2.yaml."""
    from ltr2_core.sensors import load_sensor_config

    ext = load_sensor_config().base.extrinsics
    return np.linalg.inv(ext.lidar.matrix()) @ ext.radar.matrix()


class CMRRegistration(Registration):
    """Cross-modal registration with the trained CMR network."""

    name = "cmr"
    #: the LiDAR branch is many small torch ops: on a thread beside the frames it holds the GIL
    #: often enough to slow the frame's own registration 2.5x (measured); a process does not
    prefetch_in_process = True

    def __init__(self, cfg: RegistrationConfig | None = None, checkpoint: str | Path | None = None,
                 T_l_r_nominal: np.ndarray | None = None, device: str = "cpu", name: str | None = None,
                 refine: bool = False):
        super().__init__(cfg)
        from ltr2_cmr.cmr.checkpoint import load_model
        from ltr2_cmr.cmr.data import DataConfig, load_data_preprocess_config
        from ltr2_cmr.preprocess import CylindricalProjector

        path = Path(checkpoint) if checkpoint else SHIPPED_CHECKPOINT
        if not path.exists():
            raise FileNotFoundError(f"CMR checkpoint not found: {path}")
        self.model, ck = load_model(path, device=device)
        self.checkpoint = path
        self.config_hash = ck.get("config_hash", "")
        if name:
            self.name = name
        # the preprocessing the network was trained with (``train.data``): its input format
        self.pre = load_data_preprocess_config(DataConfig(**ck["config"].get("train", {}).get("data", {})))
        self.projector = CylindricalProjector.from_config(self.pre)
        self.T_crop = nominal_T_l_r() if T_l_r_nominal is None else np.asarray(T_l_r_nominal, float)
        self.device = torch.device(device)
        #: point-to-plane steps on the network's pose (``registration.cmr_plane``), None when off
        self.plane = self.cfg.cmr_plane if self.cfg.cmr_plane.iterations > 0 else None
        #: method ``cmr-gicp``: open3d GICP from the network's pose (see CmrRefineConfig)
        self._refiner = None
        if refine:
            from ltr2_cmr.registration.classical import GicpRegistration

            rc = self.cfg.cmr_refine
            self._refiner = GicpRegistration(self.cfg.model_copy(update={
                "max_correspondence_m": rc.max_correspondence_m, "max_iterations": rc.max_iterations}))

    # -- target: LiDAR images and cached network features ------------------------------

    def prepare_target(self, lidar: LidarFrame) -> PreparedTarget:
        t0 = time.perf_counter()
        target = super().prepare_target(lidar)  # downsampled cloud + KD-tree for the score
        if not target.ok:
            return target
        batch = self.lidar_batch(lidar)
        in_view, need = int(batch["lidar_mask"].sum()), self.cfg.min_target_pixels_in_view
        if in_view == 0:
            target.error = "no LiDAR points inside the radar's widened field of view"
            return target
        if in_view < need:  # a few dozen pixels where a scan has thousands: nothing to register to
            target.error = (f"only {in_view} LiDAR pixels inside the radar's widened field of view "
                            f"(< min_target_pixels_in_view {need})")
            return target
        with torch.inference_mode():  # ~10 % faster than no_grad on the 2-core CPU (measured)
            features = self.model.encode_lidar(batch)
        target.payload["features"] = features  # the LiDAR images themselves are not needed again
        if self._refiner is not None:  # GICP's target: the downsampled cloud with its normals
            target.payload["refine"] = self._refiner._prepare(target.points, target.points)
        target.prepare_ms = (time.perf_counter() - t0) * 1e3
        return target

    @property
    def uses_intensity(self) -> bool:
        """Whether the network takes the radar's intensity (power) as an input."""
        return bool(getattr(self.model.cfg, "use_intensity", True))

    def lidar_batch(self, lidar: LidarFrame) -> dict[str, torch.Tensor]:
        """The network's LiDAR input of one frame (batch of 1, on the method's device): the frame
        cropped to the radar's widened field of view and projected."""
        from ltr2_cmr.cmr.data import _lidar_record

        pix, xyz, inten = _lidar_record(lidar, self.T_crop, self.pre, self.projector)
        H, W = self.projector.shape
        geom = np.zeros((H * W, 3), np.float32)
        img = np.zeros(H * W, np.float32)
        mask = np.zeros(H * W, bool)
        geom[pix], img[pix], mask[pix] = xyz, inten, True
        batch = {
            "lidar_geometry": torch.from_numpy(geom.reshape(H, W, 3).transpose(2, 0, 1)[None].copy()),
            "lidar_intensity": torch.from_numpy(img.reshape(1, 1, H, W)),
            "lidar_mask": torch.from_numpy(mask.reshape(1, 1, H, W)),
        }
        return {k: v.to(self.device) for k, v in batch.items()}

    def radar_batch(self, radar_frame: RadarFrame, T_init: np.ndarray) -> tuple[dict[str, torch.Tensor], np.ndarray]:
        """The network's radar input of one frame mapped by ``T_init`` (batch of 1, on the method's
        device), and the range-gated radar points (radar frame) it holds. Raises ValueError when
        no point is inside the range gate. A frame without power readings keeps its points, with
        the intensity input zeroed (module doc)."""
        from ltr2_cmr.cmr.data import radar_record
        from ltr2_cmr.preprocess import radar_has_power

        has_power = radar_has_power(radar_frame)
        if not has_power:  # the range gate alone decides; the intensity is zeroed below
            radar_frame = replace(radar_frame, power_db=np.zeros(len(radar_frame)), power_kind="snr_db")
        pts, vals, dop = radar_record(radar_frame, self.pre)
        if not has_power:
            vals = np.zeros_like(vals)
        if len(pts) == 0:
            raise ValueError(f"no radar points inside the range gate ({self.pre.min_range_m:g}-"
                             f"{self.pre.max_range_m:g} m; {len(radar_frame)} points in the frame)")
        pts_l = pts @ T_init[:3, :3].T + T_init[:3, 3]
        proj, idx = self.projector.project_with_index(pts_l, vals)
        H, W = self.projector.shape
        dimg = np.zeros((H, W), np.float32)
        dimg[proj.mask] = dop[idx[proj.mask]]
        f32 = np.float32
        radar_batch = {
            "radar_geometry": torch.from_numpy(np.ascontiguousarray(proj.geometry.transpose(2, 0, 1)[None], f32)),
            "radar_intensity": torch.from_numpy(proj.intensity[None, None].astype(f32)),
            "radar_mask": torch.from_numpy(proj.mask[None, None]),
            "radar_doppler": torch.from_numpy(dimg[None, None]),
            "radar_points": torch.from_numpy(pts_l[None].astype(f32)),
            "radar_point_values": torch.from_numpy(vals[None].astype(f32)),
            "radar_point_doppler": torch.from_numpy(dop[None].astype(f32)),
            "radar_point_valid": torch.ones(1, len(pts), dtype=torch.bool),
            "T_prior": torch.from_numpy(T_init[None].astype(f32)),
        }
        return {k: v.to(self.device) for k, v in radar_batch.items()}, pts

    def _prepare(self, down: np.ndarray, raw: np.ndarray) -> dict[str, Any]:
        return {}  # the network side is added in prepare_target, which sees the whole frame

    # -- one radar frame ---------------------------------------------------------------

    def _align(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
               T_init: np.ndarray) -> tuple[np.ndarray, int | None, bool | None]:
        batch, _ = self.radar_batch(radar_frame, T_init)
        with torch.inference_mode():  # ~10 % faster than no_grad on the 2-core CPU (measured)
            out = self.model.forward_radar(target.payload["features"], batch, self.plane)
        delta = out.T[0].detach().cpu().double().numpy()
        T = delta @ T_init
        # Re-orthonormalise (float32 network output) so the pose is rigid to machine precision.
        u, _, vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
        if self._refiner is not None:
            T = self._refine(target, radar, radar_frame, radar_idx, T)
        return T, len(out.poses), True

    def _refine(self, target: PreparedTarget, radar: np.ndarray, radar_frame: RadarFrame, radar_idx: np.ndarray,
                T_net: np.ndarray) -> np.ndarray:
        """GICP from the network's pose; the network's pose when GICP moves it too far."""
        rc = self.cfg.cmr_refine
        ref = PreparedTarget(method="gicp", points=target.points, tree=None, payload=target.payload["refine"])
        T_ref, _, _ = self._refiner._align(ref, radar, radar_frame, radar_idx, T_net)
        T_ref = np.asarray(T_ref, dtype=np.float64)
        if not np.all(np.isfinite(T_ref)):
            return T_net
        dt, dang = pose_delta(T_net, T_ref)
        return T_ref if dt <= rc.max_correction_m and dang <= rc.max_correction_deg else T_net
