"""The fine-tuning phase (paper Sec. III-E, Alg. 2): analytic checks of the drift, windows,
classifier, decision rule, sample ratio and losses; and, on a short simulated route with a
recorded run, the library, the fine-tune's gradients, the gate, rollback and bad input."""

from __future__ import annotations

import json
import shutil
import sqlite3

import numpy as np
import pytest
import torch

from ltr2_cmr.finetune import FinetuneError
from ltr2_cmr.finetune.config import FinetuneConfig, load_finetune_config
from ltr2_cmr.finetune.drift import (
    TeachPath2D,
    Window,
    classifier_margin,
    covered_length,
    decide,
    evaluate_frames,
    frame_drift,
    select_samples,
    sliding_windows,
)
from ltr2_cmr.finetune.losses import anchor_loss, geometric_loss, ssim_loss
from ltr2_cmr.registration import LEARNED_METHODS
from ltr2_core.se3 import from_xyz_yaw, invert
from ltr2_gtsam.route_db import Route, RouteWriter, RunRecorder

# ------------------------------------------------------------------------------ analytic


def _straight_path(length: float = 100.0, step: float = 0.1) -> np.ndarray:
    x = np.arange(0.0, length + 1e-9, step)
    return np.stack([from_xyz_yaw(xi, 0.0, 0.0, 0.0) for xi in x])


def test_eq13_drift_is_the_known_offset():
    """Nodes on a straight teach path, registrations that put the radar 0.3 m to the left:
    T_route_r = T_route_l T_l_r, brought to the base, is 0.3 m off the path."""
    teach = _straight_path()
    path = TeachPath2D.from_poses(teach)
    T_bl = from_xyz_yaw(0.1, 0.0, 0.5, 0.0)
    T_br = from_xyz_yaw(0.4, 0.0, 0.3, 0.0)
    nodes = np.stack([teach[i] @ T_bl for i in range(0, 1001, 50)])  # T_route_lidar
    reg = np.repeat(np.arange(len(nodes) - 1), 5)
    offset = from_xyz_yaw(0.0, 0.3, 0.0, 0.0)
    # true base poses between the nodes, 0.3 m to the left; what the registration says of them
    s_true = np.array([5.0 * n + k for n in range(len(nodes) - 1) for k in range(5)])
    T_l_r = np.stack([invert(nodes[n]) @ from_xyz_yaw(s, 0, 0, 0) @ offset @ T_br
                      for n, s in zip(reg, s_true, strict=True)])
    d, s, _ = frame_drift(nodes, reg, T_l_r, T_br, path)
    np.testing.assert_allclose(d, 0.3, atol=1e-9)
    np.testing.assert_allclose(s, s_true, atol=1e-9)


def test_projection_onto_the_polyline_between_samples():
    path = TeachPath2D.from_poses(np.stack([from_xyz_yaw(x, 0, 0, 0) for x in (0.0, 10.0, 20.0)]))
    d, s = path.project(np.array([[5.0, 2.0], [15.0, -1.0], [-3.0, 4.0]]))
    np.testing.assert_allclose(d, [2.0, 1.0, 5.0])  # the last one beyond the start: to the first vertex
    np.testing.assert_allclose(s, [5.0, 15.0, 0.0])


def test_window_statistics():
    cfg = FinetuneConfig(window_m=10.0, stride_m=5.0, min_window_frames=3)
    s = np.arange(0.0, 30.0, 0.5)
    drift = np.where(s < 10.0, 0.1, 0.5)
    drift[(s >= 10) & (s < 20)] = np.tile([0.4, 0.6], 10)
    w = sliding_windows(s, drift, 30.0, cfg)
    assert [x.start_m for x in w] == [0.0, 5.0, 10.0, 15.0, 20.0]
    assert w[0].mu == pytest.approx(0.1) and w[0].sigma == pytest.approx(0.0) and w[0].frames == 20
    assert w[2].mu == pytest.approx(0.5) and w[2].sigma == pytest.approx(0.1)
    assert w[1].mu == pytest.approx((10 * 0.1 + 10 * 0.5) / 20)
    sparse = sliding_windows(np.array([1.0, 2.0]), np.array([0.1, 0.1]), 30.0, cfg)
    assert sparse[0].label == "empty"


