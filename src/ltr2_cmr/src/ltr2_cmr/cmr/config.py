"""Configuration of the CMR network (``model:`` of ``config/cmr/<size>.yaml``).

``load_cmr_config(path)`` returns ``(name, CMRModelConfig, train_dict)``; the ``train:``
section belongs to the trainer and is passed through untouched.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PositiveInt, model_validator

__all__ = ["CMRModelConfig", "load_cmr_config", "default_cmr_config_path"]


class CMRModelConfig(BaseModel):
    """Sizes and switches of the CMR network (paper Sec. IV-B, V-A).

    Stage ``s`` of the Swin encoders works at ``image_size / (patch_size * 2**s)`` (rounded
    up; every stage pads to whole windows and marks the padding blank). The pose levels
    run coarse -> fine over the last ``n_scales`` stages: level 0 (Doppler-guided
    association, pose ``(q0, t0)``) on the coarsest stage, the progressive refinements on
    the finer ones.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    image_size: tuple[PositiveInt, PositiveInt] = (32, 675)  #: (H, W) of the cylindrical images; checked on input
    patch_size: tuple[PositiveInt, PositiveInt] = (2, 4)  #: initial patch embedding (rows, cols) downsampling
    channels: list[PositiveInt] = Field(default_factory=lambda: [16, 32, 48, 64])  #: per Swin stage
    #: blocks per stage (W-MSA, SW-MSA, ...)
    depths: list[PositiveInt] = Field(default_factory=lambda: [2, 2, 2, 2])
    heads: list[PositiveInt] = Field(default_factory=lambda: [1, 2, 2, 4])  #: attention heads per stage
    window: int = Field(4, ge=1)  #: Swin window (paper: 4); clipped to a stage's height when taller
    shift: int = Field(2, ge=0)  #: SW-MSA shift (paper: 2)
    mlp_ratio: float = Field(2.0, gt=0.0)
    xyz_scale: float = Field(10.0, gt=0.0)  #: metres; absolute xyz inputs are divided by it

    use_intensity: bool = True  #: False: the paper's "w/o Intensity" ablation (no intensity branches)
    use_doppler: bool = False  #: feed the radar Doppler image (m/s) as an extra radar geometry-branch channel

    n_scales: int = Field(4, ge=1)  #: pose levels (association + refinements), <= len(channels)
    pose_head: Literal["regress", "procrustes"] = "regress"
    assoc_dim: list[PositiveInt] | None = None  #: attention width per level (coarse->fine); None: stage channels
    assoc_heads: int = Field(2, ge=1)
    k_neighbours: int = Field(8, ge=1)  #: LiDAR pixels each radar point attends to (3-D nearest in the window)
    #: (rows, cols) of the image search window around a radar pixel
    search_window: tuple[PositiveInt, PositiveInt] = (3, 7)
    radar_neighbours: int = Field(8, ge=1)  #: radar points each gathered LiDAR pixel attends to
    patch_grid: tuple[PositiveInt, PositiveInt] = (2, 4)  #: (rows, cols) pixels of a refinement patch at its stage
    cross_patch_heads: int = Field(2, ge=1)
    detach_between_levels: bool = False  #: stop gradients through the pose used to warp the next level
    #: beyond the paper: these refinement levels (1 .. n_scales - 1) register to the full-
    #: resolution LiDAR pixels (their own xyz; the level's stage features repeated over their
    #: footprint) instead of their stage's pooled pixels. A pooled pixel's xyz is the mean over
    #: its footprint (8 x 16 pixels at the small size's level 1), ground and walls at several
    #: ranges averaged into one point; from an exact prior those levels moved the small
    #: network's estimate 0.12 -> 0.18 m off (benchmarks/cmr_levels.py).
    full_resolution_levels: list[int] = Field(default_factory=list)
    full_resolution_search_window: tuple[PositiveInt, PositiveInt] = (5, 15)  #: (rows, cols) full-resolution pixels
    #: beyond the paper: refinement levels after the finest one, each on the finest stage (and
    #: at full resolution when the finest level is) with the finest level's width and its own
    #: weights. One level removes only part of a large prior's error (from the 0.25 m / 5 deg
    #: validation prior v4's output level corrects 22 % of the forward and 76 % of the sideways
    #: error, benchmarks/cmr_levels.py), so further levels go on from where it stopped.
    #: ``train.init_from`` a checkpoint without them copies the finest level's weights into
    #: each (``extra_level_init``).
    extra_refinements: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _check(self) -> CMRModelConfig:
        n = len(self.channels)
        if n == 0 or len(self.depths) != n or len(self.heads) != n:
            raise ValueError("channels, depths and heads must have the same, non-zero length")
        if self.n_scales > n:
            raise ValueError(f"n_scales ({self.n_scales}) exceeds the number of Swin stages ({n})")
        for c, h in zip(self.channels, self.heads, strict=True):
            if c % h:
                raise ValueError(f"channels {c} not divisible by heads {h}")
        if self.assoc_dim is not None:
            if len(self.assoc_dim) != self.n_scales:
                raise ValueError("assoc_dim needs one width per pose level")
            if any(d % self.assoc_heads for d in self.assoc_dim):
                raise ValueError("assoc_dim entries must be divisible by assoc_heads")
        elif any(self.channels[i] % self.assoc_heads for i in range(n - self.n_scales, n)):
            raise ValueError("stage channels used as assoc_dim must be divisible by assoc_heads")
        if self.k_neighbours > self.search_window[0] * self.search_window[1]:
            raise ValueError("k_neighbours exceeds the search window's pixel count")
        if any(not 0 < lvl < self.n_scales for lvl in self.full_resolution_levels):
            raise ValueError("full_resolution_levels are refinement levels: 1 .. n_scales - 1")
        fh, fw = self.full_resolution_search_window
        if self.full_resolution_levels and self.k_neighbours > fh * fw:
            raise ValueError("k_neighbours exceeds full_resolution_search_window's pixel count")
        if self.shift >= self.window and self.shift > 0:
            raise ValueError("shift must be smaller than window")
        return self

    @property
    def n_levels(self) -> int:
        """Pose levels: the association, the refinements, and the extra refinements."""
        return self.n_scales + self.extra_refinements

    def level_dims(self) -> list[int]:
        """Association width of each pose level, coarse -> fine (extra levels: the finest's)."""
        if self.assoc_dim is not None:
            dims = list(self.assoc_dim)
        else:
            n = len(self.channels)
            dims = [self.channels[n - 1 - lvl] for lvl in range(self.n_scales)]
        return dims + dims[-1:] * self.extra_refinements

    def level_stage(self, level: int) -> int:
        """Swin stage index used by pose level ``level`` (0 = coarsest = last stage; the extra
        refinements use the finest level's stage)."""
        return len(self.channels) - 1 - min(level, self.n_scales - 1)

    def level_is_full_resolution(self, level: int) -> bool:
        """Whether pose ``level`` registers to the full-resolution LiDAR pixels (an extra
        refinement does when the finest level does)."""
        return min(level, self.n_scales - 1) in self.full_resolution_levels


