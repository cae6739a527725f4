"""The point-to-plane steps' settings (``registration.cmr_plane``, ``train.plane_steps``).

Its own module, free of torch, open3d and small_gicp, so that both the registration config
and the training config can hold it without training importing the classical registration
libraries (``ltr2_cmr.registration`` loads them on import).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator


class CmrPlaneConfig(BaseModel):
    """Point-to-plane Gauss-Newton steps on the CMR network's pose, in x, y and yaw, weighted
    by the network's own point weights (``ltr2_cmr.cmr.plane``; beyond the paper). The
    network's levels correct a forward error only in part where the surfaces run along the
    road; a least-squares step weighs each direction by the surfaces that constrain it.
    ``iterations: 0`` gives the network's pose unchanged. Weight-free: any checkpoint takes it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    iterations: int = Field(0, ge=0)
    huber_m: float = Field(0.05, gt=0.0)  #: point-to-plane residuals beyond are down-weighted
    sigma_residual_m: float = Field(0.05, gt=0.0)  #: one point's residual noise, against the prior below
    prior_sigma_t_m: float = Field(0.1, gt=0.0)  #: per horizontal axis: how far the steps may leave the network
    prior_sigma_yaw_deg: float = Field(1.5, gt=0.0)
    #: full-resolution LiDAR pixels searched around each radar point (rows, cols), odd
    window: tuple[int, int] = (5, 15)
    k: int = Field(8, ge=3)  #: nearest LiDAR pixels per radar point, for its plane
    min_neighbours: int = Field(5, ge=3)
    max_planarity: float = Field(0.1, gt=0.0, le=1.0)  #: smallest / middle eigenvalue above: not a plane
    #: new neighbours and planes every step; false: the first step's planes (3.5 ms less a
    #: frame, validation RTE 0.144 against 0.136 m)
    refit_planes: bool = True

    @field_validator("window")
    @classmethod
    def _odd_window(cls, v: tuple[int, int]) -> tuple[int, int]:
        if any(x < 1 or x % 2 == 0 for x in v):
            raise ValueError(f"window must be two odd sizes >= 1, got {v}")
        return v
