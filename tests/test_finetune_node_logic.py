"""The fine-tune node's own logic, without a ROS master: parameters, progress, status, the
exit status of a run (the pipeline replaced by a fake: its own tests are elsewhere)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from ltr2_ros.finetune_node import FinetuneNodeParams, Progress, parse_run, run_ready, status_dict


def test_run_and_parameters_are_checked_with_their_name() -> None:
    assert parse_run("latest") is None and parse_run("") is None and parse_run(None) is None
    assert parse_run("3") == 3 and parse_run(4) == 4
    for bad in ("last", "0", -2):
        with pytest.raises(ValueError, match="~run"):
            parse_run(bad)
    with pytest.raises(ValueError, match="~route"):
        FinetuneNodeParams()
    for kw, name in (({"device": "gpu"}, "~device"), ({"epochs": -1}, "~epochs"),
                     ({"overrides": "[1, 2]"}, "mapping")):
        with pytest.raises(ValueError, match=name):
            FinetuneNodeParams(route="/r.db", **kw)
    p = FinetuneNodeParams(route="/r.db", device="CUDA:1", overrides="{train: {lr: 5.0e-5}, gate.max_frames: 50}")
    assert p.device == "cuda:1"
    assert p.finetune_overrides() == {"train.lr": 5.0e-5, "gate.max_frames": 50}
    p = FinetuneNodeParams(route="/r.db", epochs=1, overrides={"train.epochs": 9, "finetune.train.epochs": 8})
    assert p.finetune_overrides() == {"train.epochs": 1}  # ~epochs wins


def test_progress_spans_the_whole_job_and_never_goes_back() -> None:
    pr = Progress()
    assert pr.update("evaluate", 0.0) == 0.0
    assert pr.update("evaluate", 1.0) == pytest.approx(0.1)
    assert pr.update("train", 0.0) == pytest.approx(0.1)
    assert pr.update("train", 0.5) == pytest.approx(0.55)
    assert pr.update("gate", 0.9) == pytest.approx(0.91)
    assert pr.update("evaluate", 0.2) == pytest.approx(0.91)  # never back
    assert pr.update("something", 0.1) == pytest.approx(0.91) and pr.stage == "something"
    assert pr.update("train", float("nan")) == pytest.approx(0.91)
    assert pr.update("done", 1.0) == 1.0
    assert Progress().update("train", 7.0) == 1.0  # clipped


def test_status_is_strict_json() -> None:
    d = status_dict("done", "run 1:\n fires", route="/r.db", run=1, progress=0.123456,
                    decision={"fire": True, "reason": "max mu 0.3 m > 0.25 m"}, result={"training": None})
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert d["message"] == "run 1: fires" and d["progress"] == 0.1235 and d["decision"]["fire"]
    assert set(status_dict("failed", "x", error="x")) == {"stage", "message", "route", "run", "progress",
                                                          "decision", "result", "error"}


def test_a_route_is_ready_once_it_holds_a_complete_run(tmp_path, tiny_route) -> None:
    from ltr2_gtsam.route_db import RunRecorder

    path = tmp_path / "r.db"
    assert "not found" in run_ready(str(path), None)
    tiny_route(path)
    assert "no complete repeat run" in run_ready(str(path), None)
    rec = RunRecorder.start(path, {"kind": "node"})
    assert "no complete repeat run" in run_ready(str(path), None)  # still recording
    rec.finish({})
    assert run_ready(str(path), None) == "" and run_ready(str(path), 1) == ""
    assert "run 2 is not recorded" in run_ready(str(path), 2)


class FakePub:
    def __init__(self, name, *a, **kw) -> None:
        self.name = name
        self.sent: list = []

    def publish(self, msg) -> None:
        self.sent.append(msg.data)


class FakePipeline:
    """Records its arguments; runs the stages the real one reports."""

    made: list = []
    fail: Exception | None = None

    def __init__(self, route, cfg, out, device="cpu", log=print, progress=None) -> None:
        FakePipeline.made.append(SimpleNamespace(route=route, cfg=cfg, out=out, device=device))
        self.log, self.progress = log, progress

    def run(self, run_id=None, force=False):
        self.progress("evaluate", 0.0)
        self.log("run 1: drift 0.2 m")
        self.progress("evaluate", 1.0)
        if FakePipeline.fail is not None:
            raise FakePipeline.fail
        decision = {"fire": False, "reason": "max mu 0.10 m <= 0.25 m"}
        training = None
        if force:
            for k in range(11):
                self.progress("train", 0.09 * k)
            self.progress("gate", 0.9)
            training = {"epochs": 1, "promoted": True, "checkpoint": {"id": 2}}
        self.progress("done", 1.0)
        return {"evaluation": {"run": run_id or 1, "decision": decision, "files": ["e.json", "e.png"]},
                "training": training}


@pytest.fixture
def node_env(monkeypatch):
    rospy = pytest.importorskip("rospy")
    import ltr2_cmr.finetune.pipeline as pipeline

    pubs: dict[str, FakePub] = {}

    def publisher(name, *a, **kw):
        pubs[name] = FakePub(name)
        return pubs[name]

    monkeypatch.setattr(rospy, "Publisher", publisher)
    for name in ("loginfo", "logerr", "logwarn"):
        monkeypatch.setattr(rospy, name, lambda *a, **kw: None)
    monkeypatch.setattr(pipeline, "FinetunePipeline", FakePipeline)
    FakePipeline.made.clear()
    FakePipeline.fail = None
    return pubs


def _statuses(pubs) -> list[dict]:
    return [json.loads(s) for s in pubs["~status"].sent]


def test_the_node_runs_the_pipeline_and_reports_the_decision(node_env) -> None:
    from ltr2_ros.finetune_node import FinetuneNode

    p = FinetuneNodeParams(route="/r.db", run="2", force=True, epochs=1, overrides="{train.lr: 1.0e-5}")
    assert FinetuneNode(p).run() == 0
    (made,) = FakePipeline.made
    assert made.cfg.train.epochs == 1 and made.cfg.train.lr == 1.0e-5 and made.out is None and made.device == "cpu"
    st = _statuses(node_env)
    stages = [s["stage"] for s in st]
    assert stages[0] == "starting" and stages[-1] == "done" and "train" in stages and "gate" in stages
    last = st[-1]
    assert last["decision"]["fire"] is False and last["result"]["training"]["promoted"]
    assert "kept inactive" not in last["message"] and "promoted" in last["message"] and last["run"] == 2
    progress = node_env["~progress"].sent
    assert progress == sorted(progress) and progress[-1] == 1.0 and all(0.0 <= v <= 1.0 for v in progress)


def test_the_node_exits_non_zero_with_one_line_on_a_finetune_error(node_env) -> None:
    from ltr2_cmr.finetune import FinetuneError
    from ltr2_ros.finetune_node import FinetuneNode

    FakePipeline.fail = FinetuneError("/r.db: no repeat run recorded in this route")
    assert FinetuneNode(FinetuneNodeParams(route="/r.db")).run() == 1
    last = _statuses(node_env)[-1]
    assert last["stage"] == "failed" and last["error"] == "/r.db: no repeat run recorded in this route"
    FakePipeline.fail = None
    bad = FinetuneNode(FinetuneNodeParams(route="/r.db", overrides="{no_such_key: 1}"))
    assert bad.run() == 2 and "no_such_key" in _statuses(node_env)[-1]["error"]
    bad = FinetuneNode(FinetuneNodeParams(route="/r.db", overrides="{train.epochs: 0}"))
    assert bad.run() == 2 and "train.epochs" in _statuses(node_env)[-1]["error"]
    missing = FinetuneNode(FinetuneNodeParams(route="/nowhere/r.db", wait_for_route_s=0.2))
    assert missing.run() == 1 and "not found" in _statuses(node_env)[-1]["error"]
