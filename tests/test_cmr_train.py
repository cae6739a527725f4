"""CMR training: data from a tiny simulated teach/repeat pair, batch contract, augmentation,
a short train + resume run, checkpoints, a two-process gloo DDP step and the CLI's errors.

Everything runs on a tiny network (32 x 90 images, two stages of 8 channels) to stay in a
few seconds on two shared CPU cores; the bags (15 m each) are the slowest part.
"""

from __future__ import annotations

import argparse
import json
import os
import socket

import numpy as np
import pytest
import torch
import yaml
from pydantic import ValidationError

from ltr2_cmr.cmr.checkpoint import config_hash, load_checkpoint
from ltr2_cmr.cmr.data import (
    AugmentConfig,
    CMRDataset,
    DataConfig,
    DataError,
    Source,
    build_cache,
    collate,
    discover_sources,
    pair_to_tensors,
)
from ltr2_cmr.cmr.train import TrainConfig, TrainError, train
from ltr2_core.metrics import relative_pose_error

COLS = 90
DATA = {"radar_stride": 3, "max_pairs_per_source": 16, "preprocess_overrides": {"image_cols": COLS}}
MODEL = {"image_size": [32, COLS], "channels": [8, 8], "depths": [1, 1], "heads": [1, 1], "n_scales": 2,
         "assoc_heads": 1, "k_neighbours": 4, "radar_neighbours": 4, "search_window": [3, 5]}
TRAIN = {"epochs": 1, "batch_size": 2, "num_workers": 0, "max_train_pairs": 4, "max_val_pairs": 2,
         "val_fraction": 0.25, "device": "cpu", "data": DATA}


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    from ltr2_sim.record import record

    d = tmp_path_factory.mktemp("cmr_bags")
    for phase in ("teach", "repeat"):
        record("smoke", 5, d / f"tiny_{phase}.bag", phase, 15.0, progress=False)
    return d


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cmr_cache")


@pytest.fixture(scope="module")
def cache(bags, cache_dir):
    (src,) = discover_sources([bags])
    return build_cache(src, DataConfig(**DATA), cache_dir)


def _write_config(path, model=MODEL, train_cfg=TRAIN):
    path.write_text(yaml.safe_dump({"name": "tiny", "model": model, "train": train_cfg}))
    return path


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    return _write_config(tmp_path_factory.mktemp("cmr_cfg") / "tiny.yaml")


# ----------------------------------------------------------------------------- data