def test_classifier_sign_and_boundary():
    cfg = FinetuneConfig()  # a = 0.3, b = 0.245
    # on the line mu = a sigma + b the margin is 0; above it a window is negative
    assert classifier_margin(0.3 * 0.2 + 0.245, 0.2, cfg) == pytest.approx(0.0)
    assert classifier_margin(0.40, 0.1, cfg) > 0 > classifier_margin(0.20, 0.1, cfg)
    # the paper's printed form flips it: only a large sigma is negative
    paper = FinetuneConfig(classifier="paper")
    assert classifier_margin(0.40, 0.1, paper) < 0
    assert classifier_margin(0.05, 1.0, paper) > 0
    w = sliding_windows(np.linspace(0, 9.9, 50), np.full(50, 0.5), 10.0, cfg)
    assert w[0].label == "negative"
    w = sliding_windows(np.linspace(0, 9.9, 50), np.full(50, 0.05), 10.0, cfg)
    assert w[0].label == "positive"
    w = sliding_windows(np.linspace(0, 9.9, 50), np.full(50, 0.2), 10.0, cfg)
    assert w[0].label == "neutral"  # below the line, within the positive margin


def _win(start: float, mu: float, label: str, length: float = 10.0) -> Window:
    return Window(start, start + length, 50, mu, 0.05, label, 0.0)


def test_decision_rule_both_branches():
    cfg = FinetuneConfig(tau_mu_m=0.25, min_negative_length_m=40.0)
    assert not decide([_win(0, 0.1, "positive")], cfg).fire
    by_mu = decide([_win(0, 0.3, "negative"), _win(10, 0.1, "positive")], cfg)
    assert by_mu.fire and "tau_mu" in by_mu.reason
    # below tau_mu, but overlapping negative windows covering 45 m > L_min (counted once)
    long = [_win(5.0 * k, 0.2, "negative") for k in range(8)]
    assert covered_length([(w.start_m, w.end_m) for w in long]) == pytest.approx(45.0)
    by_len = decide(long, cfg)
    assert by_len.fire and "L_min" in by_len.reason
    short = decide(long[:3], cfg)
    assert not short.fire and short.negative_length_m == pytest.approx(20.0)


def test_positive_to_negative_ratio_is_kept():
    cfg = FinetuneConfig(positive_ratio=3.0)
    s = np.arange(0.0, 100.0, 0.1)
    windows = [_win(0.0, 0.5, "negative"), _win(20.0, 0.05, "positive", 80.0)]
    sel = select_samples(s, np.ones(len(s), bool), np.ones(len(s), bool), windows, cfg)
    assert len(sel.negative) == 100 and len(sel.positive) == 300
    assert np.all(s[sel.positive] >= 20.0) and np.all(s[sel.negative] < 10.0)
    few = select_samples(s, np.ones(len(s), bool), np.ones(len(s), bool),
                         [_win(0.0, 0.5, "negative", 60.0), _win(60.0, 0.05, "positive", 40.0)], cfg)
    assert len(few.positive) == 400  # fewer candidates than 3 x 600: all of them
    unlabeled = select_samples(s, np.ones(len(s), bool), np.zeros(len(s), bool), windows, cfg)
    assert len(unlabeled.positive) == 0  # a positive needs the repeat's pose as its label


def _cloud(rng: np.random.Generator, n: int = 300) -> torch.Tensor:
    az = rng.uniform(-0.9, 0.9, n)
    r = rng.uniform(5, 40, n)
    return torch.tensor(np.column_stack([r * np.cos(az), r * np.sin(az), rng.uniform(-1, 3, n)]), dtype=torch.float32)


def test_geometric_loss_is_zero_when_consistent_and_grows_with_a_shift():
    rng = np.random.default_rng(1)
    x = _cloud(rng)
    ok = torch.ones(len(x), dtype=torch.bool)
    zero, n = geometric_loss(x, ok, x.clone(), ok)
    assert float(zero) == pytest.approx(0.0, abs=1e-10) and n == 2 * len(x)
    shift = torch.tensor([0.05, 0.0, 0.0])
    small, _ = geometric_loss(x, ok, x + shift, ok)
    large, _ = geometric_loss(x, ok, x + 4 * shift, ok)
    assert 0 < float(small) < float(large)
    assert float(small) <= 0.05 ** 2 + 1e-6  # a nearest neighbour is never farther than the shift


