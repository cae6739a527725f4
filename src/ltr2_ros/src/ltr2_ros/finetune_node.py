"""The fine-tune after a repeat, as a one-shot ROS node (paper Sec. III-E, Alg. 2).

A thin rospy adapter over :class:`ltr2_cmr.finetune.pipeline.FinetunePipeline` (what
``ltr2 finetune`` runs): it evaluates a run the repeat node recorded into the route (the
self-assessed drift, the windows, the decision rule), adds the run's samples to the route's
library, fine-tunes the CMR when the rule fires (or ``~force``), gates the result and
promotes it into the route's checkpoint history; then the node exits: 0 when done, 1 with
one logged line on a :class:`~ltr2_cmr.finetune.FinetuneError` (nothing in the route
changed then), 2 on bad parameters, 130 when interrupted. The next repeat of the route
uses the promoted checkpoint (repeat node, CMR server: the route's active one).

Private parameters (launch ``<arg>``s of ``launch/finetune.launch``):

=====================  ===========  ==========================================================
``~route``             (required)   route database with a recorded run
``~run``               ``latest``   run id to evaluate; ``latest`` (or ``""``): the newest
``~config``            ``""``       ``ltr2.yaml`` (or its directory); ``""``: the repository's
``~device``            ``cpu``      torch device of the training (``cuda`` on a GPU host)
``~epochs``            ``0``        training epochs; ``0``: ``finetune.train.epochs``
``~force``             ``false``    train even when the decision rule does not fire
``~out``               ``""``       output directory; ``""``: ``ROUTE.db.finetune/``
``~overrides``         ``{}``       ``finetune.*`` keys, dotted relative to the section
                                    (``{train.epochs: 2}``) or nested, as YAML or a mapping
``~wait_for_route_s``  ``0``        wait this long for the route to be complete and hold a
                                    complete run (``~run``'s); 0: fail at once
=====================  ===========  ==========================================================

Topics (both latched). ``~status`` (String, JSON): ``stage`` (``starting``,
``waiting_for_route``, the pipeline's ``evaluate``, ``train``, ``gate``, then ``done`` or
``failed``), ``message`` (the last log line, or the error), ``progress``, ``route``, ``run``,
``decision`` ({fire, reason, ...} once evaluated), ``result`` (the pipeline's result:
``evaluation`` with its file paths, ``training`` or null; on ``done``), ``error``.
``~progress`` (Float32): the whole job's progress in [0, 1], never decreasing.
"""

from __future__ import annotations

import json
import math
import re
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from ltr2_core.validate import as_bool, param_number  # the nodes' one reading of a parameter

NODE_NAME = "finetune"
DEVICE_RE = re.compile(r"^(cpu|cuda(:\d+)?)$")
#: the pipeline's stages as parts of the whole job's progress: (start, width). ``evaluate`` is
#: short beside a training; a run that does not train jumps from its end to 1 at ``done``.
STAGE_SPANS: dict[str, tuple[float, float]] = {"evaluate": (0.0, 0.1), "train": (0.1, 0.9), "gate": (0.1, 0.9),
                                               "done": (1.0, 0.0)}


def parse_run(value: Any) -> int | None:
    """``~run``: None for the latest (``latest``, ``""``, None), else a run id (>= 1)."""
    if value is None or (isinstance(value, str) and value.strip().lower() in ("", "latest")):
        return None
    try:
        run = int(str(value).strip())
    except ValueError:
        raise ValueError(f"~run must be a run id or 'latest' (got {value!r})") from None
    if run < 1:
        raise ValueError(f"~run must be a run id >= 1 or 'latest' (got {value!r})")
    return run


@dataclass
class FinetuneNodeParams:
    """The node's parameters (module doc); :meth:`from_ros` reads them."""

    route: str = ""
    run: int | None = None
    config: str = ""
    device: str = "cpu"
    epochs: int = 0
    force: bool = False
    out: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    wait_for_route_s: float = 0.0

    def __post_init__(self) -> None:
        from ltr2_core.config import flatten_overrides

        if not self.route:
            raise ValueError("~route is not set (the route database the repeat recorded its run into)")
        self.run = parse_run(self.run)
        self.device = str(self.device).strip().lower()
        if not DEVICE_RE.match(self.device):
            raise ValueError(f"~device must be cpu, cuda or cuda:N (got {self.device!r})")
        self.epochs = int(param_number("~epochs", self.epochs, int, ge=1, off=0, off_means="the config's"))
        self.force = as_bool(self.force, "~force")
        self.wait_for_route_s = float(param_number("~wait_for_route_s", self.wait_for_route_s, ge=0.0, le=86400.0))
        self.overrides = flatten_overrides(self.overrides, what="finetune.* keys")

    @classmethod
    def from_ros(cls) -> FinetuneNodeParams:
        import rospy

        def get(name: str, default: Any) -> Any:
            return rospy.get_param(f"~{name}", default)

        return cls(route=str(get("route", "") or ""), run=get("run", "latest"),
                   config=str(get("config", "") or ""), device=str(get("device", "cpu") or "cpu"),
                   epochs=get("epochs", 0) or 0, force=get("force", False),
                   out=str(get("out", "") or ""), overrides=get("overrides", {}),
                   wait_for_route_s=get("wait_for_route_s", 0.0))  # checked by __post_init__

    def finetune_overrides(self) -> dict[str, Any]:
        """``~overrides`` with ``~epochs`` (which wins) as ``train.epochs``."""
        out = dict(self.overrides)
        if self.epochs > 0:
            out = {k: v for k, v in out.items() if k not in ("train.epochs", "finetune.train.epochs")}
            out["train.epochs"] = int(self.epochs)
        return out


