#!/usr/bin/env python3
"""Fuzz the bag and route readers with byte-level corruptions of small valid files (``make fuzz``).

Two inputs are made once. A teach bag comes from ``ltr2 sim record``: ``smoke`` seed 3, 10 m,
with a coarse 30-column LiDAR and 5 Hz sensors so that one full read takes a few tens of ms.
A route database is built from it with ``ltr2 teach`` (ground-truth odometry, fixed
selection). Each case then applies one to three random corruptions to one of the two files:
bit flips, truncation, zeroed ranges, overwritten random bytes, duplicated or deleted
chunks, or inserted random bytes. Positions are biased towards the starts of records and
pages and towards the file's ends, where the structure lives. The case is fed to the readers
in this process:

- bag: ``ltr2_cmr.bagio`` as ``ltr2 teach`` uses it. That means ``Bag`` (open, index,
  topics), every raw message of every topic, ``iter_lidar``, ``iter_radar`` (both forms),
  ``read_odometry`` (``/odom``, ``/ground_truth/odom``), ``read_extrinsics``,
  ``topic_stamps(..., "header")``, and ``lidar_at`` / ``radar_at`` at both ends.
- route: ``ltr2_gtsam.route_db.Route.open(require_complete=True)``, the way a repeat opens
  it, then the metadata, every node (pose, stamp, frame, kind, scan), every edge, the
  odometry, runs, samples, checkpoints, ``content_digest`` and ``info()``. The module has no
  ``verify()``. Its damage detection is SQLite's ``quick_check`` on open, SHA-256 digests of
  meta, nodes, edges and odometry, and an Adler-32 in every scan blob.

How a case is judged:

- rejected: the reader raised one of its documented errors (``FrameError``, whose subclass
  is ``BagError``, for the bag; ``RouteError`` for the route) with a one-line, non-empty
  message.
- failure: any other exception (a traceback for the user), a multi-line message, a case
  that takes longer than ``--timeout-s``, or a silent acceptance (below).
- accepted_identical: the reader accepted the file and everything it returned equals
  what the original file returns. The corruption hit bytes the format does not use (SQLite
  free space, an unused header field, bytes after a bag's index).
- accepted_unprotected (bag only): ROS bag v2 stores no checksums. A corruption that keeps
  the length and lies inside a message's data, or inside a connection record's text, cannot
  be detected by any reader. Such a case counts as a correct acceptance only when the reader
  returned, for every message, exactly the bytes that now sit at that message's place in
  the original layout, with the same connection, the same record time (stored twice, and
  compared by rosbags) and the same message counts. Changed connection text must come from a
  corrupted connection record. Decoding the changed messages may only raise documented
  errors. The original layout is followed through every corruption, so bytes inserted or
  removed elsewhere only move a message. Anything else that differs is a silent acceptance:
  a message that gained or lost bytes, a shifted or misattributed message, a changed count.

Each case has its own seed: case ``i`` of a run uses ``--seed + i``, and that seed alone
fixes the target and the corruption. ``--workdir DIR`` keeps the two inputs and reuses them,
which makes replays exact: ``scripts/fuzz_readers.py --workdir DIR --seed S --cases 1``.
The simulator records the same bag byte for byte, so a bag case replays anywhere; a rebuilt
route differs in its build time, so a route case needs the same workdir. The corrupted
files of failing cases are saved beside the summary.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import io
import json
import random
import shutil
import signal
import struct
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for _src in sorted((ROOT / "src").glob("*/src"), reverse=True):  # run from a checkout without the venv's installs
    if str(_src) not in sys.path:
        sys.path.insert(0, str(_src))

from ltr2_core.validate import number  # noqa: E402

SIM_ARGS = ["--scenario", "smoke", "--seed", "3", "--length", "10", "--set", "lidar.columns=30",
            "--set", "lidar.rate_hz=5", "--set", "radar.rate_hz=5", "--set", "radar.points_budget=60",
            "--set", "base.odom_rate_hz=10"]
TEACH_ARGS = ["--odometry", "topic:/ground_truth/odom", "--selection", "fixed:2,30",
              "--set", "node_target_search_frames=0"]
MUTATIONS = ("bit_flip", "truncate", "zero_range", "overwrite_random", "duplicate_chunk", "delete_chunk",
             "insert_random")
TARGETS = ("bag", "route")
VERDICTS = ("accepted_identical", "accepted_unprotected", "rejected_with_message", "failure")
INFO_FILE_KEYS = ("path", "storage_mb", "mb_per_km")  #: route info() entries about the file, not its content


class CaseTimeout(Exception):
    """A case ran longer than ``--timeout-s`` (a reader that hangs)."""


# ----------------------------------------------------------------------------- inputs


def make_inputs(workdir: Path) -> tuple[Path, Path]:
    """The valid bag and route in ``workdir``, made with ``ltr2 sim record`` / ``ltr2 teach`` unless present."""
    from ltr2_ros.cli import main

    bag, route = workdir / "fuzz_teach.bag", workdir / "fuzz_route.db"
    quiet = io.StringIO()
    if not bag.exists():
        with contextlib.redirect_stdout(quiet):
            rc = main(["sim", "record", *SIM_ARGS, "--out", str(bag), "--quiet"])
        if rc != 0:
            raise SystemExit(f"fuzz_readers: ltr2 sim record failed (exit {rc})")
    if not route.exists():
        with contextlib.redirect_stdout(quiet):
            rc = main(["teach", "--bag", str(bag), "--out", str(route), *TEACH_ARGS, "--quiet"])
        if rc != 0:
            raise SystemExit(f"fuzz_readers: ltr2 teach failed (exit {rc})")
    return bag, route


# ----------------------------------------------------------------------------- corruptions


def _span_length(rng: random.Random, limit: int) -> int:
    """1 to 4096 bytes, log-uniform (single bytes as often as pages), at most ``limit``."""
    return max(1, min(limit, int(2 ** rng.uniform(0, 12))))


def _position(rng: random.Random, n: int, anchors: list[int]) -> int:
    """A byte offset in [0, n): near a structure anchor, near either end, or anywhere."""
    r = rng.random()
    if anchors and r < 0.4:
        return min(n - 1, max(0, rng.choice(anchors) + rng.randrange(-8, 64)))
    if r < 0.55:
        return rng.randrange(min(n, 4096))
    if r < 0.7:
        return max(0, n - 1 - rng.randrange(min(n, 8192)))
    return rng.randrange(n)


Edit = tuple[int, int, int]  #: (position, bytes replaced, bytes put there), in the file as it was then


def corrupt(data: bytes, seed: int, anchors: list[int]) -> tuple[bytes, list[dict], list[Edit]]:
    """``data`` with one to three corruptions drawn from ``seed``.

    Returns the bytes, a description of each corruption, and the edits in the order applied
    (what :func:`map_span` follows a byte range of the original through).
    """
    rng = random.Random(seed)
    out = bytearray(data)
    ops: list[dict] = []
    edits: list[Edit] = []
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        n = len(out)
        if n == 0:
            break
        kind = rng.choice(MUTATIONS)
        pos = _position(rng, n, anchors)
        if kind == "bit_flip":
            bits = [(min(n - 1, pos + rng.randrange(16)), rng.randrange(8)) for _ in range(rng.randint(1, 4))]
            for p, b in bits:
                out[p] ^= 1 << b
            ops.append({"kind": kind, "bits": bits})
            edits += [(p, 1, 1) for p, _ in bits]
            continue
        length = _span_length(rng, n - pos)
        if kind == "truncate":
            del out[pos:]
            length = n - pos
        elif kind == "zero_range":
            out[pos:pos + length] = bytes(length)
        elif kind == "overwrite_random":
            out[pos:pos + length] = rng.randbytes(length)
        elif kind == "duplicate_chunk":
            out[pos:pos] = out[pos:pos + length]
        elif kind == "delete_chunk":
            del out[pos:pos + length]
        else:  # insert_random
            out[pos:pos] = rng.randbytes(length)
        ops.append({"kind": kind, "pos": pos, "length": length})
        inserted = kind in ("duplicate_chunk", "insert_random")
        edits.append((pos, 0 if inserted else length, 0 if kind in ("truncate", "delete_chunk") else length))
    return bytes(out), ops, edits


def map_span(a: int, b: int, edits: list[Edit]) -> tuple[int, int, str]:
    """Where the original's bytes [a, b) are after the edits, and how they were hit:
    ``"intact"``, ``"overwritten"`` (only edits that kept the length) or ``"reshaped"``
    (bytes inserted into it or removed from it: the record around it no longer fits)."""
    how = "intact"
    for p, old, new in edits:
        if old == 0:  # an insertion
            if p <= a:
                a, b = a + new, b + new
            elif p < b:
                return a, b, "reshaped"
        elif p + old <= a:
            a, b = a + new - old, b + new - old
        elif p < b:
            if old != new:
                return a, b, "reshaped"
            how = "overwritten"
    return a, b, how


# ----------------------------------------------------------------------------- fingerprints


def fingerprint(obj: Any) -> Any:
    """A comparable, JSON-able digest of what a reader returned (arrays by dtype, shape, SHA-1)."""
    if isinstance(obj, np.ndarray):
        digest = hashlib.sha1(np.ascontiguousarray(obj).tobytes()).hexdigest()
        return ["ndarray", obj.dtype.str, list(obj.shape), digest]
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return ["bytes", hashlib.sha1(bytes(obj)).hexdigest()]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: fingerprint(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): fingerprint(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [fingerprint(v) for v in obj]
    if isinstance(obj, float):
        return repr(obj)
    if isinstance(obj, np.generic):
        return repr(obj.item())
    return obj if obj is None or isinstance(obj, (str, int, bool)) else repr(obj)


# ----------------------------------------------------------------------------- bag


def _u32(data: bytes, p: int) -> int:
    return struct.unpack_from("<I", data, p)[0]


def _header_fields(data: bytes, start: int, end: int) -> dict[str, bytes]:
    fields, p = {}, start
    while p < end:
        size = _u32(data, p)
        name, _, value = data[p + 4:p + 4 + size].partition(b"=")
        fields[name.decode()] = value
        p += 4 + size
    return fields


def _records(data: bytes, start: int, end: int) -> Iterator[tuple[int, dict[str, bytes], int, int, int]]:
    """(record start, header fields, data start, data end, record end) of the records in a range."""
    p = start
    while p < end:
        hlen = _u32(data, p)
        fields = _header_fields(data, p + 4, p + 4 + hlen)
        dlen = _u32(data, p + 4 + hlen)
        d0 = p + 8 + hlen
        yield p, fields, d0, d0 + dlen, d0 + dlen
        p = d0 + dlen


@dataclasses.dataclass
class BagLayout:
    """Where the original bag keeps what (uncompressed chunks, as the simulator writes them)."""

    message_spans: dict[int, list[tuple[int, int]]]  #: connection id -> data span of each message, in time order
    connection_spans: dict[int, list[tuple[int, int]]]  #: connection id -> its connection records (all copies)
    anchors: list[int]  #: record starts: where corruptions are most interesting


def bag_layout(data: bytes) -> BagLayout:
    """Parse the original bag's records (ROS bag v2.0) into a :class:`BagLayout`."""
    magic = b"#ROSBAG V2.0\n"
    if not data.startswith(magic):
        raise SystemExit("fuzz_readers: the recorded bag is not a ROS bag v2.0")
    msgs: dict[int, list[tuple[int, int, int]]] = {}  # conn -> (time ns, data start, data end)
    conns: dict[int, list[tuple[int, int]]] = {}
    anchors: list[int] = []
    for rec, fields, d0, d1, rec_end in _records(data, len(magic), len(data)):
        anchors.append(rec)
        op = fields.get("op", b"\0")[0]
        if op == 0x05:  # chunk
            if fields.get("compression") != b"none":
                raise SystemExit("fuzz_readers: the recorded bag has compressed chunks; record it uncompressed")
            for r2, f2, e0, e1, r2_end in _records(data, d0, d1):
                anchors.append(r2)
                op2 = f2["op"][0]
                if op2 == 0x02:
                    sec, nsec = struct.unpack("<II", f2["time"])
                    msgs.setdefault(_u32(f2["conn"], 0), []).append((sec * 10**9 + nsec, e0, e1))
                elif op2 == 0x07:
                    conns.setdefault(_u32(f2["conn"], 0), []).append((r2, r2_end))
        elif op == 0x07:
            conns.setdefault(_u32(fields["conn"], 0), []).append((rec, rec_end))
    spans = {c: [(a, b) for _, a, b in sorted(v, key=lambda m: m[0])] for c, v in msgs.items()}
    return BagLayout(spans, conns, anchors)