def test_ssim_loss_is_zero_for_the_same_frame_and_grows_when_moved():
    rng = np.random.default_rng(2)
    x = _cloud(rng, 600)
    ok = torch.ones(len(x), dtype=torch.bool)
    cfg = FinetuneConfig().train.ssim
    same, n = ssim_loss(x, ok, x.clone(), ok, cfg)
    assert float(same) == pytest.approx(0.0, abs=1e-4) and n > 0
    moved, _ = ssim_loss(x, ok, x + torch.tensor([3.0, 0.0, 0.0]), ok, cfg)
    assert float(moved) > float(same) + 0.01
    # the gradient reaches the points' positions
    y = (x + torch.tensor([1.0, 0.0, 0.0])).requires_grad_(True)
    loss, _ = ssim_loss(x, ok, y, ok, cfg)
    loss.backward()
    assert y.grad is not None and float(y.grad.abs().sum()) > 0


def test_anchor_loss_measures_the_pose_error_on_the_points():
    p = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]])
    ok = torch.ones(1, 2, dtype=torch.bool)
    T = torch.eye(4)[None]
    T_off = T.clone()
    T_off[0, 0, 3] = 0.2
    assert float(anchor_loss(T, T, p, ok)) == 0.0
    assert float(anchor_loss(T_off, T, p, ok)) == pytest.approx(0.04)


def test_config_section_and_overrides():
    cfg = load_finetune_config(overrides={"train.epochs": 3, "finetune.a": 0.5})
    assert cfg.train.epochs == 3 and cfg.a == 0.5 and cfg.b == 0.245 and cfg.positive_ratio == 3.0
    with pytest.raises(KeyError):
        load_finetune_config(overrides={"train.nope": 1})
    with pytest.raises(ValueError, match="stride_m"):
        FinetuneConfig(window_m=5.0, stride_m=10.0)


# ------------------------------------------------------------------------------ simulated route


