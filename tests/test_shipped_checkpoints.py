"""The checkpoints shipped in models/ load safely and match the configs they claim."""

from pathlib import Path

import pytest

from ltr2_cmr.cmr.checkpoint import CheckpointError, config_hash, load_checkpoint
from ltr2_cmr.cmr.config import CMRModelConfig, load_cmr_config
from ltr2_cmr.registration import DEFAULT_CHECKPOINT, LEARNED_METHODS

ROOT = Path(__file__).resolve().parents[1]
#: each learned method's shipped checkpoint and the config it was trained from
SHIPPED = [(LEARNED_METHODS["cmr"], "small_v4.yaml"),
           (LEARNED_METHODS["cmr-no-intensity"], "small_v4_no_intensity.yaml")]


@pytest.mark.parametrize("checkpoint, config", SHIPPED)
def test_shipped_checkpoint_matches_its_config(checkpoint, config):
    path = ROOT / "models" / checkpoint
    assert path.stat().st_size < 5e6, "shipped checkpoints stay a few MB"
    _, model_cfg, _ = load_cmr_config(ROOT / "config" / "cmr" / config)
    ck = load_checkpoint(path, expected_model_config=model_cfg)  # torch.load(weights_only=True)
    assert "optimizer" not in ck and ck["history"], "a slim checkpoint with its training history"


def test_a_checkpoint_of_another_config_is_refused():
    _, other, _ = load_cmr_config(ROOT / "config" / "cmr" / "small_v4_no_intensity.yaml")
    with pytest.raises(CheckpointError, match="trained with another model config"):
        load_checkpoint(DEFAULT_CHECKPOINT, expected_model_config=other)


def test_the_default_ablation_is_the_default_network_without_intensity():
    from ltr2_cmr.registration import build_registration

    net, ablation = build_registration("cmr"), build_registration("cmr-no-intensity")
    assert net.model.cfg.use_intensity and not ablation.model.cfg.use_intensity
    assert ablation.model.cfg.model_copy(update={"use_intensity": True}) == net.model.cfg


@pytest.mark.parametrize("shipped", sorted(p.name for p in (ROOT / "models").glob("*.pt")))
def test_shipped_checkpoints_keep_their_hash_under_todays_model_config(shipped):
    """A model option added after a checkpoint shipped must not change that checkpoint's
    hash while at its default, or resuming and verifying it would refuse it."""
    ck = load_checkpoint(ROOT / "models" / shipped)
    assert config_hash(CMRModelConfig(**ck["config"]["model"])) == ck["config_hash"]
    assert load_checkpoint(ROOT / "models" / shipped, CMRModelConfig(**ck["config"]["model"]))["epoch"] == ck["epoch"]
