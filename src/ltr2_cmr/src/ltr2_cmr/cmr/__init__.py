"""Cross-modal LiDAR-radar registration network (paper Sec. IV-B); see ``model.py``."""

from .config import CMRModelConfig, default_cmr_config_path, load_cmr_config
from .geometry import (
    compose_pose,
    matrix_to_quat,
    pose_to_matrix,
    quat_angle,
    quat_conj,
    quat_identity,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
    transform_points,
    weighted_procrustes,
    window_partition,
    window_reverse,
)
from .loss import CMRLoss
from .model import CMRNet, CMROutput, LidarFeatures, build_model

__all__ = [
    "CMRModelConfig", "load_cmr_config", "default_cmr_config_path",
    "CMRNet", "CMROutput", "LidarFeatures", "build_model", "CMRLoss",
    "compose_pose", "matrix_to_quat", "pose_to_matrix", "quat_angle", "quat_conj", "quat_identity",
    "quat_mul", "quat_normalize", "quat_rotate", "quat_to_matrix", "transform_points",
    "weighted_procrustes", "window_partition", "window_reverse",
]