@pytest.fixture(scope="module")
def sim_route(tmp_path_factory):
    """A 24 m campus route taught from simulated LiDAR sweeps (a node every 2 m, true poses) and
    one recorded repeat: the radar frames of a second drive of the same world, their registration
    outputs the truth except between 8 and 16 m of the route, where they are 0.45 m off to the
    side (a static change the network cannot explain)."""
    from ltr2_cmr.registration.cmr import CMRRegistration
    from ltr2_core.frames import LidarFrame
    from ltr2_ros.teach import compact_scan, default_projector
    from ltr2_sim.simulator import Simulator
    from ltr2_sim.types import LidarScan, RadarScan

    folder = tmp_path_factory.mktemp("finetune")
    path = folder / "route.db"
    sim = Simulator("campus-long", 6, 26, "teach")
    T_bl, T_br = sim.extrinsics.T_base_lidar, sim.extrinsics.T_base_radar
    P = default_projector()
    nodes, odo, radar = [], [], []
    last = None
    while not sim.finished and sim.time < 60:
        for e in sim.advance(0.05):
            T_wb = sim.T_world_base
            if isinstance(e, LidarScan):
                T_wl = T_wb @ T_bl
                odo.append((e.stamp, T_wl))
                if last is None or np.linalg.norm(T_wl[:2, 3] - last[:2, 3]) >= 2.0:
                    ring = np.broadcast_to(np.arange(e.num_rings), e.points.shape[:2])
                    ok = np.isfinite(e.points[..., 0])
                    frame = LidarFrame(e.stamp, e.points[ok].astype(float), e.intensity[ok].astype(float),
                                       ring=ring[ok], num_rings=e.num_rings)
                    nodes.append((e.stamp, T_wl, compact_scan(frame, P)))
                    last = T_wl
            elif isinstance(e, RadarScan) and nodes:
                radar.append((float(e.stamp), T_wb @ T_br,
                              np.column_stack([e.xyz, e.doppler, e.power_db]).astype(np.float32)))
    with RouteWriter.create(path, {"extrinsics": {"T_base_lidar": T_bl.tolist(), "T_base_radar": T_br.tolist()}}) as w:
        for i, (t, T, scan) in enumerate(nodes):
            w.add_node(i, i, t, T, scan, "fixed")
            if i:
                w.add_edge(i - 1, i, invert(nodes[i - 1][1]) @ T, np.eye(6) * 1e-4)
        w.set_odometry(np.array([o[0] for o in odo]), np.stack([o[1] for o in odo]))
        w.finalize()
    T_route_l = np.stack([n[1] for n in nodes])
    ck = CMRRegistration().config_hash
    rng = np.random.default_rng(0)
    side = from_xyz_yaw(0.0, 0.45, 0.0, 0.0)
    with RunRecorder.start(path, {"kind": "test", "config_hash": ck, "extrinsics": {
            "T_base_lidar": T_bl.tolist(), "T_base_radar": T_br.tolist()}}, commit_every=20) as rec:
        for t, T_wr, pts in radar:
            d = np.linalg.norm(T_route_l[:, :2, 3] - T_wr[:2, 3], axis=1)
            n = int(np.argmin(d))
            truth = invert(T_route_l[n]) @ T_wr
            s = float(np.linalg.norm(T_wr[:2, 3] - T_route_l[0, :2, 3]))
            out = truth @ (side if 8.0 <= s < 16.0 else from_xyz_yaw(rng.normal(0, 0.02), rng.normal(0, 0.02), 0, 0))
            prior = truth @ from_xyz_yaw(rng.normal(0, 0.05), rng.normal(0, 0.05), 0, rng.normal(0, 0.01))
            rec.add_frame(t, n, n, True, True, 0.8, pts, "ok", prior=prior, start=prior, T_l_r=out,
                          T_route_radar=T_route_l[n] @ truth, truth=truth)
        rec.finish({"success": True})
    return path


def _pipeline(route, tmp_path, **over):
    from ltr2_cmr.finetune.pipeline import FinetunePipeline

    base = {"min_window_frames": 5, "train.epochs": 1, "train.max_steps_per_epoch": 3, "train.pairs_per_node": 1,
            "train.anchors_per_node": 1, "gate.max_frames": 12}
    cfg = load_finetune_config(overrides={**base, **over})
    return FinetunePipeline(route, cfg, tmp_path / "out", log=lambda m: None)


@pytest.fixture
def route_copy(sim_route, tmp_path):
    dst = tmp_path / "route.db"
    shutil.copyfile(sim_route, dst)
    return dst


def _state(path):
    with Route.open(path) as r:
        return r.checkpoints(), [(s["kind"], s["data"]) for s in r.samples()]


@pytest.mark.integration
def test_recorded_run_reads_back_and_leaves_the_teach_content_untouched(sim_route):
    with Route.open(sim_route, require_complete=True) as r:  # the digests of the teach content still hold
        runs = r.runs()
        assert len(runs) == 1 and runs[0]["complete"] and runs[0]["frames"] > 100
        f = r.run_frames(runs[0]["id"])
        assert f.accepted.all() and np.isfinite(f.poses["truth"]).all()
        pts = r.run_radar(runs[0]["id"], [int(f.idx[0])])[int(f.idx[0])]
        assert pts.shape[1] == 5 and len(pts) > 20


@pytest.mark.integration
def test_a_killed_recording_keeps_what_it_committed(route_copy):
    rec = RunRecorder.start(route_copy, {"kind": "test"}, commit_every=5)
    for i in range(12):
        rec.add_frame(float(i), 0, 0, True, True, 0.5, np.zeros((3, 5)), "ok", T_l_r=np.eye(4))
    rec._conn.close()  # the process dies: no flush, no finish
    rec._conn = None
    with Route.open(route_copy, require_complete=True) as r:
        run = r.runs()[-1]
        assert not run["complete"] and run["frames"] == 10  # two commits of 5; the last 2 frames were buffered


