"""Pre-training of the CMR network (paper Sec. III-B, V-A): ``ltr2 train``.

Adam (β 0.9, 0.999) over the network's and the loss's parameters (the learnable s_q, s_t),
lr ``lr`` decayed exponentially every ``decay_every_steps`` steps to ``lr_min`` (γ derived
from the run's length when not given), priors = ground truth perturbed afresh every epoch
(:mod:`ltr2_cmr.cmr.data`), validation every epoch on held-out *sequences* (``--val`` bags,
or a seeded ``val_fraction`` of the sources; with a single source, its last ``val_fraction``
in time) giving the val loss and the val RTE/RYE of ``T_est = output.T @ T_prior`` against
``T_true``.

Writes under ``out`` (rank 0 only): ``config.json`` (effective config), ``train.log``,
``history.json``, ``curves.png``, ``last.pt`` and ``best.pt`` (by ``best_metric``), each
(but the appended log) to a temporary file renamed into place, so a kill never leaves half
a checkpoint. An ``out`` that already holds a run (:data:`RUN_FILES`) is refused before any
data is read unless ``resume`` continues it or ``overwrite`` starts it afresh; even then
its checkpoints are replaced only as the new run writes its own. A
checkpoint holds only tensors, primitives and dicts (``torch.load(weights_only=True)``):
model, loss, optimiser and scheduler state, epoch, history, the full config and the sha256
of the canonical JSON of the model config, which ``ltr2_cmr.cmr.checkpoint.load_checkpoint``
checks (that module loads checkpoints, so that inference never imports this one).

Runs unchanged on CUDA (``device: auto``) and under ``torchrun --nproc_per_node=N`` (DDP,
initialised from the env when ``WORLD_SIZE`` > 1: nccl on CUDA, gloo on CPU; ``batch_size``
is the global batch, split over the ranks; validation metrics are averaged over all ranks).
"""

from __future__ import annotations

import datetime
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, ValidationError, field_validator

from ltr2_cmr.cmr.checkpoint import TrainError, config_hash, load_checkpoint, model_config_dict, validation_message
from ltr2_cmr.cmr.data import (
    AugmentConfig,
    CMRDataset,
    DataConfig,
    DataError,
    build_cache,
    collate,
    discover_sources,
    split_sources,
)
from ltr2_cmr.cmr.geometry import matrix_to_quat
from ltr2_cmr.plane_config import CmrPlaneConfig
from ltr2_core.atomic import atomic_path, partial_path, replace_into_place, write_json
from ltr2_core.frames import FrameError

CHECKPOINT_FORMAT = 1

__all__ = ["TrainConfig", "LossConfig", "TrainError", "Backend", "train", "apply_overrides"]