def test_sources_pair_teach_and_repeat_by_prefix(tmp_path):
    for name in ("a_teach.bag", "a_repeat.bag", "b.bag", "c_teach.bag"):
        (tmp_path / name).write_bytes(b"")
    srcs = discover_sources([tmp_path])
    assert [(s.kind, s.name) for s in srcs] == [("teach_repeat", "a"), ("single", "b"), ("single", "c_teach")]
    with pytest.raises(DataError, match="no bag or directory"):
        discover_sources([tmp_path / "missing.bag"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no .bag file"):
        discover_sources([tmp_path / "empty"])


@pytest.mark.integration
def test_cache_holds_prior_independent_pairs_and_is_reused(bags, cache, cache_dir):
    m = cache.meta
    assert m["kind"] == "teach_repeat" and m["pairs"] == 16 and m["image_shape"] == [32, COLS]
    a = cache.arrays
    assert a["lidar_xyz"].dtype == np.float16 and a["radar_xyz"].dtype == np.float32
    # teach LiDAR nearest ahead within 3 m: the radar is ahead of the LiDAR, facing the same way
    T = np.asarray(a["T_true"])
    assert np.all(np.linalg.norm(T[:, :2, 3], axis=1) < 3.0 + 0.5) and np.all(T[:, 0, 0] > 0.5)
    again = build_cache(discover_sources([bags])[0], DataConfig(**DATA), cache_dir)
    assert again.path == cache.path  # same key: no rebuild
    other = build_cache(discover_sources([bags])[0], DataConfig(**{**DATA, "max_pairs_per_source": 4}), cache_dir)
    assert other.path != cache.path and len(other) == 4


@pytest.mark.integration
def test_batch_follows_the_model_contract(cache):
    ds = CMRDataset([cache], AugmentConfig())
    samples = [ds[i] for i in range(3)]
    batch = collate(samples)
    B, H, W = 3, 32, COLS
    M = max(s["radar_points"].shape[0] for s in samples)
    expect = {"lidar_geometry": ((B, 3, H, W), torch.float32), "lidar_intensity": ((B, 1, H, W), torch.float32),
              "lidar_mask": ((B, 1, H, W), torch.bool), "radar_geometry": ((B, 3, H, W), torch.float32),
              "radar_intensity": ((B, 1, H, W), torch.float32), "radar_mask": ((B, 1, H, W), torch.bool),
              "radar_doppler": ((B, 1, H, W), torch.float32), "radar_points": ((B, M, 3), torch.float32),
              "radar_point_values": ((B, M), torch.float32), "radar_point_valid": ((B, M), torch.bool),
              "T_prior": ((B, 4, 4), torch.float32), "T_delta": ((B, 4, 4), torch.float32)}
    for key, (shape, dtype) in expect.items():
        assert tuple(batch[key].shape) == shape and batch[key].dtype == dtype, key
    for b, s in enumerate(samples):
        n = s["radar_points"].shape[0]
        assert batch["radar_point_valid"][b, :n].all() and not batch["radar_point_valid"][b, n:].any()
    assert batch["lidar_mask"].sum() > 500 and batch["radar_mask"].sum() > 50
    T_true = batch["T_delta"].double() @ batch["T_prior"].double()
    assert torch.allclose(T_true, batch["T_true"].double(), atol=1e-4)


@pytest.mark.integration
def test_radar_side_equals_preprocess_pair_with_the_same_prior(bags, cache):
    from ltr2_cmr import bagio
    from ltr2_cmr.preprocess import preprocess_pair
    from ltr2_sim.config import load_sim_config

    ds = CMRDataset([cache], AugmentConfig(), train=False)
    sample = ds[5]
    li, ri, T_true = cache.pair(5)
    sensors = load_sim_config()
    radar = bagio.radar_at(bags / "tiny_repeat.bag", sensors.radar, int(cache.arrays["radar_msg"][ri]))
    lidar = bagio.lidar_at(bags / "tiny_teach.bag", sensors.lidar, int(cache.arrays["lidar_msg"][li]))
    pair = preprocess_pair(lidar, radar, sample["T_prior"].double().numpy(), ds.preprocess)
    ref = pair_to_tensors(pair, T_true)
    for key in ("radar_geometry", "radar_intensity", "radar_mask", "radar_doppler", "radar_points",
                "radar_point_values", "T_delta"):
        assert ref[key].shape == sample[key].shape, key
        assert torch.allclose(ref[key].float(), sample[key].float(), atol=1e-4), key


@pytest.mark.integration
def test_priors_are_fresh_per_epoch_for_training_and_fixed_for_validation(cache):
    aug = AugmentConfig(sigma_t_m=0.25, sigma_yaw_deg=5.0, max_yaw_deg=12.0)
    tr = CMRDataset([cache], aug, train=True, seed=3)
    va = CMRDataset([cache], aug, train=False, seed=3)
    tr.set_epoch(0)
    p0, p0b = tr[2]["T_prior"], tr[2]["T_prior"]
    tr.set_epoch(1)
    p1 = tr[2]["T_prior"]
    assert torch.equal(p0, p0b) and not torch.allclose(p0, p1)
    v0 = va[2]["T_prior"]
    va.set_epoch(7)
    assert torch.equal(v0, va[2]["T_prior"])
    errs = []
    for e in range(30):
        tr.set_epoch(e)
        s = tr[e % len(tr)]
        errs.append(relative_pose_error(s["T_true"].double().numpy(), s["T_prior"].double().numpy()))
    errs = np.asarray(errs)
    assert errs[:, 1].max() <= 12.0 + 1e-6 and errs[:, 0].mean() > 0.1 and errs[:, 1].mean() > 1.0


@pytest.mark.integration
def test_tracking_fraction_draws_tracking_sized_training_priors_only(cache):
    """``augment.tracking_fraction``: that share of the training priors has the tracking sigmas
    (the closed loop's regime); validation priors keep the nominal ones."""
    aug = AugmentConfig(sigma_t_m=0.25, sigma_yaw_deg=5.0, tracking_fraction=0.5, tracking_sigma_t_m=0.02,
                        tracking_sigma_yaw_deg=0.2)
    tr = CMRDataset([cache], aug, train=True, seed=3)
    errs = []
    for e in range(60):
        tr.set_epoch(e)
        s = tr[e % len(tr)]
        errs.append(relative_pose_error(s["T_true"].double().numpy(), s["T_prior"].double().numpy()))
    t_err = np.asarray(errs)[:, 0]
    small = t_err < 0.1  # 0.02 m per axis: well under 0.1 m; 0.25 m per axis: rarely
    assert 0.3 < small.mean() < 0.7 and np.median(t_err[~small]) > 0.2
    va = CMRDataset([cache], aug, train=False, seed=3)
    v_err = [relative_pose_error(va[i]["T_true"].double().numpy(), va[i]["T_prior"].double().numpy())[0]
             for i in range(len(va))]
    plain = CMRDataset([cache], aug.model_copy(update={"tracking_fraction": 0.0}), train=False, seed=3)
    assert all(torch.equal(va[i]["T_prior"], plain[i]["T_prior"]) for i in range(len(va)))
    assert np.mean(v_err) > 0.15


@pytest.mark.integration
def test_single_bag_pairs_by_time_with_odometry(bags, cache_dir):
    cfg = DataConfig(**{**DATA, "max_pairs_per_source": 6, "radar_per_lidar": 2})
    c = build_cache(Source("single", (bags / "tiny_repeat.bag",)), cfg, cache_dir)
    assert c.meta["kind"] == "single" and len(c) == 6
    T = np.asarray(c.arrays["T_true"])
    T_ext = np.asarray(c.arrays["T_crop"])  # the mount: same-time pairs barely differ from it
    for Ti in T:
        t_err, yaw_err = relative_pose_error(T_ext, Ti)
        assert t_err < 0.3 and yaw_err < 3.0
    with pytest.raises(DataError, match="lacks topic"):
        build_cache(Source("single", (bags / "tiny_repeat.bag",)), DataConfig(**{**DATA, "odom_topic": "/nope"}),
                    cache_dir)


@pytest.mark.integration
def test_single_bag_poses_from_lidar_odometry_agree_with_ground_truth(bags, cache_dir):
    """``single_poses: kiss-icp``: a robot bag without a usable odometry topic gets its relative
    poses from LiDAR odometry over its own LiDAR stream. On the same pairs they agree with the
    ground-truth topic's to centimetres, where no motion at all would be off by the robot's
    motion between the paired stamps (median ~4 cm here). The points 0.4 m below the LiDAR are
    dropped: on the simulator's smooth ground kiss-icp otherwise stalls (1.4 of 14.7 m here;
    docs/measured.md, teach odometry drift)."""
    base = {**DATA, "radar_per_lidar": 2}
    truth = build_cache(Source("single", (bags / "tiny_teach.bag",)), DataConfig(**base), cache_dir)
    kiss_cfg = DataConfig(**base, single_poses="kiss-icp", odom_topic="/not_in_the_bag",
                          lidar_odometry={"min_height_m": -0.4})
    kiss = build_cache(Source("single", (bags / "tiny_teach.bag",)), kiss_cfg, cache_dir)
    assert kiss.path != truth.path and kiss.meta["data"]["single_poses"] == "kiss-icp"
    for name in ("pair_lidar", "pair_radar"):
        np.testing.assert_array_equal(kiss.arrays[name], truth.arrays[name])
    T_ext = np.asarray(truth.arrays["T_crop"])
    motion = [relative_pose_error(T_ext, T)[0] for T in np.asarray(truth.arrays["T_true"])]
    err = np.array([relative_pose_error(a, b) for a, b in zip(truth.arrays["T_true"], kiss.arrays["T_true"],
                                                              strict=True)])
    assert np.median(motion) > 0.02  # the check below could not pass by ignoring the motion
    assert np.median(err[:, 0]) < 0.012 and err[:, 0].max() < 0.06 and err[:, 1].max() < 0.5


def test_lidar_odometry_settings_default_to_the_teachs_and_an_unknown_pose_source_is_refused():
    from ltr2_cmr.cmr.data import LidarOdometrySettings
    from ltr2_cmr.odometry import TeachOdometryConfig

    teach = TeachOdometryConfig().model_dump()
    assert {k: teach[k] for k in LidarOdometrySettings.model_fields} == LidarOdometrySettings().model_dump()
    with pytest.raises(ValidationError):
        DataConfig(single_poses="wheels")


@pytest.mark.integration
def test_lost_lidar_odometry_is_refused_with_its_reason(bags, cache_dir):
    cfg = DataConfig(**DATA, single_poses="kiss-icp", lidar_odometry={"max_frame_translation_m": 1e-4})
    with pytest.raises(DataError, match=r"tiny_teach: LiDAR odometry \(kiss-icp\) failed: .*track lost"):
        build_cache(Source("single", (bags / "tiny_teach.bag",)), cfg, cache_dir)


# ----------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def short_run(bags, cache, cache_dir, tiny_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("cmr_run")
    first = train(tiny_config, [bags], out, cache_dir=cache_dir, progress=False)
    return out, first


@pytest.mark.integration
def test_short_run_writes_its_outputs(short_run, tiny_config):
    out, first = short_run
    for name in ("last.pt", "best.pt", "history.json", "curves.png", "train.log", "config.json"):
        assert (out / name).is_file(), name
    hist = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1] and hist[0]["val_pairs"] == 2
    assert np.isfinite(hist[0]["train_loss"]) and np.isfinite(hist[0]["val_rte_m"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["model"]["channels"] == [8, 8] and cfg["train"]["batch_size"] == 2 and cfg["pairs"]["train"] == 4


@pytest.mark.integration
def test_resume_continues_from_the_saved_epoch(short_run, bags, cache_dir, tiny_config):
    out, _ = short_run
    before = load_checkpoint(out / "last.pt")
    res = train(tiny_config, [bags], out, resume=True, epochs=2, cache_dir=cache_dir, progress=False)
    hist = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2] and res["epoch"] == 2
    after = load_checkpoint(out / "last.pt")
    assert after["epoch"] == 1 and before["epoch"] == 0
    assert after["scheduler"]["step"] == 2 * before["scheduler"]["step"] > 0
    assert "loss.s_q" not in after["model"] and set(after["loss"]) >= {"s_q", "s_t"}


@pytest.mark.integration
def test_stop_after_epoch_keeps_the_schedule_and_resumes(bags, cache_dir, tiny_config, tmp_path):
    """A run stopped early with ``train.stop_after_epoch`` is the first epochs of the full
    schedule (its lr has not decayed to lr_min), and ``--resume`` finishes that schedule."""
    res = train(tiny_config, [bags], tmp_path, epochs=3, cache_dir=cache_dir, progress=False,
                overrides={"train.stop_after_epoch": 1})
    hist = json.loads((tmp_path / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1] and res["epoch"] == 1
    ck = load_checkpoint(tmp_path / "last.pt")
    lr0, lr_min = ck["scheduler"]["lr0"], ck["scheduler"]["lr_min"]
    assert lr_min < hist[0]["lr"] < lr0  # one third of the way down a 3-epoch decay, not at its end
    assert "stopping after epoch 1 of a 3-epoch schedule" in (tmp_path / "train.log").read_text()
    train(tiny_config, [bags], tmp_path, resume=True, epochs=3, cache_dir=cache_dir, progress=False)
    hist = json.loads((tmp_path / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2, 3] and hist[-1]["lr"] == pytest.approx(lr_min, rel=0.05)


@pytest.mark.integration
def test_checkpoint_round_trips_with_weights_only_and_refuses_another_config(short_run, bags, cache_dir,
                                                                             tmp_path):
    from ltr2_cmr.cmr.config import CMRModelConfig

    out, _ = short_run
    ck = torch.load(out / "best.pt", map_location="cpu", weights_only=True)
    model_cfg = CMRModelConfig(**MODEL)
    assert ck["config_hash"] == config_hash(model_cfg) and ck["config"]["name"] == "tiny"
    assert load_checkpoint(out / "best.pt", model_cfg)["epoch"] == ck["epoch"]
    other = CMRModelConfig(**{**MODEL, "channels": [8, 16]})
    with pytest.raises(TrainError, match="another model config") as exc:
        load_checkpoint(out / "best.pt", other)
    assert "\n" not in str(exc.value)
    other_cfg = _write_config(tmp_path / "other.yaml", {**MODEL, "channels": [8, 16]})
    with pytest.raises(TrainError, match="another model config"):
        train(other_cfg, [bags], out, resume=True, cache_dir=cache_dir, progress=False)


@pytest.mark.integration
def test_init_from_starts_from_a_checkpoints_weights_and_refuses_other_shapes(short_run, bags, cache_dir,
                                                                               tiny_config, tmp_path):
    """``train.init_from``: a new run (fresh optimiser and schedule) starts from a trained
    network's weights and loss scales; weights of another shape are refused in one line."""
    out, _ = short_run
    init = load_checkpoint(out / "best.pt")
    res = train(tiny_config, [bags], tmp_path / "ft", cache_dir=cache_dir, progress=False,
                overrides={"train.init_from": str(out / "best.pt"), "train.lr": 1e-12, "train.lr_min": 1e-13})
    assert "initialised from" in (tmp_path / "ft" / "train.log").read_text()
    for k, v in res["model"].state_dict().items():  # lr 1e-12: one epoch leaves the init in place
        assert torch.allclose(v, init["model"][k], atol=1e-6), k
    assert float(res["loss"].s_q.detach()) == pytest.approx(float(init["loss"]["s_q"]), abs=1e-6)
    other_cfg = _write_config(tmp_path / "other.yaml", {**MODEL, "channels": [8, 16]})
    with pytest.raises(TrainError, match="do not fit this model config") as exc:
        train(other_cfg, [bags], tmp_path / "bad", cache_dir=cache_dir, progress=False,
              overrides={"train.init_from": str(out / "best.pt")})
    assert "\n" not in str(exc.value)


@pytest.mark.integration
def test_init_from_fills_extra_refinement_levels_with_the_finest_level(short_run, bags, cache_dir, tmp_path):
    """A network with ``extra_refinements`` fine-tuned from one without: the shared tensors are
    the checkpoint's, and each extra level starts as a copy of its finest level."""
    out, _ = short_run
    init = load_checkpoint(out / "best.pt")
    cfg = _write_config(tmp_path / "extra.yaml", {**MODEL, "extra_refinements": 1},
                        {**TRAIN, "loss": {"level_weights": [1.6, 0.8, 0.2]}})
    res = train(cfg, [bags], tmp_path / "ft", cache_dir=cache_dir, progress=False,
                overrides={"train.init_from": str(out / "best.pt"), "train.lr": 1e-12, "train.lr_min": 1e-13})
    state = res["model"].state_dict()
    finest = {k[len("levels.1."):]: v for k, v in init["model"].items() if k.startswith("levels.1.")}
    assert finest and all(torch.allclose(state["levels.2." + k], v, atol=1e-6) for k, v in finest.items())
    assert all(torch.allclose(state[k], v, atol=1e-6) for k, v in init["model"].items())


@pytest.mark.integration
def test_trainable_fits_only_the_named_levels_and_refuses_a_prefix_that_names_nothing(short_run, bags,
                                                                                    cache_dir, tmp_path):
    """``train.trainable``: an extra level fitted onto a trained network moves only its own
    weights; a prefix that names no parameter is refused in one line."""
    out, _ = short_run
    init = load_checkpoint(out / "best.pt")
    cfg = _write_config(tmp_path / "extra.yaml", {**MODEL, "extra_refinements": 1},
                        {**TRAIN, "loss": {"level_weights": [1.6, 0.8, 0.2]}})
    res = train(cfg, [bags], tmp_path / "ft", cache_dir=cache_dir, progress=False,
                overrides={"train.init_from": str(out / "best.pt"), "train.lr": 1e-2,
                           "train.trainable": ["levels.2."]})
    state = res["model"].state_dict()
    assert all(torch.equal(state[k], v) for k, v in init["model"].items())  # frozen: bit for bit
    copied_from = {k: init["model"]["levels.1." + k[len("levels.2."):]] for k in state if k.startswith("levels.2.")}
    moved = [k for k, v in copied_from.items() if not torch.equal(state[k], v)]
    assert moved  # the new level trained
    assert "training" in (tmp_path / "ft" / "train.log").read_text()
    with pytest.raises(TrainError, match="names no parameter") as exc:
        train(cfg, [bags], tmp_path / "bad", cache_dir=cache_dir, progress=False,
              overrides={"train.init_from": str(out / "best.pt"), "train.trainable": ["level.2."]})
    assert "\n" not in str(exc.value)
    with pytest.raises(ValidationError, match="an empty list would freeze the whole network"):
        TrainConfig(trainable=[])


@pytest.mark.integration
def test_extend_checkpoint_applies_the_finest_level_again_with_its_own_hash(short_run, cache, tmp_path):
    """``extend_checkpoint``: a loadable checkpoint (strict, weights_only) whose first levels
    give the source network's poses, with its own config hash and what it came from."""
    from ltr2_cmr.cmr.checkpoint import load_model
    from ltr2_cmr.cmr.export import extend_checkpoint

    out, _ = short_run
    dst = extend_checkpoint(out / "best.pt", tmp_path / "x2.pt", 2)
    base, base_ck = load_model(out / "best.pt")
    more, ck = load_model(dst)
    assert len(more.levels) == len(base.levels) + 2 and ck["config"]["model"]["extra_refinements"] == 2
    assert ck["config_hash"] != base_ck["config_hash"]
    assert ck["derived_from"]["config_hash"] == base_ck["config_hash"]
    batch = collate([CMRDataset([cache], AugmentConfig())[i] for i in range(2)])
    with torch.no_grad():
        a, b = base(batch).poses, more(batch).poses
    for (qa, ta), (qb, tb) in zip(a, b[:len(a)], strict=True):
        assert torch.allclose(qa, qb, atol=1e-5) and torch.allclose(ta, tb, atol=1e-5)
    with pytest.raises(ValueError, match="already has 2"):
        extend_checkpoint(dst, tmp_path / "again.pt", 2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, cfg_path, bags, out, cache_dir):
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank)})
    torch.set_num_threads(1)
    res = train(cfg_path, [bags], out, cache_dir=cache_dir, progress=False, overrides={"train.batch_size": 4})
    torch.save({k: v.detach().clone() for k, v in res["model"].state_dict().items()}
               | {"loss." + k: v.detach().clone() for k, v in res["loss"].state_dict().items()},
               os.path.join(out, f"rank{rank}.params"))


@pytest.mark.integration
def test_two_process_gloo_ddp_step_keeps_ranks_identical(bags, cache, cache_dir, tiny_config, tmp_path):
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tiny_config), str(bags), str(tmp_path), str(cache_dir)),
             nprocs=2, join=True)
    p0 = torch.load(tmp_path / "rank0.params", weights_only=True)
    p1 = torch.load(tmp_path / "rank1.params", weights_only=True)
    assert p0.keys() == p1.keys()
    for k in p0:
        assert torch.equal(p0[k], p1[k]), k
    ck = load_checkpoint(tmp_path / "last.pt")
    assert ck["scheduler"]["step"] == 1  # 4 pairs, global batch 4: one step
    assert abs(float(p0["loss.s_q"]) - (-2.5)) > 0  # the step moved the loss's scales too
    assert json.loads((tmp_path / "config.json").read_text())["world_size"] == 2


