#!/usr/bin/env python3
"""rostest node: the fine-tune node evaluates a recorded repeat, trains and records the result.

Run by ``finetune.test`` beside ``launch/finetune.launch`` (``force:=true epochs:=1``, tiny
training overrides, ``~wait_for_route_s``):

1. Records a short teach drive and builds the route (repeat_test_util), then repeats it
   closed loop on the simulator with ``ltr2 repeat --route R --out DIR``, which records the
   run into the route; meanwhile the node reports ``waiting_for_route``.
2. Follows the node's ``~status`` and ``~progress`` until the stage is ``done`` or
   ``failed``.

Asserts: the node waited for the run rather than failing; it ended ``done``; the status
carries the decision (``fire``, ``reason``) and the result: the evaluation of the route's
recorded run, whose JSON and PNG exist, and a training of one epoch (``force``); the route's
checkpoint history has the pre-trained network and the fine-tuned one, whose file exists;
``~progress`` stayed in [0, 1], never went back and ended at 1.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import unittest
from pathlib import Path

import rospy
import rostest
from std_msgs.msg import Float32, String

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import repeat_test_util as util  # noqa: E402
from rostest_util import wait_wall  # noqa: E402

NAME = "finetune_check"


class FinetuneTest(unittest.TestCase):
    def test_finetunes_on_the_recorded_repeat(self) -> None:
        t_start = time.monotonic()
        workdir = Path(rospy.get_param("~workdir"))
        scenario = str(rospy.get_param("~scenario", "smoke"))
        seed = int(rospy.get_param("~seed", 5))
        length = float(rospy.get_param("~length", 20.0))
        repeat_timeout = float(rospy.get_param("~repeat_timeout_s", 240.0))
        finetune_timeout = float(rospy.get_param("~finetune_timeout_s", 240.0))
        status_topic = str(rospy.get_param("~status_topic", "/ltr2/finetune/status"))
        progress_topic = str(rospy.get_param("~progress_topic", "/ltr2/finetune/progress"))
        keep = bool(rospy.get_param("~keep", False))

        lock = threading.Lock()
        statuses: list[dict] = []
        progress: list[float] = []

        def on_status(msg: String) -> None:
            with lock:
                statuses.append(json.loads(msg.data))

        def on_progress(msg: Float32) -> None:
            with lock:
                progress.append(float(msg.data))

        rospy.Subscriber(status_topic, String, on_status, queue_size=100)
        rospy.Subscriber(progress_topic, Float32, on_progress, queue_size=1000)

        def stage() -> str:
            with lock:
                return statuses[-1]["stage"] if statuses else ""

        built = util.build_route(workdir, scenario, seed, length, repeat_bag=False)
        try:
            route = built["route"]
            self.assertNotEqual(stage(), "failed", f"the fine-tune node failed before the run: {statuses[-1:]}")
            t_repeat = time.monotonic()
            ltr2 = shutil.which("ltr2") or str(Path(sys.executable).with_name("ltr2"))
            proc = subprocess.run([ltr2, "repeat", "--route", str(route), "--out", str(workdir / "repeat"),
                                   "--quiet"], capture_output=True, text=True, timeout=repeat_timeout)
            self.assertEqual(proc.returncode, 0, f"ltr2 repeat failed: {proc.stderr[-800:]}")
            repeat_s = time.monotonic() - t_repeat
            from ltr2_gtsam.route_db import Route

            with Route.open(route) as r:
                runs = r.runs()
            self.assertTrue(runs and runs[-1]["complete"], f"ltr2 repeat recorded no complete run: {runs}")
            run_id = runs[-1]["id"]

            t_ft = time.monotonic()
            wait_wall(lambda: stage() in ("done", "failed"), finetune_timeout,
                      f"the fine-tune node to finish ({status_topic})")
            finetune_s = time.monotonic() - t_ft
            time.sleep(0.5)  # the last /progress
            with lock:
                seen = [s["stage"] for s in statuses]
                last = dict(statuses[-1])
                prog = list(progress)
            self.assertIn("waiting_for_route", seen, f"the node did not wait for the run: stages {seen}")
            self.assertEqual(last["stage"], "done", f"the fine-tune failed: {last.get('error') or last}")
            decision = last["decision"]
            self.assertIsInstance(decision, dict, f"no decision in the status: {last}")
            self.assertIn("fire", decision)
            self.assertTrue(decision.get("reason"), f"the decision has no reason: {decision}")
            ev = last["result"]["evaluation"]
            self.assertEqual(ev["run"], run_id)
            self.assertEqual(ev["decision"], decision)
            files = [Path(f) for f in ev["files"]]
            for suffix in (".json", ".png"):
                hits = [f for f in files if f.suffix == suffix]
                self.assertTrue(hits and hits[0].is_file() and hits[0].stat().st_size > 0,
                                f"no evaluation {suffix} among {files}")
            self.assertEqual(json.loads([f for f in files if f.suffix == ".json"][0].read_text())["run"], run_id)
            training = last["result"]["training"]
            self.assertIsNotNone(training, "force:=true did not train")
            self.assertEqual(training["epochs"], 1)
            with Route.open(route) as r:
                history = r.checkpoints()
            self.assertGreaterEqual(len(history), 2, f"checkpoint history: {history}")
            from ltr2_cmr.finetune.checkpoints import resolve_stored

            tuned = history[-1]
            self.assertTrue(resolve_stored(route, tuned["path"]).is_file(), f"missing file of {tuned}")
            self.assertEqual(sum(bool(e["active"]) for e in history), 1)
            self.assertEqual(bool(tuned["active"]), bool(training["promoted"]))
            self.assertTrue(prog and prog[-1] == 1.0, f"~progress did not end at 1: {prog[-5:]}")
            self.assertTrue(all(0.0 <= v <= 1.0 for v in prog) and prog == sorted(prog), f"~progress {prog}")
            rospy.loginfo(
                "finetune: run %d (%d frames): %s; trained %d epoch(s), gate %s (%s), %d history entries; "
                "route %.0f s, repeat %.0f s, fine-tune %.0f s after the run, total %.0f s",
                run_id, runs[-1]["frames"], decision.get("reason"), training["epochs"],
                "passed" if training["promoted"] else "refused", training["gate"].get("reason"), len(history),
                built["teach_s"] + built["route_s"], repeat_s, finetune_s, time.monotonic() - t_start)
        finally:
            if not keep:
                shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    rospy.init_node(NAME)
    rostest.rosrun("ltr2", NAME, FinetuneTest, sys.argv)