def read_bag(path: Path, sensors: Any) -> dict:
    """Everything the bag readers return for ``path``, as ``ltr2 teach`` reads a bag (raises on damage)."""
    from ltr2_cmr import bagio

    lidar, radar = sensors.lidar, sensors.radar
    with bagio.Bag(path) as b:
        index = {t: (ti.msgtype, fingerprint(ti.stamps_ns)) for t, ti in b.index().items()}
        conns = {c.id: (c.topic, c.msgtype, c.msgdef.data, c.digest) for c in b.reader.connections}
        raw: dict[int, list[tuple[int, bytes]]] = {}
        for topic in b.topics:
            for conn, t_ns, data in b.raw_messages(topic):
                raw.setdefault(conn.id, []).append((int(t_ns), bytes(data)))
        for msgs in raw.values():
            msgs.sort(key=lambda m: m[0])
        decoded = {
            "lidar": list(bagio.iter_lidar(b, lidar)),
            "radar_pcl": list(bagio.iter_radar(b, radar, "pcl")),
            "radar_pcl2": list(bagio.iter_radar(b, radar, "pcl2")),
            "odom": bagio.read_odometry(b, "/odom"),
            "ground_truth": bagio.read_odometry(b, "/ground_truth/odom"),
            "extrinsics": bagio.read_extrinsics(b, "base_link"),
            "lidar_header_stamps": bagio.topic_stamps(b, lidar.topic, source="header"),
            "radar_header_stamps": bagio.topic_stamps(b, radar.topic, source="header"),
            "lidar_ends": [bagio.lidar_at(b, lidar, 0), bagio.lidar_at(b, lidar, -1)],
            "radar_ends": [bagio.radar_at(b, radar, 0), bagio.radar_at(b, radar, -1, "pcl2")],
        }
    return {"index": index, "connections": conns, "raw": raw, "decoded": fingerprint(decoded)}