@pytest.mark.integration
def test_a_v1_route_gets_the_run_tables(route_copy):
    conn = sqlite3.connect(route_copy)
    conn.execute("DROP TABLE run_frames")
    conn.execute("DROP TABLE runs")
    conn.execute("PRAGMA user_version = 1")
    conn.commit()
    conn.close()
    with Route.open(route_copy, require_complete=True) as r:
        assert r.runs() == [] and r.schema_version == 1
    RunRecorder.start(route_copy, {"kind": "test"}).finish({})
    with Route.open(route_copy, require_complete=True) as r:
        assert r.schema_version == 2 and len(r.runs()) == 1


@pytest.mark.integration
def test_evaluation_finds_the_changed_stretch_and_fills_the_library(route_copy, tmp_path):
    p = _pipeline(route_copy, tmp_path)
    ev = p.evaluate()
    neg = [w for w in ev["windows"] if w["label"] == "negative"]
    assert neg and all(w["start_m"] >= 0.0 and w["end_m"] <= 26.0 for w in neg)
    assert all(w["mu_m"] > 0.3 for w in neg)
    assert ev["decision"]["fire"]  # max mu ~0.45 m > tau_mu 0.25 m
    assert ev["library_added"]["positive"] <= 3 * ev["library_added"]["negative"]
    assert ev["truth"]["negative_windows_error_m"] > 0.3 > ev["truth"]["positive_windows_error_m"]
    assert (tmp_path / "out" / "evaluation_run1.png").stat().st_size > 0
    # evaluating the same run again adds nothing (eq. 15 accumulates runs, not repetitions)
    again = p.evaluate()
    assert again["library_added"] == {"negative": 0, "positive": 0} and again["library"] == ev["library"]


@pytest.mark.integration
def test_gradients_reach_the_radar_branch_not_the_cached_lidar_features(route_copy, tmp_path):
    from ltr2_cmr.finetune.library import load_library
    from ltr2_cmr.finetune.trainer import Finetuner

    _pipeline(route_copy, tmp_path).evaluate()
    with Route.open(route_copy) as route:
        lib = load_library(route)
        tuner = Finetuner(route, load_finetune_config(), _shipped(), log=lambda m: None)
        tuner.trainable_parameters()
        node = lib[0].node_row
        pair = [s for s in lib if s.node_row == node][:2]
        anchors = [s for s in lib if s.node_row == node and s.label is not None][:1]
        loss, _ = tuner.step_loss(node, pair, anchors)
        loss.backward()
        grads = {n: p.grad for n, p in tuner.model.named_parameters()}
        assert any(g is not None and float(g.abs().sum()) > 0 for n, g in grads.items() if n.startswith("radar_geo."))
        assert any(g is not None and float(g.abs().sum()) > 0 for n, g in grads.items() if n.startswith("levels."))
        assert all(g is None for n, g in grads.items() if n.startswith(("lidar_geo.", "lidar_int.")))
        feats = tuner.features(node)
        assert all(not t.requires_grad for t in feats.geometry)


def _shipped():
    from ltr2_cmr.registration.cmr import SHIPPED_CHECKPOINT

    return SHIPPED_CHECKPOINT