# ----------------------------------------------------------------------------- CLI


def _cli(argv):
    from ltr2_ros.cli_train import add_train_parser

    parser = argparse.ArgumentParser(prog="ltr2")
    add_train_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.mark.integration
def test_cli_reports_bad_input_in_one_line(tmp_path, bags, tiny_config, cache_dir):
    from ltr2_ros.cli_tools import ToolError

    with pytest.raises(ToolError, match="no bag or directory"):
        _cli(["train", "--config", str(tiny_config), "--data", str(tmp_path / "none.bag"), "--out", str(tmp_path)])
    with pytest.raises(ToolError, match="lacks topic"):
        _cli(["train", "--config", str(tiny_config), "--data", str(bags / "tiny_repeat.bag"), "--out",
              str(tmp_path / "o"), "--cache", str(cache_dir), "--set", "train.data.odom_topic=/nope", "--quiet"])
    with pytest.raises(ToolError, match="invalid train config"):
        _cli(["train", "--config", str(tiny_config), "--data", str(bags), "--out", str(tmp_path / "o2"),
              "--set", "train.no_such_key=1", "--quiet"])
    with pytest.raises(ToolError, match="nothing to resume"):
        _cli(["train", "--config", str(tiny_config), "--data", str(bags), "--out", str(tmp_path / "o3"),
              "--resume", "--quiet"])
