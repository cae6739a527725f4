"""Radar-to-LiDAR registration: the shared interface and the classical baselines.

>>> cfg = load_registration_config()
>>> reg = build_registration("adpgicp", cfg)
>>> target = reg.prepare_target(lidar_frame)          # cache per teach node
>>> res = reg.register(target, radar_frame, T_l_r_prior)
>>> res.success, res.T_l_r, res.score
"""

from __future__ import annotations

from ltr2_cmr.registration.base import (
    PreparedTarget,
    Registration,
    RegistrationConfig,
    RegistrationResult,
    default_config_dir,
    load_registration_config,
)
from ltr2_cmr.registration.classical import (
    AdpgicpRegistration,
    GicpRegistration,
    IcpRegistration,
    NdtRegistration,
    SmallGicpRegistration,
    VgicpRegistration,
    radar_covariances,
)

#: method name -> class; every class takes a RegistrationConfig
METHODS: dict[str, type[Registration]] = {
    cls.name: cls
    for cls in (
        IcpRegistration,
        GicpRegistration,
        NdtRegistration,
        SmallGicpRegistration,
        VgicpRegistration,
        AdpgicpRegistration,
    )
}


def build_registration(name: str, cfg: RegistrationConfig | None = None) -> Registration:
    """The registration method called ``name`` (see ``METHODS``), configured by ``cfg``
    (default: ``load_registration_config()``). Unknown names raise ValueError listing the known ones."""
    key = str(name).strip().lower()
    if key not in METHODS:
        raise ValueError(f"unknown registration method '{name}'; known: {', '.join(sorted(METHODS))}")
    return METHODS[key](cfg if cfg is not None else load_registration_config())


__all__ = [
    "METHODS",
    "AdpgicpRegistration",
    "GicpRegistration",
    "IcpRegistration",
    "NdtRegistration",
    "PreparedTarget",
    "Registration",
    "RegistrationConfig",
    "RegistrationResult",
    "SmallGicpRegistration",
    "VgicpRegistration",
    "build_registration",
    "default_config_dir",
    "load_registration_config",
    "radar_covariances",
]