class LossConfig(BaseModel):
    """Arguments of ``CMRLoss`` (paper Sec. V-A)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    level_weights: tuple[NonNegativeFloat, ...] = (1.6, 0.8, 0.4, 0.2)  #: finest level first
    s_q_init: float = -2.5
    s_t_init: float = 0.0
    learn_scales: bool = True


class TrainConfig(BaseModel):
    """``train:`` section of ``config/cmr/<size>.yaml``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    epochs: int = Field(30, ge=1)
    #: end this run after this epoch (1-based) while the lr schedule stays that of ``epochs``;
    #: ``--resume`` continues it. How the shipped checkpoints were stopped early, reproducibly.
    stop_after_epoch: int | None = Field(None, ge=1)
    batch_size: int = Field(16, ge=1)  #: global batch (split over DDP ranks)
    lr: float = Field(2e-3, gt=0.0)
    lr_min: float = Field(1e-5, gt=0.0)
    betas: tuple[float, float] = (0.9, 0.999)  #: Adam's, each in [0, 1)
    weight_decay: float = Field(0.0, ge=0.0)
    decay: Literal["exponential", "none"] = "exponential"
    decay_every_steps: int = Field(1, ge=1)  #: paper: exponential decay every N steps
    gamma: float | None = Field(None, gt=0.0, le=1.0)  #: None: reach lr_min at the last step
    grad_clip: float | None = Field(10.0, gt=0.0)  #: max global grad norm (None: off)
    augment: AugmentConfig = AugmentConfig()
    data: DataConfig = DataConfig()
    loss: LossConfig = LossConfig()
    num_workers: int = Field(2, ge=0)
    seed: int = 0
    val_fraction: float = Field(0.2, ge=0.0, lt=1.0)  #: of the sequences, when no --val bags
    max_train_pairs: int | None = Field(None, ge=1)  #: evenly thinned beyond this
    max_val_pairs: int | None = Field(None, ge=1)
    best_metric: Literal["val_rte", "val_loss"] = "val_rte"  #: the loss's learnt s_q, s_t rescale val_loss
    device: str = "auto"  #: auto | cpu | cuda | cuda:N
    find_unused_parameters: bool = True  #: DDP
    ddp_timeout_s: float = Field(7200.0, gt=0.0)  #: rank 0 builds the data cache meanwhile
    #: start from this checkpoint's weights (and loss scales) instead of a random init: a variant
    #: of a trained network (another model config is allowed where every tensor's shape matches)
    init_from: str | None = None
    #: train only the network's parameters whose names start with one of these prefixes
    #: (``levels.4.``: pose level 4), the rest frozen; the loss scales always train. None: all.
    #: How new levels are fitted onto a trained network without moving what it had learnt.
    trainable: list[str] | None = None

    @field_validator("betas")
    @classmethod
    def _betas(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not all(0.0 <= b < 1.0 for b in v):
            raise ValueError(f"betas must each be >= 0 and < 1, got {v}")
        return v

    @field_validator("trainable")
    @classmethod
    def _some_trainable(cls, v: list[str] | None) -> list[str] | None:
        if v is not None and not v:  # every parameter would be frozen, silently
            raise ValueError("trainable: an empty list would freeze the whole network; "
                             "leave it out (null) to train every parameter")
        return v
    #: train through the point-to-plane steps the ``cmr`` method runs on the network's pose
    #: (``registration.cmr_plane``'s schema): their pose is one more loss level, the finest
    #: (``loss.level_weights`` then needs one weight more), and validation scores it. The
    #: steps' planes come from the LiDAR alone, so the gradient reaches the network through
    #: its pose and its point weights. None: the network's own poses only, as the paper.
    plane_steps: CmrPlaneConfig | None = None


# ----------------------------------------------------------------------------- model backend


@dataclass
class Backend:
    """How a config file becomes a network and a loss (the real one by default; tests swap
    in a stand-in)."""

    load_config: Callable[[Any], tuple[str, Any, dict[str, Any]]]
    build_model: Callable[[Any], torch.nn.Module]
    build_loss: Callable[[Any, dict[str, Any]], torch.nn.Module]  #: (model config, train.loss as a dict)
    #: ``train.init_from``'s weights made to fit the model config (state, model config) -> state
    adapt_init: Callable[[dict[str, Any], Any], dict[str, Any]] | None = None


def _real_loss(model_cfg: Any, loss_cfg: dict[str, Any]) -> torch.nn.Module:
    from ltr2_cmr.cmr.loss import CMRLoss

    return CMRLoss(**loss_cfg)


def default_backend() -> Backend:
    from ltr2_cmr.cmr.config import load_cmr_config
    from ltr2_cmr.cmr.model import build_model, extra_level_init

    return Backend(load_cmr_config, build_model, _real_loss, extra_level_init)


def apply_overrides(train_dict: dict[str, Any], overrides: dict[str, Any] | None) -> dict[str, Any]:
    """The train section's full tree (its defaults filled in) with dotted overrides, relative to
    it or prefixed ``train.``: every config's semantics (:mod:`ltr2_core.config`), so an unknown
    key raises ``KeyError`` and a file value :class:`TrainConfig` refuses ``ValidationError``. A
    section that is ``None`` (``plane_steps``) is set whole: ``train.plane_steps={iterations: 3}``."""
    from ltr2_core.config import apply_overrides as apply_dotted

    tree = TrainConfig(**train_dict).model_dump()
    apply_dotted(tree, overrides, prefix="train")
    return tree


# ----------------------------------------------------------------------------- helpers


def _freeze_all_but(model: torch.nn.Module, prefixes: list[str], log: Callable[[str], None]) -> None:
    """``train.trainable``: freeze every parameter of ``model`` whose name starts with none of
    ``prefixes``; a prefix that names no parameter is refused (a typo would freeze everything)."""
    names = [n for n, _ in model.named_parameters()]
    unused = [p for p in prefixes if not any(n.startswith(p) for n in names)]
    if unused:
        raise TrainError(f"train.trainable: {', '.join(unused)} names no parameter of this network "
                         f"(its top-level modules: {', '.join(sorted({n.split('.')[0] for n in names}))})")
    kept = 0
    for n, p in model.named_parameters():
        p.requires_grad_(any(n.startswith(pre) for pre in prefixes))
        kept += p.numel() if p.requires_grad else 0
    log(f"train.trainable: training {kept} of {sum(p.numel() for p in model.parameters())} parameters "
        f"({', '.join(prefixes)}), the rest frozen")


class _Net(torch.nn.Module):
    """Network + loss in one module, so DDP synchronises the loss's s_q, s_t too."""

    def __init__(self, model: torch.nn.Module, loss: torch.nn.Module, plane: CmrPlaneConfig | None = None):
        super().__init__()
        self.model = model
        self.loss = loss
        self.plane = plane if plane is not None and plane.iterations > 0 else None

    def run(self, batch: dict[str, Any]) -> tuple[Any, list[tuple[torch.Tensor, torch.Tensor]]]:
        """The network's output and the poses the loss scores (coarse -> fine): its levels, and
        with ``train.plane_steps`` the steps' pose after them."""
        if self.plane is None:
            out = self.model(batch)
            return out, list(out.poses)
        out = self.model(batch, self.plane)
        return out, list(out.poses) + [(matrix_to_quat(out.T[:, :3, :3]), out.T[:, :3, 3])]

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, Any], Any]:
        out, poses = self.run(batch)
        loss, stats = self.loss(poses, batch["T_delta"])
        return loss, stats, out


