"""config/cmr/*.yaml: every size loads, and a variant's ``base:`` chain resolves as written."""

from pathlib import Path

import pytest
import yaml

from ltr2_cmr.cmr.config import load_cmr_config
from ltr2_cmr.cmr.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "config" / "cmr").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_shipped_cmr_config_loads_with_a_valid_train_section(path):
    name, model, train = load_cmr_config(path)
    assert name and model.image_size == (32, 675)
    TrainConfig(**train)  # the trainer's schema accepts the merged section


def test_a_variant_changes_only_what_it_names():
    _, base_model, base_train = load_cmr_config(ROOT / "config" / "cmr" / "small_fullres.yaml")
    name, model, train = load_cmr_config(ROOT / "config" / "cmr" / "small_v4.yaml")
    assert name == "small_v4"
    assert model == base_model  # v4 is small_fullres's network: the same model hash
    assert train["augment"]["tracking_fraction"] == 0.2 and base_train["augment"]["tracking_fraction"] == 0.5
    # keys of a merged mapping it does not name come from the base
    assert train["augment"]["sigma_yaw_deg"] == base_train["augment"]["sigma_yaw_deg"] == 5.0
    assert train["loss"] == base_train["loss"]
    assert train["epochs"] == 3 and base_train["epochs"] == 6


def test_the_ablation_differs_from_its_network_by_the_intensity_branch_alone():
    _, v4, _ = load_cmr_config("small_v4")
    _, ablation, _ = load_cmr_config("small_v4_no_intensity")
    assert not ablation.use_intensity
    assert ablation.model_copy(update={"use_intensity": True}) == v4


def _write(path: Path, tree: dict) -> Path:
    path.write_text(yaml.safe_dump(tree))
    return path


def test_lists_replace_and_a_relative_base_is_read_beside_the_file(tmp_path):
    _write(tmp_path / "parent.yaml", {"name": "parent", "model": {"channels": [8, 16], "depths": [2, 2],
                                                                  "heads": [1, 2], "n_scales": 2},
                                      "train": {"augment": {"sigma_t_m": 0.3, "sigma_z_m": 0.05}}})
    child = _write(tmp_path / "child.yaml", {"base": "parent", "model": {"channels": [8, 32]},
                                             "train": {"augment": {"sigma_t_m": 0.1}}})
    name, model, train = load_cmr_config(child)
    assert name == "child"  # a variant does not take its base's name
    assert model.channels == [8, 32] and model.depths == [2, 2]
    assert train["augment"] == {"sigma_t_m": 0.1, "sigma_z_m": 0.05}


def test_a_base_loop_and_a_missing_base_are_clear_errors(tmp_path):
    _write(tmp_path / "a.yaml", {"base": "b.yaml"})
    _write(tmp_path / "b.yaml", {"base": "a.yaml"})
    with pytest.raises(ValueError, match="'base' chain loops"):
        load_cmr_config(tmp_path / "a.yaml")
    _write(tmp_path / "c.yaml", {"base": "no_such_size_here"})
    with pytest.raises(FileNotFoundError, match="base config 'no_such_size_here' not found"):
        load_cmr_config(tmp_path / "c.yaml")
    _write(tmp_path / "d.yaml", {"model": [1, 2]})
    with pytest.raises(ValueError, match="'model' must be a mapping"):
        load_cmr_config(tmp_path / "d.yaml")
