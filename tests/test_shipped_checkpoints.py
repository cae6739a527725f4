"""The checkpoints shipped in models/ load safely and match the configs they claim."""

from pathlib import Path

import pytest
import torch

from ltr2_cmr.cmr.config import CMRModelConfig, load_cmr_config
from ltr2_cmr.cmr.train import TrainError, config_hash, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = [("cmr_small.pt", "small.yaml"), ("cmr_small_no_intensity.pt", "small_no_intensity.yaml"),
           ("cmr_small_fullres.pt", "small_fullres.yaml"), ("cmr_small_v4.pt", "small_v4.yaml"),
           ("cmr_small_v4_no_intensity.pt", "small_v4_no_intensity.yaml"), ("cmr_small_v5.pt", "small_v5.yaml"),
           ("cmr_small_v5_no_intensity.pt", "small_v5_no_intensity.yaml")]


@pytest.mark.parametrize("checkpoint, config", SHIPPED)
def test_shipped_checkpoint_matches_its_config(checkpoint, config):
    path = ROOT / "models" / checkpoint
    assert path.stat().st_size < 5e6, "shipped checkpoints stay a few MB"
    _, model_cfg, _ = load_cmr_config(ROOT / "config" / "cmr" / config)
    ck = load_checkpoint(path, expected_model_config=model_cfg)  # torch.load(weights_only=True)
    assert "optimizer" not in ck and ck["history"], "a slim checkpoint with its training history"


def test_a_checkpoint_of_another_config_is_refused():
    _, other, _ = load_cmr_config(ROOT / "config" / "cmr" / "small_no_intensity.yaml")
    with pytest.raises(TrainError, match="trained with another model config"):
        load_checkpoint(ROOT / "models" / "cmr_small.pt", expected_model_config=other)


def test_the_default_ablation_is_the_default_network_without_intensity():
    from ltr2_cmr.registration import build_registration

    net, ablation = build_registration("cmr"), build_registration("cmr-no-intensity")
    assert net.model.cfg.use_intensity and not ablation.model.cfg.use_intensity
    assert ablation.model.cfg.model_copy(update={"use_intensity": True}) == net.model.cfg


def test_v5_is_v4_with_its_own_levels_unchanged():
    """v5 trained only its three extra levels (``train.trainable``): every other tensor is v4's,
    bit for bit, so its first four levels give v4's poses."""
    for v5, v4 in (("cmr_small_v5.pt", "cmr_small_v4.pt"),
                   ("cmr_small_v5_no_intensity.pt", "cmr_small_v4_no_intensity.pt")):
        new, old = load_checkpoint(ROOT / "models" / v5)["model"], load_checkpoint(ROOT / "models" / v4)["model"]
        assert set(new) - set(old) == {k for k in new if k.split(".")[:2] in (["levels", "4"], ["levels", "5"],
                                                                             ["levels", "6"])}
        assert all(torch.equal(new[k], v) for k, v in old.items()), v5


@pytest.mark.parametrize("shipped", sorted(p.name for p in (ROOT / "models").glob("*.pt")))
def test_shipped_checkpoints_keep_their_hash_under_todays_model_config(shipped):
    """A model option added after a checkpoint shipped must not change that checkpoint's
    hash while at its default, or resuming and verifying it would refuse it."""
    ck = load_checkpoint(ROOT / "models" / shipped)
    assert config_hash(CMRModelConfig(**ck["config"]["model"])) == ck["config_hash"]
    assert load_checkpoint(ROOT / "models" / shipped, CMRModelConfig(**ck["config"]["model"]))["epoch"] == ck["epoch"]