@dataclass
class _Dist:
    world: int = 1
    rank: int = 0
    local_rank: int = 0
    initialised: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def _setup_dist(device_req: str, timeout_s: float) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    if torch.distributed.is_initialized():
        return _Dist(world, torch.distributed.get_rank(), local, False)
    use_cuda = torch.cuda.is_available() and device_req != "cpu"
    if use_cuda:
        torch.cuda.set_device(local)
    torch.distributed.init_process_group("nccl" if use_cuda else "gloo",
                                         timeout=datetime.timedelta(seconds=timeout_s))
    return _Dist(world, rank, local, True)


def _resolve_device(req: str, dist: _Dist) -> torch.device:
    if req == "auto":
        req = "cuda" if torch.cuda.is_available() else "cpu"
    if req.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainError("device 'cuda' asked for but torch sees no CUDA device")
        if req == "cuda":
            return torch.device("cuda", dist.local_rank if dist.world > 1 else torch.cuda.current_device())
        return torch.device(req)
    if req != "cpu":
        raise TrainError(f"unknown device '{req}' (auto, cpu, cuda, cuda:N)")
    return torch.device("cpu")


def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    nb = device.type == "cuda"
    return {k: v.to(device, non_blocking=nb) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _thin(idx: list[int], cap: int | None) -> list[int]:
    if cap is None or len(idx) <= cap:
        return idx
    pick = np.unique(np.linspace(0, len(idx) - 1, cap).round().astype(int))
    return [idx[i] for i in pick]


class _Schedule:
    """Exponential decay every ``every`` steps, floored at ``lr_min``; state = step count."""

    def __init__(self, opt: torch.optim.Optimizer, cfg: TrainConfig, total_steps: int):
        self.opt, self.lr0, self.lr_min, self.every = opt, cfg.lr, cfg.lr_min, cfg.decay_every_steps
        self.step_count = 0
        if cfg.decay == "none":
            self.gamma = 1.0
        elif cfg.gamma is not None:
            self.gamma = cfg.gamma
        else:
            n = max(1, (total_steps - 1) // self.every)
            self.gamma = (min(self.lr_min, self.lr0) / self.lr0) ** (1.0 / n)
        self._apply()

    def lr(self) -> float:
        return max(self.lr0 * self.gamma ** (self.step_count // self.every), min(self.lr_min, self.lr0))

    def _apply(self) -> None:
        for g in self.opt.param_groups:
            g["lr"] = self.lr()

    def step(self) -> None:
        self.step_count += 1
        self._apply()

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step_count, "gamma": self.gamma, "every": self.every, "lr0": self.lr0,
                "lr_min": self.lr_min}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.step_count = int(state["step"])
        self._apply()


def _pose_errors(T_true: np.ndarray, T_est: np.ndarray) -> tuple[list[float], list[float]]:
    from ltr2_core.metrics import relative_pose_error

    te, ye = [], []
    for a, b in zip(T_true, T_est, strict=True):
        if not np.all(np.isfinite(b)):
            te.append(float("inf"))
            ye.append(180.0)
            continue
        t, y = relative_pose_error(a, b)
        te.append(t)
        ye.append(y)
    return te, ye


def _scalar_params(loss: torch.nn.Module) -> dict[str, float]:
    return {n: float(p.detach().cpu()) for n, p in loss.named_parameters() if p.numel() == 1}


def write_curves(history: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(ep, [h["train_loss"] for h in history], "o-", label="train")
    ax[0].plot(ep, [h["val_loss"] for h in history], "o-", label="val")
    ax[0].set_title("loss")
    ax[0].legend()
    ax[1].plot(ep, [h["val_rte_m"] for h in history], "o-", label="val RTE")
    ax[1].plot(ep, [h["prior_rte_m"] for h in history], "--", color="grey", label="prior")
    ax[1].set_title("val RTE [m]")
    ax[1].legend()
    ax[2].plot(ep, [h["val_rye_deg"] for h in history], "o-", label="val RYE")
    ax[2].plot(ep, [h["prior_rye_deg"] for h in history], "--", color="grey", label="prior")
    ax[2].set_title("val RYE [deg]")
    ax[2].legend()
    for a in ax:
        a.set_xlabel("epoch")
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, overwrite=True) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


#: what makes a folder a training run: ``--out`` holding one is refused without resume/overwrite
RUN_FILES = ("last.pt", "best.pt", "history.json")


def check_run_dir(out: str | os.PathLike[str], resume: bool = False, overwrite: bool = False) -> Path:
    """Refuse ``out`` before any data is read (a :class:`TrainError`, one line).

    Refused: a path that is a file (or under one), ``resume`` together with ``overwrite``,
    and a folder holding a run (:data:`RUN_FILES`) when neither ``resume`` continues it nor
    ``overwrite`` starts it afresh.
    """
    out = Path(out)
    if resume and overwrite:
        raise TrainError("--resume continues the run in --out and --overwrite starts it afresh: give one of them")
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out}: exists and is not a folder")
    ancestor = out.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise TrainError(f"--out {out}: {ancestor} is not a folder")
    found = [name for name in RUN_FILES if (out / name).exists()]
    if found and not (resume or overwrite):
        raise TrainError(f"--out {out} already holds a training run ({', '.join(found)}): --resume continues it, "
                         f"--overwrite starts it afresh")
    return out


def _save_checkpoint(ck: dict[str, Any], path: Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, renamed into place when written."""
    tmp = partial_path(path)
    try:
        torch.save(ck, tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    replace_into_place(tmp, path)


# ----------------------------------------------------------------------------- train


def train(config_path: str | os.PathLike[str], data: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
          resume: bool = False, *, val: Sequence[str | os.PathLike[str]] | None = None, epochs: int | None = None,
          device: str | None = None, overrides: dict[str, Any] | None = None,
          cache_dir: str | os.PathLike[str] | None = None, progress: bool = True,
          backend: Backend | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Train (or resume) the CMR network; see the module doc. Returns ``history``, ``best``,
    ``epoch``, ``model`` (the unwrapped network) and ``loss``.

    ``out`` holding a run is refused at once unless ``resume`` or ``overwrite``
    (:func:`check_run_dir`); the check runs on every rank before the ranks meet, so none has
    written anything yet.
    """
    from tqdm import tqdm

    backend = backend or default_backend()
    out = check_run_dir(out, resume, overwrite)
    try:
        name, model_cfg, train_dict = backend.load_config(config_path)
    except ValidationError as exc:
        raise TrainError(validation_message(exc, f"model config in {config_path}")) from None
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise TrainError(f"cannot load {config_path}: {exc}") from None
    try:
        train_dict = apply_overrides(train_dict, overrides)
        if epochs is not None:
            train_dict["epochs"] = epochs
        if device is not None:
            train_dict["device"] = device
        cfg = TrainConfig(**train_dict)
    except ValidationError as exc:
        raise TrainError(validation_message(exc, f"train config of {config_path}")) from None
    except KeyError as exc:
        raise TrainError(f"{exc.args[0] if exc.args else exc} (train config of {config_path})") from None
    m_hash = config_hash(model_cfg)
    m_dict = model_config_dict(model_cfg)

    dist = _setup_dist(cfg.device, cfg.ddp_timeout_s)
    try:
        return _train(cfg, name, model_cfg, m_dict, m_hash, data, val, out, resume, cache_dir, progress, backend,
                      dist, tqdm, str(config_path))
    finally:
        if dist.initialised:
            torch.distributed.destroy_process_group()


def _train(cfg: TrainConfig, name: str, model_cfg: Any, m_dict: dict[str, Any], m_hash: str, data: Sequence[Any],
           val: Sequence[Any] | None, out: Path, resume: bool, cache_dir: Any, progress: bool, backend: Backend,
           dist: _Dist, tqdm: Any, config_path: str) -> dict[str, Any]:
    dev = _resolve_device(cfg.device, dist)
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train.log"

    def log(msg: str) -> None:
        if dist.main:
            with open(log_path, "a") as f:
                f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}\n")

    last_path = out / "last.pt"
    ck = None
    if resume:
        if not last_path.is_file():
            raise TrainError(f"nothing to resume: no {last_path}")
        ck = load_checkpoint(last_path, m_hash)

    # -- data
    try:
        train_src = discover_sources(data)
        val_src = discover_sources(val) if val else []
        if not val_src:
            train_src, val_src = split_sources(train_src, cfg.val_fraction, cfg.seed)
        cdir = Path(cache_dir) if cache_dir else out / "cache"
        if dist.main:
            for s in train_src + val_src:
                build_cache(s, cfg.data, cdir, log=log)
        dist.barrier()
        train_caches = [build_cache(s, cfg.data, cdir) for s in train_src]
        val_caches = [build_cache(s, cfg.data, cdir) for s in val_src]
        full = CMRDataset(train_caches, cfg.augment, train=True, seed=cfg.seed)
        if val_caches:
            train_idx = list(range(len(full)))
            val_ds = CMRDataset(val_caches, cfg.augment, full.preprocess, train=False, seed=cfg.seed)
            val_idx = list(range(len(val_ds)))
        else:
            train_idx, val_idx = full.tail_split(cfg.val_fraction)
            val_ds = full.subset(range(len(full)), train=False)
            if val_idx:
                log(f"a single sequence: validating on its last {cfg.val_fraction:.0%} in time")
    except (DataError, FrameError) as exc:  # FrameError: bagio.BagError (unreadable bag, bad message)
        raise TrainError(str(exc)) from None
    train_idx = _thin(train_idx, cfg.max_train_pairs)
    val_idx = _thin(val_idx, cfg.max_val_pairs)
    if not train_idx:
        raise TrainError("no training pairs (every pair went to validation): add data or lower val_fraction")
    train_ds = full.subset(train_idx, train=True)
    val_ds = val_ds.subset(val_idx, train=False)
    log(f"{len(train_ds)} training pairs from {len(train_src)} sequence(s), {len(val_ds)} validation pairs "
        f"from {len(val_src) or 1} sequence(s); device {dev}, world size {dist.world}")

    # -- model
    torch.manual_seed(cfg.seed)
    model = backend.build_model(model_cfg)
    loss_fn = backend.build_loss(model_cfg, cfg.loss.model_dump())
    if cfg.init_from and ck is None:
        init = load_checkpoint(cfg.init_from)
        state = init["model"] if backend.adapt_init is None else backend.adapt_init(init["model"], model_cfg)
        try:
            model.load_state_dict(state)
            if "loss" in init:
                loss_fn.load_state_dict(init["loss"])
        except RuntimeError as exc:
            raise TrainError(f"train.init_from {cfg.init_from}: its weights do not fit this model config "
                             f"({str(exc).splitlines()[0]})") from None
        log(f"initialised from {cfg.init_from} (config '{init.get('config', {}).get('name', '?')}', "
            f"epoch {init.get('epoch', '?')})")
    if cfg.trainable is not None:
        _freeze_all_but(model, cfg.trainable, log)
    net = _Net(model, loss_fn, cfg.plane_steps).to(dev)
    ddp = net
    if dist.world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[dev.index] if dev.type == "cuda" else None,
            find_unused_parameters=cfg.find_unused_parameters)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=cfg.lr, betas=cfg.betas,
                           weight_decay=cfg.weight_decay)

    per_rank = max(1, cfg.batch_size // dist.world)
    g = torch.Generator()
    if dist.world > 1:
        sampler: Any = torch.utils.data.DistributedSampler(train_ds, dist.world, dist.rank, shuffle=True,
                                                           seed=cfg.seed, drop_last=True)
        n_rank = len(sampler)
    else:
        sampler = torch.utils.data.RandomSampler(train_ds, generator=g)
        n_rank = len(train_ds)
    drop_last = n_rank > per_rank
    loader_kw = {"num_workers": cfg.num_workers, "collate_fn": collate, "pin_memory": dev.type == "cuda"}
    train_loader = torch.utils.data.DataLoader(train_ds, per_rank, sampler=sampler, drop_last=drop_last, **loader_kw)
    val_shard = torch.utils.data.Subset(val_ds, list(range(dist.rank, len(val_ds), dist.world)))
    val_loader = torch.utils.data.DataLoader(val_shard, per_rank, shuffle=False, **loader_kw)
    steps_per_epoch = len(train_loader)
    sched = _Schedule(opt, cfg, cfg.epochs * steps_per_epoch)

    history: list[dict[str, Any]] = []
    best = {"metric": cfg.best_metric, "value": float("inf"), "epoch": -1}
    start_epoch = 0
    if ck is not None:
        net.model.load_state_dict(ck["model"])
        net.loss.load_state_dict(ck["loss"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        history = list(ck.get("history", []))
        best = dict(ck.get("best", best))
        start_epoch = int(ck["epoch"]) + 1
        log(f"resumed from {last_path} after epoch {ck['epoch']}")

    full_config = {"name": name, "model": m_dict, "train": cfg.model_dump(mode="json")}
    if dist.main:
        effective = {**full_config, "config_hash": m_hash, "config_path": config_path,
                     "data": [str(p) for p in data], "val": [str(p) for p in val or []],
                     "sources": {"train": [s.name for s in train_src], "val": [s.name for s in val_src]},
                     "pairs": {"train": len(train_ds), "val": len(val_ds)}, "world_size": dist.world,
                     "device": str(dev), "steps_per_epoch": steps_per_epoch, "lr_gamma": sched.gamma}
    # a run started afresh over an earlier one (overwrite) writes its config.json with its first
    # checkpoint: until then the files in ``out`` stay the earlier run's, and agree
    config_pending = ck is None and any((out / n).exists() for n in RUN_FILES)
    if config_pending:
        log(f"starting afresh over the run in {out}: its files are replaced as this run writes its own")
    elif dist.main:
        write_json(out / "config.json", effective, indent=1)

    def checkpoint(epoch: int) -> dict[str, Any]:
        return {"format": CHECKPOINT_FORMAT, "epoch": epoch, "model": net.model.state_dict(),
                "loss": net.loss.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "config": full_config, "config_hash": m_hash, "history": history, "best": best}

    last_val_rte = history[-1]["val_rte_m"] if history else float("nan")
    end_epoch = cfg.epochs if cfg.stop_after_epoch is None else min(cfg.epochs, cfg.stop_after_epoch)
    if end_epoch < cfg.epochs:
        log(f"stopping after epoch {end_epoch} of a {cfg.epochs}-epoch schedule (train.stop_after_epoch)")
    for epoch in range(start_epoch, end_epoch):
        t0 = time.perf_counter()
        train_ds.set_epoch(epoch)
        g.manual_seed(cfg.seed * 100_003 + epoch)
        if dist.world > 1:
            sampler.set_epoch(epoch)
        ddp.train()
        tot, n_batches = 0.0, 0
        bar = tqdm(train_loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                   disable=not (progress and dist.main), leave=False)
        for batch in bar:
            batch = _to(batch, dev)
            loss, _, _ = ddp(batch)
            if not torch.isfinite(loss):
                raise TrainError(f"non-finite training loss at epoch {epoch + 1}, step {sched.step_count}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            sched.step()
            tot += float(loss.detach())
            n_batches += 1
            bar.set_postfix(loss=f"{tot / n_batches:.4f}", val_rte=f"{last_val_rte:.3f}")
        bar.close()
        sums = torch.tensor([tot, n_batches], dtype=torch.float64)
        v = _validate(ddp, val_loader, dev)
        if dist.world > 1:
            sums = sums.to(dev) if dev.type == "cuda" else sums
            v = v.to(dev) if dev.type == "cuda" else v
            torch.distributed.all_reduce(sums)
            torch.distributed.all_reduce(v)
        sums, v = sums.cpu().tolist(), v.cpu().tolist()
        nv = v[1]
        mean = (lambda x, n=nv: x / n if n > 0 else float("nan"))  # noqa: E731

        rec = {"epoch": epoch + 1, "train_loss": sums[0] / max(sums[1], 1), "val_loss": v[0] / max(v[6], 1)
               if v[6] > 0 else float("nan"), "val_rte_m": mean(v[2]), "val_rye_deg": mean(v[3]),
               "prior_rte_m": mean(v[4]), "prior_rye_deg": mean(v[5]), "val_pairs": int(nv),
               "lr": sched.lr(), "seconds": round(time.perf_counter() - t0, 2), **_scalar_params(net.loss)}
        history.append(rec)
        last_val_rte = rec["val_rte_m"]
        key = rec["val_rte_m"] if cfg.best_metric == "val_rte" else rec["val_loss"]
        if not math.isfinite(key):  # no validation pairs: fall back to the training loss
            key = rec["train_loss"]
        improved = key < best["value"]
        if improved:
            best = {"metric": cfg.best_metric, "value": float(key), "epoch": epoch + 1}
        if dist.main:
            ck_now = checkpoint(epoch)
            _save_checkpoint(ck_now, last_path)
            if improved:
                _save_checkpoint(ck_now, out / "best.pt")
            if config_pending:
                write_json(out / "config.json", effective, indent=1)
                config_pending = False
            write_json(out / "history.json", history, indent=1)
            write_curves(history, out / "curves.png")
            line = (f"epoch {epoch + 1}/{cfg.epochs}: train loss {rec['train_loss']:.4f}, val loss "
                    f"{rec['val_loss']:.4f}, val RTE {rec['val_rte_m']:.3f} m, RYE {rec['val_rye_deg']:.2f} deg "
                    f"(prior {rec['prior_rte_m']:.3f} m, {rec['prior_rye_deg']:.2f} deg), lr {rec['lr']:.2e}, "
                    f"{rec['seconds']:.1f} s" + (" *" if improved else ""))
            log(line)
            if progress:
                tqdm.write(line)
    return {"history": history, "best": best, "epoch": max(end_epoch, start_epoch), "model": net.model,
            "loss": net.loss, "out": out}


@torch.no_grad()
def _validate(ddp: torch.nn.Module, loader: Any, dev: torch.device) -> torch.Tensor:
    """Sums over this rank's validation pairs: [loss·B, pairs, RTE, RYE, prior RTE, prior RYE, batches·B]."""
    ddp.eval()
    acc = np.zeros(7)
    net = ddp.module if hasattr(ddp, "module") else ddp
    for batch in loader:
        batch = _to(batch, dev)
        out, poses = net.run(batch)
        loss, _ = net.loss(poses, batch["T_delta"])
        B = int(batch["T_prior"].shape[0])
        T_prior = batch["T_prior"].double()
        T_est = (out.T.double() @ T_prior).cpu().numpy()
        T_true = batch["T_true"].double().cpu().numpy()
        te, ye = _pose_errors(T_true, T_est)
        pe, py = _pose_errors(T_true, T_prior.cpu().numpy())
        lv = float(loss)
        if math.isfinite(lv):
            acc[0] += lv * B
            acc[6] += B
        acc[1] += B
        acc[2] += float(np.sum(np.minimum(te, 1e3)))
        acc[3] += float(np.sum(ye))
        acc[4] += float(np.sum(pe))
        acc[5] += float(np.sum(py))
    return torch.tensor(acc, dtype=torch.float64)
