"""The ``finetune:`` section of ``config/ltr2.yaml`` (paper Sec. III-E, Alg. 2; DESIGN.md §5).

Defaults are the paper's where it gives a value (a = 0.3, b = 0.245, r = 3, tau_mu = 0.25 m,
L_min = 400 m, 30 epochs at lr 1e-4) and ours where it does not (window length and stride,
lambda, the anchor term, the gate); each field's comment says why it was chosen.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ltr2_core.config import load_section


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SsimConfig(_Model):
    """The pseudo-images L_SSIM compares: both radar frames projected into the node's LiDAR
    frame, range per pixel on a coarse cylindrical grid over the radar's field of view."""

    rows: int = Field(16, ge=4)
    cols: int = Field(96, ge=8)
    azimuth_deg: float = Field(140.0, gt=0.0, le=360.0)  #: width of the grid, centred ahead of the LiDAR
    elevation_deg: tuple[float, float] = (-30.0, 30.0)
    max_range_m: float = Field(60.0, gt=0.0)
    blur_sigma_px: float = Field(1.0, ge=0.0)  #: normalized Gaussian fill of the sparse image (0: none)
    window: int = Field(5, ge=3)  #: SSIM window (odd)


class FinetuneTrainConfig(_Model):
    epochs: int = Field(30, ge=1)
    lr: float = Field(1.0e-4, gt=0.0)
    #: lambda of eq. 17: L = lambda L_SSIM + (1 - lambda) L_geo (the paper gives none)
    ssim_weight: float = Field(0.5, ge=0.0, le=1.0)
    #: beta: the positive samples' anchor to the repeat's accepted poses (keeps the absolute
    #: alignment the two consistency terms cannot see); 0 is the paper's loss alone
    anchor_weight: float = Field(1.0, ge=0.0)
    pairs_per_node: int = Field(2, ge=1)  #: radar pairs drawn per library node per epoch
    #: an epoch visits a random subset of the nodes when all of them would take more steps (the
    #: 30-epoch budget of a 400 m route on 2 CPU cores; ~0.4 s a step there, measured)
    max_steps_per_epoch: int = Field(120, ge=1)
    anchors_per_node: int = Field(2, ge=0)  #: positive samples anchored per node per epoch
    nn_max_m: float = Field(1.0, gt=0.0)  #: nearest-neighbour pairs of L_geo farther apart are dropped
    heldout_fraction: float = Field(0.2, ge=0.0, lt=1.0)  #: positive samples kept out for the gate
    #: parameter prefixes trained; the LiDAR branches stay frozen so the nodes' cached features stay valid
    trainable: list[str] = Field(default_factory=lambda: ["radar_geo.", "radar_int.", "levels."])
    grad_clip: float = Field(10.0, gt=0.0)
    torch_threads: int = Field(1, ge=0)  #: 0: torch's default (all cores); 1 leaves a core to the rest
    seed: int = 0
    ssim: SsimConfig = SsimConfig()


class GateConfig(_Model):
    """A fine-tuned checkpoint is promoted only when both hold (Sec. III-E; DESIGN.md §5)."""

    #: held-out positives: the new network's mean error against the accepted poses may exceed
    #: the old one's by at most this (m)
    positive_tolerance_m: float = Field(0.005, ge=0.0)
    #: negatives: the self-assessed drift of the full registration must drop by at least this (m)
    min_negative_gain_m: float = Field(0.0, ge=0.0)
    max_frames: int = Field(300, ge=1)  #: per set, evenly spread (the replay costs a registration a frame)


class FinetuneConfig(_Model):
    #: sliding windows along the teach path (arc length of each frame's nearest teach point)
    window_m: float = Field(10.0, gt=0.0)  #: ~8 s of driving, ~110 radar frames at 1.2 m/s and 14 Hz
    stride_m: float = Field(5.0, gt=0.0)  #: half a window: every frame lies in two windows
    min_window_frames: int = Field(10, ge=2)
    #: 'offset': negative when mu - a sigma - b > 0 (DESIGN.md's reading); 'paper': the printed
    #: a sigma - mu - b > 0
    classifier: Literal["offset", "paper"] = "offset"
    a: float = 0.3
    b: float = 0.245
    #: a window is positive when mu - a sigma - b < -positive_margin_m (consistent, not borderline)
    positive_margin_m: float = Field(0.1, ge=0.0)
    positive_ratio: float = Field(3.0, ge=0.0)  #: r_a: positive samples kept per negative one
    tau_mu_m: float = Field(0.25, ge=0.0)  #: the rule: max mu of the negative windows above this ...
    min_negative_length_m: float = Field(400.0, ge=0.0)  #: ... or the negative windows cover more than L_min
    #: which frames carry a drift: 'registered' (every successful registration) or 'accepted'
    frames: Literal["registered", "accepted"] = "registered"
    seed: int = 0
    train: FinetuneTrainConfig = FinetuneTrainConfig()
    gate: GateConfig = GateConfig()

    @model_validator(mode="after")
    def _stride(self) -> FinetuneConfig:
        if self.stride_m > self.window_m:
            raise ValueError(f"stride_m {self.stride_m} > window_m {self.window_m} leaves parts of the route unseen")
        return self


def load_finetune_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> FinetuneConfig:
    """``finetune:`` of ``path`` (YAML file or config dir; default the repository's), then dotted
    overrides relative to the section or with the ``finetune.`` prefix."""
    return load_section("finetune", FinetuneConfig, path, overrides)