def judge_bag(original: dict, got: dict, mutated: bytes, edits: list[Edit], layout: BagLayout) -> tuple[str, str]:
    """Verdict on a corrupted bag the readers accepted: (verdict, why)."""
    same_raw = got["raw"] == original["raw"]
    if same_raw and got["connections"] == original["connections"] and got["index"] == original["index"]:
        if got["decoded"] == original["decoded"]:
            return "accepted_identical", ""
        return "failure", "same bytes and connections, different decoded content"
    if set(got["connections"]) != set(original["connections"]):
        return "failure", f"silent acceptance: connection ids {sorted(got['connections'])}"
    for cid, info in got["connections"].items():
        hits = {map_span(a, b, edits)[2] for a, b in layout.connection_spans.get(cid, [])}
        if info != original["connections"][cid] and hits <= {"intact", "reshaped"}:
            return "failure", f"silent acceptance: connection {cid} changed, its records {' and '.join(sorted(hits))}"
    if set(got["raw"]) != set(original["raw"]):
        return "failure", f"silent acceptance: messages on connections {sorted(got['raw'])}"
    for cid, msgs in got["raw"].items():
        want = original["raw"][cid]
        if len(msgs) != len(want):
            return "failure", f"silent acceptance: connection {cid} has {len(msgs)} messages, not {len(want)}"
        spans = layout.message_spans[cid]
        for k, ((t, data), (t0, data0)) in enumerate(zip(msgs, want, strict=True)):
            if t != t0:
                return "failure", f"silent acceptance: message {k} of connection {cid} moved to t={t} ns"
            if data == data0:
                continue
            a, b, how = map_span(*spans[k], edits)
            if how == "reshaped":
                return "failure", f"silent acceptance: message {k} of connection {cid} lost or gained bytes"
            if data != mutated[a:b]:
                return "failure", f"message {k} of connection {cid}: bytes that are not at its place in the file"
    return "accepted_unprotected", ""