class Progress:
    """The whole job's progress from the pipeline's ``(stage, fraction)`` calls (``STAGE_SPANS``);
    unknown stages keep the last value, and it never goes back."""

    def __init__(self) -> None:
        self.value = 0.0
        self.stage = ""

    def update(self, stage: str, fraction: float) -> float:
        self.stage = str(stage)
        span = STAGE_SPANS.get(self.stage)
        try:
            f = float(fraction)
        except (TypeError, ValueError):
            f = math.nan
        if span is not None and math.isfinite(f):
            start, width = span
            self.value = max(self.value, min(max(start + width * min(max(f, 0.0), 1.0), 0.0), 1.0))
        return self.value


def status_dict(stage: str, message: str, *, route: str = "", run: int | None = None, progress: float = 0.0,
                decision: dict[str, Any] | None = None, result: dict[str, Any] | None = None,
                error: str = "") -> dict[str, Any]:
    """The ``~status`` JSON (module doc)."""
    return {"stage": stage, "message": " ".join(str(message).split()), "route": route, "run": run,
            "progress": round(float(progress), 4), "decision": decision, "result": result, "error": error}


def run_ready(route_path: str, run: int | None) -> str:
    """Why the route is not ready to fine-tune from yet ("" when it is): it must open complete
    and hold a complete run (run ``run``, or any for the latest)."""
    from ltr2_gtsam.route_db import Route, RouteError

    try:
        with Route.open(route_path, require_complete=True) as route:
            runs = route.runs()
    except RouteError as exc:
        return " ".join(str(exc).split())
    done = [r["id"] for r in runs if r["complete"]]
    if run is None:
        return "" if done else f"{route_path}: no complete repeat run recorded yet"
    return "" if run in done else f"{route_path}: run {run} is not recorded (complete) yet"


