"""Record a scripted drive through a scenario into a ROS 1 bag (``ltr2 sim record``).

The bag holds the real drivers' topics; a ``<bag>.meta.json`` beside it keeps the
scenario, seed, phase, effective config, git revision and the recording summary, so
every bag says how it was made. SIGINT/SIGTERM close the bag cleanly (indexed);
a SIGKILL leaves finished chunks on disk that ``rosbag reindex`` recovers.
"""

from __future__ import annotations

import functools
import json
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from ltr2_sim.bagwriter import SimBagWriter
from ltr2_sim.config import SimConfig, load_sim_config
from ltr2_sim.scenarios import validate
from ltr2_sim.simulator import Simulator
from ltr2_sim.types import RecordingSummary, SimEvent


class RecordError(RuntimeError):
    """The recording cannot start or was interrupted (message is one line for the CLI)."""


class RecordingInterrupted(RecordError):
    def __init__(self, path: Path, summary: RecordingSummary):
        super().__init__(f"recording interrupted after {summary.sim_seconds:.1f} s of simulation; "
                         f"{path} was closed and stays readable")
        self.path = path
        self.summary = summary


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """Short git revision of the workspace (``-dirty`` with uncommitted changes to tracked
    files), or 'unknown' outside a checkout. Cached: the first call names the code a
    long-running process imported, not what the tree holds when it writes its results."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=5)
        rev = out.stdout.strip()
        if not rev:
            return "unknown"
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                capture_output=True, text=True, timeout=10)
        return rev + ("-dirty" if status.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def check_writable(out: Path) -> None:
    """Fail early, with one line, if the bag cannot be written where asked.

    Probes with a real temporary file: permission bits alone say nothing for root.
    """
    parent = out.parent if str(out.parent) else Path(".")
    if out.exists() and out.is_dir():
        raise RecordError(f"output path {out} is a directory")
    if parent.exists() and not parent.is_dir():
        raise RecordError(f"cannot write {out}: {parent} is not a directory")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".ltr2-probe-"):
            pass
    except OSError as exc:
        raise RecordError(f"cannot write {out}: {exc.strerror or exc}") from None


def record(
    scenario: str,
    seed: int,
    out: Path | str,
    phase: str = "teach",
    length_m: float | None = None,
    config: SimConfig | None = None,
    compression: str | None = None,
    progress: bool = True,
    on_event: Callable[[SimEvent, Simulator], None] | None = None,
    time_limit_s: float | None = None,
    lidar: bool = True,
) -> RecordingSummary:
    """Drive the scenario with the scripted pilot and write every stream to ``out``.

    ``lidar=False`` neither renders nor writes the LiDAR (a radar-only repeat bag is ~1/30 of
    the size: 0.18 GB against 5.4 GB at 600 m with lz4; the radar, odometry and ground truth
    are identical, their random streams being separate from the LiDAR's).
    """
    out = Path(out)
    spec, length = validate(scenario, length_m, phase)
    check_writable(out)
    cfg = config or load_sim_config()
    sim = Simulator(scenario, seed, length, phase, driver="pilot", config=cfg, render_lidar=lidar)
    limit = time_limit_s if time_limit_s is not None else length / 0.3 + 60.0
    summary = RecordingSummary()
    stop: list[int] = []  # signals received

    def _on_signal(signum, frame):
        # Ctrl-C / SIGTERM: finish the message being written, then close the bag (indexed). A
        # KeyboardInterrupt raised inside a write left a truncated chunk that rosbag could not
        # open. A second signal aborts at once.
        stop.append(signum)
        if len(stop) > 1:
            raise KeyboardInterrupt

    in_main = threading.current_thread() is threading.main_thread()  # signal handlers live there only
    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
    start = time.perf_counter()
    try:
        topics = {"lidar": cfg.lidar.topic if lidar else None, "radar_pcl": cfg.radar.topic,
                  "radar_pcl2": cfg.radar.topic_pcl2, "odom": cfg.base.odom_topic}
        with SimBagWriter(out, sim.extrinsics, topics, cfg.lidar.layout, lidar_width_is_rings=cfg.lidar.width_is_rings,
                          compression=compression, overwrite=True) as writer, tqdm(
            total=round(sim.path.length, 1), unit="m", desc=f"{scenario} {phase}", disable=not progress,
            leave=False, mininterval=1.0,
        ) as bar:
            try:
                while not sim.finished and sim.time < limit and not stop:
                    for event in sim.advance(0.1):
                        writer.write(event)
                        if on_event is not None:
                            on_event(event, sim)
                        if stop:
                            break
                    bar.update(round(min(sim.progress_m, sim.path.length), 1) - bar.n)  # honours mininterval
            except KeyboardInterrupt:  # a second signal, or Ctrl-C where no handler could be set
                stop.append(signal.SIGINT)
            summary.counts = dict(writer.counts)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    interrupted = bool(stop)
    summary.wall_seconds = time.perf_counter() - start
    summary.sim_seconds = sim.time
    summary.distance_m = sim.distance_m
    summary.reached_end = sim.finished
    _write_meta(out, scenario, seed, phase, length, cfg, sim, summary, interrupted)
    if interrupted:
        raise RecordingInterrupted(out, summary)
    if not sim.finished:
        raise RecordError(f"the pilot did not reach the end of {scenario} within {limit:.0f} s "
                          f"(at {sim.progress_m:.1f} of {sim.path.length:.1f} m); {out} holds what was driven")
    return summary


def _write_meta(out: Path, scenario: str, seed: int, phase: str, length: float, cfg: SimConfig,
                sim: Simulator, summary: RecordingSummary, interrupted: bool) -> None:
    meta = {
        "scenario": scenario,
        "seed": seed,
        "phase": phase,
        "length_m": length,
        "world": sim.world.description,
        "changes": sim.scenario.changes,
        "lidar": sim.render_lidar,
        "git_revision": git_revision(),
        "interrupted": interrupted,
        "summary": {
            "sim_seconds": summary.sim_seconds,
            "wall_seconds": summary.wall_seconds,
            "realtime_factor": summary.realtime_factor,
            "distance_m": summary.distance_m,
            "reached_end": summary.reached_end,
            "messages": summary.counts,
        },
        "T_world_odom": sim.T_world_odom.tolist(),
        "config": cfg.model_dump(mode="json"),
    }
    out.with_name(out.name + ".meta.json").write_text(json.dumps(meta, indent=1))
