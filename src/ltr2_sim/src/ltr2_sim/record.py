"""Record a scripted drive through a scenario into a ROS 1 bag (``ltr2 sim record``).

The bag holds the real drivers' topics; a ``<bag>.meta.json`` beside it keeps the
scenario, seed, phase, effective config, git revision and the recording summary, so
every bag says how it was made.

The bag is written to ``.NAME.partial`` beside ``out`` and renamed into place, its meta
file last, only when the drive reached the end: a bag with a meta file is complete, and the
meta says so (``complete``, with the bag's size and SHA-256: :func:`recorded_bag_problem`
checks them before a bag is reused). An existing ``out`` is refused unless ``overwrite``
(and even then only a bag or an empty file is replaced, never a route database), and it
stays as it was until the new bag is complete. SIGINT/SIGTERM close the temporary bag
cleanly (indexed, with its own ``.meta.json`` saying ``complete: false``); a SIGKILL leaves
finished chunks in it that ``rosbag reindex`` recovers.
"""

from __future__ import annotations

import json
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from ltr2_core.atomic import OutputError, check_output, file_digest, partial_path, replace_into_place, write_json
from ltr2_core.provenance import git_revision
from ltr2_sim.bagwriter import SimBagWriter, check_bag_output
from ltr2_sim.config import SimConfig, load_sim_config
from ltr2_sim.scenarios import validate
from ltr2_sim.simulator import Simulator
from ltr2_sim.types import RecordingSummary, SimEvent


class RecordError(RuntimeError):
    """The recording cannot start or was interrupted (message is one line for the CLI)."""


class RecordingInterrupted(RecordError):
    """SIGINT/SIGTERM stopped the recording: the partial bag ``path`` is closed and readable;
    the destination was not written (an earlier file there is unchanged)."""

    def __init__(self, path: Path, summary: RecordingSummary, target: Path | None = None):
        where = f"; {target} was not written" if target is not None and target != path else ""
        super().__init__(f"recording interrupted after {summary.sim_seconds:.1f} s of simulation; "
                         f"{path} was closed and stays readable{where}")
        self.path = path
        self.target = target
        self.summary = summary


def meta_path(bag: Path | str) -> Path:
    """The meta file of a bag: ``<bag>.meta.json`` beside it."""
    bag = Path(bag)
    return bag.with_name(bag.name + ".meta.json")


def check_record_output(out: Path | str, overwrite: bool = False) -> Path:
    """Refuse ``out`` and its meta file before the drive starts (a :class:`RecordError`, one line)."""
    out = Path(out)
    try:
        check_bag_output(out, overwrite)
        check_output(meta_path(out), overwrite=overwrite, what="bag meta file")
    except OutputError as exc:
        raise RecordError(str(exc)) from None
    return out