@pytest.mark.integration
def test_gate_refuses_a_worse_checkpoint_and_rollback_restores_the_previous(route_copy, tmp_path):
    from ltr2_cmr.finetune.checkpoints import resolve_checkpoint, rollback

    p = _pipeline(route_copy, tmp_path)
    p.evaluate()
    first = p.train()
    # the first fine-tune opens the history with the pre-trained network
    hist, _ = _state(route_copy)
    assert hist[0]["note"] and json.loads(hist[0]["note"])["role"] == "pre-trained"
    assert first["promoted"] == hist[-1]["active"]
    # a deliberately broken candidate: the gate must refuse it on the held-out positives
    from ltr2_cmr.finetune.library import load_library
    from ltr2_cmr.finetune.pipeline import FinetunePipeline
    from ltr2_cmr.finetune.trainer import Finetuner, gate

    with Route.open(route_copy) as route:
        lib = load_library(route)
        base = Finetuner(route, p.cfg, _shipped(), log=lambda m: None)
        bad = Finetuner(route, p.cfg, _shipped(), log=lambda m: None)
        with torch.no_grad():
            for name, prm in bad.model.named_parameters():
                if name.startswith("levels."):
                    prm.add_(torch.randn_like(prm) * 0.5)
        bad_path = bad.save(tmp_path / "bad.pt", {"test": "noise"})
        teach, T_br = FinetunePipeline._teach_geometry(p, route, route.runs()[0]["meta"])
        verdict = gate(route, load_finetune_config(overrides={"gate.max_frames": 12}), base, bad_path,
                       [s for s in lib if s.kind == "positive"], [s for s in lib if s.kind == "negative"],
                       teach, T_br, 0.05)
    assert not verdict["passed"] and verdict["heldout"]["new_m"] > verdict["heldout"]["old_m"]
    # force a promotion, then roll back to what was active before it
    with RouteWriter.append(route_copy) as w:
        active_before = next(h["id"] for h in _state(route_copy)[0] if h["active"])
        cid = w.add_checkpoint(str(bad_path), "", "", json.dumps({"previous": active_before}), active=True)
    back = rollback(route_copy)
    assert back["id"] == active_before and back["rolled_back_from"] == cid
    with Route.open(route_copy) as route:
        assert route.active_checkpoint()["id"] == active_before
        choice = resolve_checkpoint(route)
        assert choice.source == "route" and choice.history_id == active_before


@pytest.mark.integration
def test_bad_input_one_line_errors_and_nothing_changes(route_copy, tmp_path):
    p = _pipeline(route_copy, tmp_path)
    with pytest.raises(FinetuneError, match="no fine-tuning samples"):
        p.train()
    with pytest.raises(FinetuneError, match="no run 7"):
        p.evaluate(7)
    p.evaluate()
    before = _state(route_copy)
    # a checkpoint of another network config than the runs were recorded with
    other = _shipped().with_name(LEARNED_METHODS["cmr-no-intensity"])
    p_other = _pipeline(route_copy, tmp_path)
    p_other.checkpoint = other
    with pytest.raises(FinetuneError, match="another network config") as err:
        p_other.train()
    assert "\n" not in str(err.value)
    # killed mid-epoch: the route's history and library are as they were
    from ltr2_cmr.finetune import trainer

    real = trainer.Finetuner.step_loss
    calls = {"n": 0}

    def dying(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    trainer.Finetuner.step_loss = dying
    try:
        with pytest.raises(KeyboardInterrupt):
            p.train()
    finally:
        trainer.Finetuner.step_loss = real
    assert _state(route_copy) == before
    # a run recorded on another route
    conn = sqlite3.connect(route_copy)
    conn.execute("UPDATE runs SET meta = json_set(meta, '$.route_digest', 'f00') WHERE id = 1")
    conn.commit()
    conn.close()
    with pytest.raises(FinetuneError, match="recorded on another route"):
        p.evaluate(1)


@pytest.mark.integration
def test_a_missing_or_changed_active_checkpoint_is_refused(route_copy, tmp_path):
    from ltr2_cmr.finetune.checkpoints import resolve_checkpoint

    ck = tmp_path / "ft.pt"
    shutil.copyfile(_shipped(), ck)
    with RouteWriter.append(route_copy) as w:
        w.add_checkpoint(str(ck), "", "0" * 64, "{}", active=True)
    with Route.open(route_copy) as route, pytest.raises(FinetuneError, match="does not match its SHA-256"):
        resolve_checkpoint(route)
    ck.unlink()
    with Route.open(route_copy) as route, pytest.raises(FinetuneError, match="is missing"):
        resolve_checkpoint(route)
    with Route.open(route_copy) as route:  # an explicit checkpoint still wins
        assert resolve_checkpoint(route, explicit=str(_shipped())).source == "explicit"


def test_evaluate_frames_needs_a_registration():
    teach = _straight_path(10.0)
    with pytest.raises(ValueError, match="no registered frame"):
        evaluate_frames(teach[:1], teach, np.eye(4), np.array([-1]), np.full((1, 4, 4), np.nan), np.array([False]),
                        np.array([False]), np.array([False]), FinetuneConfig())