def default_cmr_config_path(size: str = "small") -> Path:
    from ltr2_cmr.preprocess import default_config_dir

    return default_config_dir() / "cmr" / f"{size}.yaml"


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: mappings merge key by key, anything else (lists too) is replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _resolve_path(path: str | Path, relative_to: Path | None = None) -> Path:
    """A config path, or a bare size name (``small``) looked up beside ``relative_to`` or in ``config/cmr``."""
    p = Path(path)
    if p.suffix == "" and len(p.parts) == 1:
        beside = None if relative_to is None else relative_to / f"{p.name}.yaml"
        return beside if beside is not None and beside.exists() else default_cmr_config_path(p.name)
    if relative_to is not None and not p.is_absolute():
        return relative_to / p
    return p


def _read_tree(p: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The YAML of ``p`` with its ``base:`` chain merged under it (a variant names only what it changes)."""
    key = p.resolve()
    if key in chain:
        raise ValueError(f"{p}: 'base' chain loops: " + " -> ".join(str(c.name) for c in (*chain, key)))
    with open(p) as fh:
        raw = yaml.safe_load(fh) or {}
    if not isinstance(raw, dict):
        raise ValueError(f"{p}: expected a mapping at the top level")
    unknown = set(raw) - {"name", "base", "model", "train"}
    if unknown:
        raise ValueError(f"{p}: unknown top-level keys {sorted(unknown)}")
    for section in ("model", "train"):
        if raw.get(section) is not None and not isinstance(raw[section], dict):
            raise ValueError(f"{p}: '{section}' must be a mapping")
    base = raw.pop("base", None)
    if base is None:
        return raw
    base_path = _resolve_path(str(base), p.parent)
    if not base_path.exists():
        raise FileNotFoundError(f"{p}: base config '{base}' not found ({base_path})")
    tree = _read_tree(base_path, (*chain, key))
    tree.pop("name", None)  # a variant is its own config: its name is its own or its file's
    return _merge(tree, raw)


def load_cmr_config(path: str | Path) -> tuple[str, CMRModelConfig, dict[str, Any]]:
    """Read ``config/cmr/<size>.yaml``: ``(name, CMRModelConfig(model:), train: as a dict)``.

    ``path`` may also be a bare size name (``small``, ``paper``) looked up in ``config/cmr``.
    A file may start from another with ``base: <name or path>`` (relative to its own folder)
    and give only what differs: mappings merge key by key, lists and values replace.
    """
    p = Path(path)
    if not p.exists():
        p = _resolve_path(path)
    raw = _read_tree(p)
    name = str(raw.get("name") or p.stem)
    model = CMRModelConfig(**(raw.get("model") or {}))
    train = dict(raw.get("train") or {})
    return name, model, train
