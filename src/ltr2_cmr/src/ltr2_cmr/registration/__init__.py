"""Radar-to-LiDAR registration: the shared interface and the classical baselines.

>>> cfg = load_registration_config()
>>> reg = build_registration("adpgicp", cfg)
>>> target = reg.prepare_target(lidar_frame)          # cache per teach node
>>> res = reg.register(target, radar_frame, T_l_r_prior)
>>> res.success, res.T_l_r, res.score
"""

from __future__ import annotations

from pathlib import Path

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


#: the repository's models/ folder, where the shipped checkpoints live
MODELS_DIR: Path = Path(__file__).resolve().parents[5] / "models"
#: the default CMR checkpoint (v4, trained on simulator data; docs/cmr.md). It is named here
#: only: every default (config, CLI, launch files, nodes, benchmarks) reads it from here.
DEFAULT_CHECKPOINT: Path = MODELS_DIR / "cmr_small_v4.pt"

#: learned methods -> the checkpoint shipped for them under models/ (override with ``checkpoint``)
#: (cmr-no-intensity: v4 without its intensity branches, trained the same way)
LEARNED_METHODS: dict[str, str] = {"cmr": DEFAULT_CHECKPOINT.name, "cmr-no-intensity": "cmr_small_v4_no_intensity.pt",
                                   "cmr-gicp": DEFAULT_CHECKPOINT.name}  # cmr-gicp: the CMR's pose refined by GICP

#: every method name build_registration accepts
ALL_METHODS: tuple[str, ...] = tuple(METHODS) + tuple(LEARNED_METHODS)


def check_method_name(name: str) -> str:
    """``name`` if it is a registration method (``ALL_METHODS``); a ValueError listing them otherwise.

    The validator of every config field that names a method (teach, repeat)."""
    if name not in ALL_METHODS:
        raise ValueError(f"unknown registration method {name!r} (known: {', '.join(ALL_METHODS)})")
    return name


def build_registration(name: str, cfg: RegistrationConfig | None = None, checkpoint: str | None = None,
                       device: str = "cpu") -> Registration:
    """The registration method called ``name`` (see ``ALL_METHODS``), configured by ``cfg``
    (default: ``load_registration_config()``). Learned methods load ``checkpoint`` (default:
    the shipped one). Unknown names raise ValueError listing the known ones."""
    key = str(name).strip().lower()
    cfg = cfg if cfg is not None else load_registration_config()
    if key in LEARNED_METHODS:
        from ltr2_cmr.registration.cmr import SHIPPED_CHECKPOINT, CMRRegistration

        path = checkpoint or SHIPPED_CHECKPOINT.with_name(LEARNED_METHODS[key])
        return CMRRegistration(cfg, checkpoint=path, device=device, name=key, refine=key == "cmr-gicp")
    if key not in METHODS:
        raise ValueError(f"unknown registration method '{name}'; known: {', '.join(sorted(ALL_METHODS))}")
    return METHODS[key](cfg)


__all__ = [
    "ALL_METHODS",
    "check_method_name",
    "DEFAULT_CHECKPOINT",
    "LEARNED_METHODS",
    "METHODS",
    "MODELS_DIR",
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