# ----------------------------------------------------------------------------- route


def read_route(path: Path) -> dict:
    """Everything ``Route`` returns for ``path`` opened as a repeat opens it (raises on damage)."""
    from ltr2_gtsam.route_db import Route

    with Route.open(path, require_complete=True) as r:
        out = {
            "metadata": r.metadata, "schema": r.schema_version, "complete": r.complete,
            "node_ids": r.node_ids, "poses": r.poses, "stamps": r.stamps, "frames": r.frame_indices,
            "kinds": r.kinds, "scan_points": r.scan_points, "edges": r.edges,
            "scans": [r.scan(int(i)) for i in r.node_ids], "node_poses": [r.pose(int(i)) for i in r.node_ids],
            "odometry": r.odometry(), "runs": r.runs(), "samples": r.samples(), "checkpoints": r.checkpoints(),
            "active_checkpoint": r.active_checkpoint(), "content_digest": r.content_digest,
            "length_m": r.length_m, "odometry_length_m": r.odometry_length_m, "scan_bytes": r.scan_bytes,
            "info": {k: v for k, v in r.info().items() if k not in INFO_FILE_KEYS},
        }
    return fingerprint(out)


def route_anchors(data: bytes) -> list[int]:
    """SQLite page starts (the page size is in the file header) and the header itself."""
    page = struct.unpack_from(">H", data, 16)[0] if len(data) >= 18 else 4096
    page = 65536 if page == 1 else page
    return [0, 16, 28, 60, *range(page, len(data), page)]