def recorded_bag_problem(bag: Path | str, expect: dict | None = None, *, digest: bool = True) -> str | None:
    """Why ``bag`` is not a complete recording to reuse, or None when it is.

    Complete: the bag and its meta file exist, the meta says ``complete`` (written only when
    the drive reached the end and the bag was renamed into place), the bag's size and (with
    ``digest``) SHA-256 are the ones the meta recorded, and every key of ``expect`` (e.g.
    ``scenario``, ``seed``, ``phase``, ``length_m``, ``lidar``) has the given value.
    """
    bag = Path(bag)
    meta_file = meta_path(bag)
    if not bag.is_file():
        return f"no bag {bag}"
    if not meta_file.is_file():
        return f"no meta file {meta_file.name} (an interrupted or foreign recording)"
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, ValueError) as exc:
        return f"{meta_file.name} is unreadable ({exc})"
    if not isinstance(meta, dict) or meta.get("complete") is not True:
        return f"{meta_file.name} does not say the recording is complete"
    if meta.get("bag_bytes") != bag.stat().st_size:
        return f"{bag.name} has {bag.stat().st_size} bytes, its meta file recorded {meta.get('bag_bytes')}"
    if digest and meta.get("bag_sha256") != file_digest(bag):
        return f"{bag.name} does not match the SHA-256 its meta file recorded"
    for key, want in (expect or {}).items():
        if meta.get(key) != want:
            return f"{meta_file.name} has {key}={meta.get(key)!r}, not {want!r}"
    return None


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
    overwrite: bool = False,
) -> RecordingSummary:
    """Drive the scenario with the scripted pilot and write every stream to ``out``.

    ``lidar=False`` neither renders nor writes the LiDAR (a radar-only repeat bag is ~1/30 of
    the size: 0.18 GB against 5.4 GB at 600 m with lz4; the radar, odometry and ground truth
    are identical, their random streams being separate from the LiDAR's). An existing ``out``
    (or its meta file) is refused before the drive unless ``overwrite``; the bag and its meta
    file appear at ``out`` only when the drive reached the end (see the module doc).
    """
    out = Path(out)
    spec, length = validate(scenario, length_m, phase)
    check_writable(out)
    check_record_output(out, overwrite)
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
        writer = SimBagWriter(out, sim.extrinsics, topics, cfg.lidar.layout,
                              lidar_width_is_rings=cfg.lidar.width_is_rings, compression=compression,
                              overwrite=overwrite, atomic=True)
        meta_path(writer.path).unlink(missing_ok=True)  # a stale interrupted recording's
        try:
            with tqdm(total=round(sim.path.length, 1), unit="m", desc=f"{scenario} {phase}", disable=not progress,
                      leave=False, mininterval=1.0) as bar:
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
            writer.close(publish=False)  # indexed, still at its temporary name
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    interrupted = bool(stop)
    summary.wall_seconds = time.perf_counter() - start
    summary.sim_seconds = sim.time
    summary.distance_m = sim.distance_m
    summary.reached_end = sim.finished
    meta = _meta(scenario, seed, phase, length, cfg, sim, summary, interrupted)
    tmp_bag = writer.path
    if interrupted or not sim.finished:
        write_json(meta_path(tmp_bag), {**meta, "complete": False}, indent=1)
        if interrupted:
            raise RecordingInterrupted(tmp_bag, summary, out)
        raise RecordError(f"the pilot did not reach the end of {scenario} within {limit:.0f} s "
                          f"(at {sim.progress_m:.1f} of {sim.path.length:.1f} m); {tmp_bag} holds what was "
                          f"driven, {out} was not written")
    _publish(writer, {**meta, "complete": True, "bag_bytes": tmp_bag.stat().st_size,
                      "bag_sha256": file_digest(tmp_bag)})
    return summary


def _publish(writer: SimBagWriter, meta: dict) -> None:
    """The finished bag into place, then its meta file: a bag with a meta file is complete.

    The earlier meta file goes first, so a crash between the renames leaves a bag without
    a meta file (re-recorded), never a new bag described by the old meta.
    """
    final_meta = meta_path(writer.target)
    tmp_meta = partial_path(final_meta)
    write_json(tmp_meta, meta, indent=1)
    try:
        check_bag_output(writer.target, writer.overwrite)  # again: a file may have appeared meanwhile
        check_output(final_meta, overwrite=writer.overwrite, what="bag meta file")
        final_meta.unlink(missing_ok=True)
        writer.publish()
    except (OSError, OutputError) as exc:
        tmp_meta.unlink(missing_ok=True)
        raise RecordError(f"cannot move the finished bag {writer.path} to {writer.target}: {exc}") from None
    replace_into_place(tmp_meta, final_meta)


def _meta(scenario: str, seed: int, phase: str, length: float, cfg: SimConfig, sim: Simulator,
          summary: RecordingSummary, interrupted: bool) -> dict:
    """What ``<bag>.meta.json`` says about the recording (``complete`` and the bag's size and
    digest are added when it is written)."""
    return {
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
