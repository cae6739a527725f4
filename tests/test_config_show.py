"""``ltr2 config show`` and :func:`ltr2_core.config.load_section`: the effective config is the
models' defaults, then ``config/ltr2.yaml``, then the overrides, the same for every section."""

from __future__ import annotations

import pytest
import yaml

from ltr2_core.config import load_section
from ltr2_ros.cli import main
from ltr2_ros.cli_config import SECTIONS, section_model


def show(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Run ``ltr2 config show ARGV`` in this process: (exit status, stdout, stderr)."""
    try:
        rc = main(["config", "show", *argv])
    except SystemExit as exc:  # argparse's usage errors
        rc = int(exc.code or 0)
    out, err = capsys.readouterr()
    return rc, out, err


def test_show_prints_every_section_as_its_loader_reads_it(capsys):
    rc, out, _ = show(capsys)
    assert rc == 0
    tree = yaml.safe_load(out)
    assert list(tree) == list(SECTIONS)
    for name in SECTIONS:
        assert tree[name] == load_section(name, section_model(name)).model_dump(mode="json"), name


def test_the_section_loaders_are_load_section():
    from ltr2_cmr.doppler import load_doppler_config
    from ltr2_cmr.finetune.config import load_finetune_config
    from ltr2_cmr.preprocess import load_preprocess_config
    from ltr2_cmr.registration.base import load_registration_config
    from ltr2_ros.repeat_config import load_repeat_config
    from ltr2_ros.teach import load_teach_config

    loaders = {"doppler": load_doppler_config, "preprocess": load_preprocess_config,
               "registration": load_registration_config, "teach": load_teach_config,
               "repeat": load_repeat_config, "finetune": load_finetune_config}
    assert set(loaders) == set(SECTIONS)
    for name, load in loaders.items():
        assert load() == load_section(name, section_model(name)), name


def test_show_one_section_with_overrides_relative_or_prefixed(capsys):
    rc, out, _ = show(capsys, "--section", "registration", "--set", "voxel_m=0.2",
                      "--set", "registration.adpgicp.range_sigma_m=0.3")
    assert rc == 0
    tree = yaml.safe_load(out)
    assert list(tree) == ["registration"]
    assert tree["registration"]["voxel_m"] == 0.2
    assert tree["registration"]["adpgicp"]["range_sigma_m"] == 0.3
    # the same override without --section needs the section's name
    rc, out, _ = show(capsys, "--set", "repeat.tracking.speed_mps=1.0")
    assert rc == 0 and yaml.safe_load(out)["repeat"]["tracking"]["speed_mps"] == 1.0


def test_show_reads_another_config_file(capsys, tmp_path):
    (tmp_path / "ltr2.yaml").write_text("doppler:\n  max_iterations: 7\n")
    for path in (tmp_path, tmp_path / "ltr2.yaml"):
        rc, out, _ = show(capsys, "--section", "doppler", "--config", str(path))
        assert rc == 0 and yaml.safe_load(out)["doppler"]["max_iterations"] == 7
    # what the file leaves out is the model's default
    rc, out, _ = show(capsys, "--section", "teach", "--config", str(tmp_path))
    assert rc == 0 and yaml.safe_load(out)["teach"] == section_model("teach")().model_dump(mode="json")


@pytest.mark.parametrize(("argv", "needle"), [
    (("--set", "bogus.x=1"), "--set bogus.x=1: unknown section 'bogus'"),
    (("--section", "teach", "--set", "odometry.nope=1"), "--set odometry.nope=1: unknown key"),
    (("--section", "teach", "--set", "odometry.voxel_size_m=-0.5"), "--set odometry.voxel_size_m=-0.5: must be > 0"),
])
def test_show_refuses_in_one_line(capsys, argv, needle):
    rc, out, err = show(capsys, *argv)
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ltr2: error: ") and needle in lines[0], err


#: sections of config/ltr2.yaml that hold only what differs from their model's defaults (all)
MINIMAL_SECTIONS = tuple(SECTIONS)


def _same_as_default(written: dict, default: dict, prefix: str = "") -> list[str]:
    """Dotted keys of ``written`` whose value equals ``default``'s (both JSON-like trees)."""
    same = []
    for key, value in written.items():
        assert key in default, f"{prefix}{key} is no field of the model"
        if isinstance(value, dict) and value and isinstance(default[key], dict):
            same += _same_as_default(value, default[key], f"{prefix}{key}.")
        elif value == default[key]:
            same.append(f"{prefix}{key}")
    return same


@pytest.mark.parametrize("name", MINIMAL_SECTIONS)
def test_config_file_writes_no_default_twice(name):
    from ltr2_core.config import default_config_dir

    written = yaml.safe_load((default_config_dir() / "ltr2.yaml").read_text()).get(name) or {}
    default = yaml.safe_load(yaml.safe_dump(section_model(name)().model_dump(mode="json")))
    assert _same_as_default(written, default) == [], f"{name}: these equal the model's default"


def test_load_section_overrides_the_full_tree_and_refuses_unknown_keys(tmp_path):
    from pydantic import ValidationError

    from ltr2_cmr.registration.base import RegistrationConfig

    (tmp_path / "ltr2.yaml").write_text("registration:\n  voxel_m: 0.5\n")
    cfg = load_section("registration", RegistrationConfig, tmp_path,
                       {"registration.max_iterations": 7, "ndt.resolution_m": 2.0})
    assert (cfg.voxel_m, cfg.max_iterations, cfg.ndt.resolution_m) == (0.5, 7, 2.0)
    assert load_section("registration", RegistrationConfig, tmp_path / "ltr2.yaml").voxel_m == 0.5
    with pytest.raises(KeyError, match="unknown config key 'registration.ndt.nope'"):
        load_section("registration", RegistrationConfig, tmp_path, {"ndt.nope": 1})
    with pytest.raises(KeyError):  # a leaf is no section
        load_section("registration", RegistrationConfig, tmp_path, {"voxel_m.x": 1})
    with pytest.raises(ValidationError):
        load_section("registration", RegistrationConfig, tmp_path, {"voxel_m": -1.0})
    (tmp_path / "ltr2.yaml").write_text("other: {}\n")
    assert load_section("registration", RegistrationConfig, tmp_path) == RegistrationConfig()


def test_show_blames_a_refused_file_value_on_the_file(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("teach:\n  stage1_confirm: 0\n")
    rc, out, err = show(capsys, "--config", str(bad), "--section", "teach")
    assert rc == 2 and out == ""
    assert err.strip() == f"ltr2: error: config {bad}: teach.stage1_confirm = 0: must be >= 1"


def test_the_effective_config_file_is_current(capsys):
    """config/ltr2_effective.yaml lists every parameter (the paper's included) as `ltr2 config show`
    prints it, so they are read in config/ without reading the models; a stale copy fails here."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "config" / "ltr2_effective.yaml"
    body = "".join(line for line in path.read_text().splitlines(keepends=True) if not line.startswith("#"))
    assert main(["config", "show"]) == 0
    assert body.strip() == capsys.readouterr().out.strip()