class FinetuneNode:
    """One fine-tune of one route (module doc); :meth:`run` returns the exit status."""

    def __init__(self, p: FinetuneNodeParams) -> None:
        import rospy
        from std_msgs.msg import Float32, String

        self.p = p
        self.progress = Progress()
        self.decision: dict[str, Any] | None = None
        self.message = ""
        self._status_pub = rospy.Publisher("~status", String, queue_size=10, latch=True)
        self._progress_pub = rospy.Publisher("~progress", Float32, queue_size=10, latch=True)
        self._last_progress = -1.0
        self.set_status("starting", "loading the fine-tuning config")

    def set_status(self, stage: str, message: str, **kw: Any) -> None:
        from std_msgs.msg import String

        self.message = message
        d = status_dict(stage, message, route=self.p.route, run=self.p.run, progress=self.progress.value,
                        decision=kw.pop("decision", self.decision), **kw)
        self._status_pub.publish(String(data=json.dumps(d, default=str)))

    def _publish_progress(self, force: bool = False) -> None:
        from std_msgs.msg import Float32

        v = self.progress.value
        if force or v - self._last_progress >= 0.005:
            self._last_progress = v
            self._progress_pub.publish(Float32(data=float(v)))

    # -- the pipeline's callbacks ------------------------------------------------------

    def on_log(self, msg: str) -> None:
        import rospy

        rospy.loginfo("ltr2 finetune: %s", msg)
        self.set_status(self.progress.stage or "evaluate", msg)

    def on_progress(self, stage: str, fraction: float) -> None:
        changed = stage != self.progress.stage
        self.progress.update(stage, fraction)
        self._publish_progress()
        if changed and stage != "done":
            self.set_status(stage, self.message)

    # -- the job -----------------------------------------------------------------------

    def run(self) -> int:
        import rospy

        from ltr2_cmr.finetune import FinetuneError

        p = self.p
        try:
            cfg = self._config()
        except ValueError as exc:
            return self._failed(str(exc), 2)
        if p.device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                return self._failed(f"~device {p.device}: CUDA is not available on this host", 2)
        if not self._wait_for_route():
            return self._failed(f"route: {run_ready(p.route, p.run)}", 1)
        from ltr2_cmr.finetune.pipeline import FinetunePipeline

        t0 = time.monotonic()
        try:
            pipeline = FinetunePipeline(p.route, cfg, p.out or None, device=p.device, log=self.on_log,
                                        progress=self.on_progress)
            result = pipeline.run(run_id=p.run, force=p.force)
        except FinetuneError as exc:
            return self._failed(str(exc), 1)
        except Exception as exc:  # noqa: BLE001 - a bug: the traceback, then one line and exit 1
            rospy.logerr("ltr2 finetune: unexpected error", exc_info=True)
            return self._failed(f"{type(exc).__name__}: {exc}", 1)
        ev = result.get("evaluation") or {}
        self.decision = ev.get("decision")
        training = result.get("training")
        if training is None:
            what = "no training (the decision rule did not fire)"
        else:
            ck = training.get("checkpoint") or {}
            what = (f"trained {training.get('epochs')} epochs; checkpoint {ck.get('id')} "
                    f"{'promoted (active)' if training.get('promoted') else 'kept inactive (the gate refused it)'}")
        reason = (self.decision or {}).get("reason", "")
        message = f"run {ev.get('run')}: {reason}; {what}; {time.monotonic() - t0:.0f} s"
        self.progress.update("done", 1.0)
        self._publish_progress(force=True)
        self.set_status("done", message, result=result)
        rospy.loginfo("ltr2 finetune: done: %s", message)
        return 0

    def _config(self) -> Any:
        """The ``finetune:`` config with the overrides; ValueError (one line) when refused."""
        from ltr2_cmr.finetune.config import FinetuneConfig, load_finetune_config
        from ltr2_core.validate import ConfigError, check_config

        source = f"config {self.p.config}" if self.p.config else "config config/ltr2.yaml"
        try:
            return check_config(lambda o: load_finetune_config(self.p.config or None, o),
                                self.p.finetune_overrides(), model=FinetuneConfig, section="finetune",
                                source=source, flag="~overrides")
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        except OSError as exc:
            raise ValueError(f"~config {self.p.config}: {exc.strerror or exc}") from None

    def _wait_for_route(self) -> bool:
        """True when the route is ready (or no wait was asked: the pipeline reports what is missing)."""
        import rospy

        if self.p.wait_for_route_s <= 0:
            return True
        deadline = time.monotonic() + self.p.wait_for_route_s
        announced = False
        while True:
            why = run_ready(self.p.route, self.p.run)
            if not why:
                return True
            if time.monotonic() >= deadline or rospy.is_shutdown():
                return False
            if not announced:
                rospy.loginfo("ltr2 finetune: waiting up to %.0f s for %s", self.p.wait_for_route_s, why)
                self.set_status("waiting_for_route", why)
                announced = True
            time.sleep(0.5)

    def _failed(self, message: str, rc: int) -> int:
        import rospy

        message = " ".join(str(message).split())
        rospy.logerr("ltr2 finetune: %s", message)
        self._publish_progress(force=True)
        self.set_status("failed", message, error=message)
        return rc

    def interrupted(self) -> int:
        """Ctrl-C / SIGTERM: the pipeline writes the route in single transactions, so what
        was not committed is simply not there."""
        return self._failed(f"interrupted during {self.progress.stage or 'start-up'}", 130)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main() -> None:
    """Entry point of ``rosrun ltr2_ros finetune_node``."""
    import rospy

    # SIGINT/SIGTERM (roslaunch's shutdown) interrupt the training in this thread
    rospy.init_node(NODE_NAME, disable_signals=True)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    sys.exit(_run())


def _run() -> int:
    import rospy
    from std_msgs.msg import String

    node = None
    try:
        try:
            params = FinetuneNodeParams.from_ros()
        except ValueError as exc:
            msg = " ".join(str(exc).split())
            rospy.logfatal("ltr2 finetune: %s", msg)
            pub = rospy.Publisher("~status", String, queue_size=1, latch=True)
            pub.publish(String(data=json.dumps(status_dict("failed", msg, error=msg))))
            time.sleep(1.0)
            return 2
        node = FinetuneNode(params)
        rc = node.run()
        time.sleep(1.0)  # let the latched final status reach its subscribers
        return rc
    except KeyboardInterrupt:
        return node.interrupted() if node is not None else 130
    finally:
        rospy.signal_shutdown("ltr2 finetune finished")