# ----------------------------------------------------------------------------- cases


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raise :class:`CaseTimeout` in the block after ``seconds`` (SIGALRM; main thread only)."""
    def on_alarm(signum: int, frame: Any) -> None:
        raise CaseTimeout(f"no answer within {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _where(exc: BaseException) -> str:
    """The innermost frame of the traceback inside this repository, else the innermost one."""
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if str(ROOT / "src") in f.filename]
    f = (ours or frames or [None])[-1]
    return f"{Path(f.filename).name}:{f.lineno} in {f.name}" if f else "?"


class Fuzzer:
    """The two inputs, what their readers return, and one case at a time."""

    def __init__(self, bag: Path, route: Path, scratch: Path, timeout_s: float) -> None:
        from ltr2_core.frames import FrameError
        from ltr2_gtsam.route_db import RouteError
        from ltr2_sim.config import load_sim_config

        self.sensors = load_sim_config()
        self.errors: dict[str, type[Exception]] = {"bag": FrameError, "route": RouteError}
        self.data = {"bag": bag.read_bytes(), "route": route.read_bytes()}
        self.layout = bag_layout(self.data["bag"])
        self.anchors = {"bag": self.layout.anchors, "route": route_anchors(self.data["route"])}
        self.case_path = {"bag": scratch / "case.bag", "route": scratch / "case.db"}
        self.timeout_s = timeout_s
        self.readers: dict[str, Callable[[Path], Any]] = {"bag": lambda p: read_bag(p, self.sensors),
                                                          "route": read_route}
        self.original = {t: self.readers[t](self.case_copy(t, self.data[t])) for t in TARGETS}

    def case_copy(self, target: str, data: bytes) -> Path:
        path = self.case_path[target]
        for side in (path.with_name(path.name + s) for s in ("-wal", "-shm", "-journal")):
            side.unlink(missing_ok=True)
        path.write_bytes(data)
        return path

    def run(self, seed: int, targets: tuple[str, ...]) -> dict:
        """One case: corrupt the target chosen by ``seed``, read it, judge it."""
        # a stream of its own: the corruption's generator starts from the plain seed
        target = targets[random.Random(f"target:{seed}").randrange(len(targets))]
        mutated, ops, edits = corrupt(self.data[target], seed, self.anchors[target])
        case = {"seed": seed, "target": target, "corruptions": ops}
        path = self.case_copy(target, mutated)
        try:
            with time_limit(self.timeout_s), warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                got = self.readers[target](path)
        except self.errors[target] as exc:
            msg = str(exc)
            if not msg.strip() or "\n" in msg:
                return {**case, "verdict": "failure", "error": f"{type(exc).__name__} message not one line: {msg!r}"}
            return {**case, "verdict": "rejected_with_message", "error": f"{type(exc).__name__}: {msg}"}
        except Exception as exc:  # noqa: BLE001 - what the fuzzer looks for
            return {**case, "verdict": "failure", "error": f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}",
                    "where": _where(exc)}
        if target == "route":
            verdict, why = ("accepted_identical", "") if got == self.original["route"] else (
                "failure", "silent acceptance: the route reads differently and no error was raised")
        else:
            verdict, why = judge_bag(self.original["bag"], got, mutated, edits, self.layout)
        return {**case, "verdict": verdict, **({"error": why} if why else {})}


def _rejection_kind(error: str) -> str:
    """A rejection message without its numbers and paths, to count the kinds of rejection."""
    head = error.split(": ", 1)[0]
    text = error.split(": ", 1)[-1]
    for token in text.split():
        if "/" in token or any(ch.isdigit() for ch in token):
            text = text.replace(token, "#")
    return f"{head}: {text[:90]}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 epilog="Replay a failing case: --workdir DIR --seed SEED --cases 1")
    ap.add_argument("--seconds", type=number(float, gt=0), default=60.0, help="time budget for the cases (s)")
    ap.add_argument("--cases", type=number(int, ge=0), default=0, help="stop after this many cases (0: time only)")
    ap.add_argument("--seed", type=number(int, ge=0), default=0, help="seed of the first case (case i: SEED + i)")
    ap.add_argument("--targets", default="bag,route", help="comma-separated: bag, route")
    ap.add_argument("--workdir", type=Path, default=None,
                    help="keep the valid inputs here and reuse them (exact replays); default: a temporary folder")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "fuzz" / "readers.json", help="JSON summary")
    ap.add_argument("--timeout-s", type=number(float, gt=0), default=10.0, help="a case taking longer is a failure")
    ap.add_argument("--save-failures", type=number(int, ge=0), default=20,
                    help="keep the corrupted files of the first N failing cases beside the summary")
    ap.add_argument("--quiet", action="store_true", help="only the summary line")
    args = ap.parse_args(argv)
    targets = tuple(t.strip() for t in args.targets.split(",") if t.strip())
    if not targets or any(t not in TARGETS for t in targets):
        ap.error(f"--targets: {args.targets!r}; use bag, route or both (comma-separated)")

    tmp = Path(tempfile.mkdtemp(prefix="ltr2-fuzz-"))
    try:
        workdir = args.workdir or tmp
        workdir.mkdir(parents=True, exist_ok=True)
        t_setup = time.perf_counter()
        bag, route = make_inputs(workdir)
        fuzzer = Fuzzer(bag, route, tmp, args.timeout_s)
        setup_s = time.perf_counter() - t_setup
        counts = {t: Counter() for t in targets}
        failures: list[dict] = []
        rejections: Counter = Counter()
        saved = args.out.parent / "failures"
        t0 = time.perf_counter()
        n = 0
        while (args.cases == 0 or n < args.cases) and time.perf_counter() - t0 < args.seconds:
            result = fuzzer.run(args.seed + n, targets)
            n += 1
            counts[result["target"]][result["verdict"]] += 1
            if result["verdict"] == "rejected_with_message":
                rejections[f"{result['target']}: {_rejection_kind(result['error'])}"] += 1
            elif result["verdict"] == "failure":
                if len(failures) < args.save_failures:
                    saved.mkdir(parents=True, exist_ok=True)
                    suffix = ".bag" if result["target"] == "bag" else ".db"
                    mutated, _, _ = corrupt(fuzzer.data[result["target"]], result["seed"],
                                            fuzzer.anchors[result["target"]])
                    result["file"] = str(saved / f"seed-{result['seed']}{suffix}")
                    Path(result["file"]).write_bytes(mutated)
                failures.append(result)
                if not args.quiet:
                    print(f"FAILURE seed {result['seed']} ({result['target']}): {result['error']}"
                          + (f" [{result['where']}]" if "where" in result else ""), flush=True)
        elapsed = time.perf_counter() - t0
        total = Counter()
        for c in counts.values():
            total.update(c)
        summary = {
            "cases": n, "seconds": round(elapsed, 2), "cases_per_second": round(n / elapsed, 1) if elapsed else None,
            "first_seed": args.seed, "setup_s": round(setup_s, 1),
            **{v: total[v] for v in VERDICTS[:3]}, "failure_count": total["failure"],
            "by_target": {t: {v: counts[t][v] for v in VERDICTS} for t in targets},
            "rejections": dict(rejections.most_common(25)),
            "failures": failures,
            "inputs": {t: {"path": str(p) if args.workdir else p.name, "bytes": len(fuzzer.data[t]),
                           "sha256": hashlib.sha256(fuzzer.data[t]).hexdigest()}
                       for t, p in (("bag", bag), ("route", route))},
            "replay": "scripts/fuzz_readers.py --workdir DIR --seed SEED --cases 1",
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=2) + "\n")
        if not args.quiet:
            for t in targets:
                print(f"  {t:5s} " + ", ".join(f"{counts[t][v]} {v}" for v in VERDICTS))
        print(f"fuzz_readers: {n} cases in {elapsed:.1f} s: {total['accepted_identical']} accepted identical, "
              f"{total['accepted_unprotected']} accepted unprotected, {total['rejected_with_message']} rejected "
              f"with a message, {total['failure']} failures; summary {args.out}")
        return 1 if total["failure"] else 0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
