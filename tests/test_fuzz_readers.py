"""The readers against corrupted files: scripts/fuzz_readers.py (``make fuzz``) and what it found.

The fuzzer's two valid inputs (a 10 m ``smoke`` teach bag with a coarse LiDAR, recorded
with ``ltr2 sim record``, and its route from ``ltr2 teach``) are made once for the module.
A fixed-seed run of 600 cases (about 7 s) must end with zero failures, and the judge must
tell bytes the bag format cannot protect from a reader returning what is not in the file.
Each defect the fuzzer found has its own test, with the corruption written out by hand:

- rosbags' own errors (``ReaderError``, a bare ``AssertionError``, a ``KeyError`` for an
  unknown connection) escaped ``bagio`` while it iterated messages;
- a corrupted connection id in the bag's index left its topic silently empty;
- a message record naming another connection, or claiming more bytes than it holds, was
  read as it claimed;
- a zero quaternion in ``/tf_static`` or ``/odom`` raised scipy's ``ValueError``;
- a type definition that failed to parse gave a message of many lines;
- a route whose meta key was damaged in the table (not in its index) opened with the key
  changed, because the meta digest reads the rows through the index.
"""

from __future__ import annotations

import importlib.util
import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_fuzzer():
    spec = importlib.util.spec_from_file_location("fuzz_readers", ROOT / "scripts" / "fuzz_readers.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve the module's annotations through it
    spec.loader.exec_module(module)
    return module


fuzz = _load_fuzzer()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(workdir, bag, route): the fuzzer's valid inputs, made once."""
    workdir = tmp_path_factory.mktemp("fuzz")
    bag, route = fuzz.make_inputs(workdir)
    return workdir, bag, route


@pytest.mark.integration
def test_a_fixed_seed_run_has_no_failures(inputs, tmp_path, capsys):
    workdir, _, _ = inputs
    out = tmp_path / "summary.json"
    rc = fuzz.main(["--cases", "600", "--seed", "1000", "--workdir", str(workdir), "--out", str(out)])
    summary = json.loads(out.read_text())
    assert summary["failures"] == [], summary["failures"][:3]
    assert rc == 0 and summary["failure_count"] == 0
    assert summary["cases"] == 600
    assert summary["cases"] == sum(summary[v] for v in ("accepted_identical", "accepted_unprotected",
                                                         "rejected_with_message"))
    # both readers saw both outcomes: the corruptions are neither all fatal nor all harmless
    for target in ("bag", "route"):
        counts = summary["by_target"][target]
        assert counts["rejected_with_message"] > 50 and counts["accepted_identical"] > 0, (target, counts)
    assert summary["by_target"]["bag"]["accepted_unprotected"] > 0
    assert "fuzz_readers: 600 cases in" in capsys.readouterr().out


@pytest.mark.integration
def test_a_case_replays_from_its_seed(inputs, tmp_path):
    workdir, _, _ = inputs
    runs = []
    for name in ("a.json", "b.json"):
        assert fuzz.main(["--cases", "1", "--seed", "1234", "--workdir", str(workdir), "--out", str(tmp_path / name),
                          "--quiet"]) == 0
        runs.append(json.loads((tmp_path / name).read_text()))
    assert runs[0]["by_target"] == runs[1]["by_target"] and runs[0]["rejections"] == runs[1]["rejections"]
    assert runs[0]["inputs"] == runs[1]["inputs"]


def test_the_budget_flags_are_checked(capsys):
    with pytest.raises(SystemExit) as exc:
        fuzz.main(["--seconds", "nan"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--seconds" in err and "finite" in err


# ----------------------------------------------------------------------------- what the fuzzer found


def corrupted(bag: Path, tmp_path: Path, edit) -> Path:
    """A copy of ``bag`` changed by ``edit(bytearray, layout)``."""
    data = bytearray(bag.read_bytes())
    edit(data, fuzz.bag_layout(bytes(data)))
    out = tmp_path / "corrupted.bag"
    out.write_bytes(bytes(data))
    return out


TF, ODOM = 3, 2  # connection ids of /tf and /odom in the recorded bag (the topics fixture checks them)


def _field(data: bytes, start: int, end: int, name: bytes) -> int:
    """Offset of a record header field's value (``name=`` found in [start, end))."""
    p = bytes(data).find(name + b"=", start, end)
    assert p >= 0, name
    return p + len(name) + 1


@pytest.fixture(scope="module")
def topics(inputs) -> dict[str, int]:
    from ltr2_cmr import bagio

    with bagio.Bag(inputs[1]) as b:
        ids = {c.topic: c.id for c in b.reader.connections}
    assert ids["/tf"] == TF and ids["/odom"] == ODOM
    return ids


@pytest.mark.integration
def test_an_unknown_connection_id_in_the_index_is_an_error_not_an_empty_topic(inputs, tmp_path, topics):
    from ltr2_cmr import bagio

    def edit(data: bytearray, layout) -> None:
        start, end = layout.connection_spans[ODOM][-1]  # the index's copy, read at open
        data[_field(data, start, end, b"conn") + 2] = 4  # connection 2 -> 262146

    path = corrupted(inputs[1], tmp_path, edit)
    with pytest.raises(bagio.BagError, match=r"messages of connection\(s\) 2 that its index does not define") as exc:
        bagio.Bag(path)
    assert "\n" not in str(exc.value)


@pytest.mark.integration
def test_rosbags_errors_while_reading_are_bag_errors(inputs, tmp_path, topics):
    from ltr2_cmr import bagio
    from ltr2_sim.config import load_sim_config

    def edit(data: bytearray, layout) -> None:
        d0, _ = layout.message_spans[topics["/rslidar_points"]][5]
        hdr = d0 - 4 - 38 - 4  # the record's header length field (op, conn, time: 38 bytes)
        assert struct.unpack_from("<I", data, hdr)[0] == 38
        data[hdr:hdr + 4] = struct.pack("<I", 0xFFFFFF)

    path = corrupted(inputs[1], tmp_path, edit)
    with bagio.Bag(path) as b:
        with pytest.raises(bagio.BagError, match="cannot read /rslidar_points .*the bag is damaged"):
            list(bagio.iter_lidar(b, load_sim_config().lidar))


@pytest.mark.integration
def test_a_message_naming_another_connection_is_an_error(inputs, tmp_path, topics):
    from ltr2_cmr import bagio

    def edit(data: bytearray, layout) -> None:
        d0, _ = layout.message_spans[ODOM][10]
        rec = d0 - 4 - 38 - 4
        p = _field(data, rec + 4, d0, b"conn")
        assert struct.unpack_from("<I", data, p)[0] == ODOM
        data[p:p + 4] = struct.pack("<I", TF)

    path = corrupted(inputs[1], tmp_path, edit)
    with bagio.Bag(path) as b:
        with pytest.raises(bagio.BagError, match="indexed on /odom names connection 3"):
            list(b.raw_messages("/odom"))
        assert len(list(b.raw_messages("/tf"))) == 92  # the other topic is intact


@pytest.mark.integration
def test_a_message_claiming_more_bytes_than_its_record_is_an_error(inputs, tmp_path):
    from ltr2_cmr import bagio

    def edit(data: bytearray, layout) -> None:
        d0, d1 = layout.message_spans[TF][18]
        data[d0 - 4:d0] = struct.pack("<I", d1 - d0 + 500)  # runs into the records after it

    path = corrupted(inputs[1], tmp_path, edit)
    with bagio.Bag(path) as b:
        with pytest.raises(bagio.BagError, match="/tf message at t=.* claims 593 bytes, more than its record holds"):
            list(b.raw_messages("/tf"))


@pytest.mark.integration
@pytest.mark.parametrize("topic", ["/tf_static", "/odom"])
def test_a_zero_quaternion_is_a_bag_error(inputs, tmp_path, topic):
    """The pose's quaternion zeroed in place (serialised again, the same length)."""
    from ltr2_cmr import bagio

    with bagio.Bag(inputs[1]) as b:
        conn, _, raw = next(b.raw_messages(topic))
        msg = b.deserialize(conn, raw)
        q = msg.transforms[0].transform.rotation if topic == "/tf_static" else msg.pose.pose.orientation
        q.x = q.y = q.z = q.w = 0.0
        new = bytes(b.store.serialize_ros1(msg, conn.msgtype))
    assert len(new) == len(raw)

    def edit(data: bytearray, layout) -> None:
        d0, d1 = layout.message_spans[conn.id][0]
        data[d0:d1] = new

    path = corrupted(inputs[1], tmp_path, edit)
    with pytest.raises(bagio.BagError, match="quaternion \\[0.0, 0.0, 0.0, 0.0\\] is not a rotation"):
        if topic == "/tf_static":
            bagio.read_extrinsics(path)
        else:
            bagio.read_odometry(path, topic)


@pytest.mark.integration
def test_a_definition_that_fails_to_parse_is_one_line(inputs, tmp_path, topics):
    from ltr2_cmr import bagio
    from ltr2_sim.config import load_sim_config

    def edit(data: bytearray, layout) -> None:
        start, end = layout.connection_spans[topics["/rslidar_points"]][-1]
        p = _field(data, start, end, b"type")
        data[p:p + 2] = b"\0\0"  # \0\0nsor_msgs/PointCloud2: not in the store, its definition is parsed

    path = corrupted(inputs[1], tmp_path, edit)
    with bagio.Bag(path) as b:
        with pytest.raises(bagio.BagError, match="cannot parse the definition") as exc:
            next(bagio.iter_lidar(b, load_sim_config().lidar))
    assert "\n" not in str(exc.value) and len(str(exc.value)) < 400


@pytest.mark.integration
def test_a_meta_key_damaged_in_the_table_does_not_change_the_route(inputs, tmp_path):
    """The key lives twice: in the table's row (with its value) and in the key's index."""
    from ltr2_gtsam.route_db import Route, RouteError

    route = inputs[2]
    with Route.open(route, require_complete=True) as r:
        meta = r.metadata
    data = bytearray(route.read_bytes())
    p = bytes(data).find(b'selection_method"fixed:2,30"')  # the table's row: key then value
    assert p >= 0 and bytes(data).count(b"selection_method") >= 2  # the index has its own copy
    data[p + 3] ^= 0x20  # selEction_method
    damaged = tmp_path / "damaged.db"
    damaged.write_bytes(bytes(data))
    try:
        with Route.open(damaged, require_complete=True) as r:
            assert r.metadata == meta
            assert r.info()["selection"] == "fixed:2,30"
    except RouteError as exc:  # rejecting it is as good
        assert "damaged" in str(exc) and "\n" not in str(exc)


@pytest.mark.integration
def test_the_judge_tells_unprotected_bytes_from_a_silent_acceptance(inputs, tmp_path):
    """A message whose bytes changed where a corruption overwrote them is what the format
    cannot protect; the same change with no corruption there, or with the message's bytes
    reshaped by an insertion, is a reader returning what is not in the file."""
    import copy

    from ltr2_sim.config import load_sim_config

    data = inputs[1].read_bytes()
    layout = fuzz.bag_layout(data)
    original = fuzz.read_bag(inputs[1], load_sim_config())
    a, b = layout.message_spans[TF][5]
    mutated = bytearray(data)
    mutated[a + 10] ^= 0xFF
    got = copy.deepcopy(original)
    t, _ = got["raw"][TF][5]
    got["raw"][TF][5] = (t, bytes(mutated[a:b]))
    assert fuzz.judge_bag(original, got, bytes(mutated), [(a + 10, 1, 1)], layout)[0] == "accepted_unprotected"
    elsewhere = bytearray(data)
    elsewhere[a + 5000] ^= 0xFF  # the file changed elsewhere, the message's bytes are the original's
    verdict, why = fuzz.judge_bag(original, got, bytes(elsewhere), [(a + 5000, 1, 1)], layout)
    assert verdict == "failure" and "not at its place" in why
    verdict, why = fuzz.judge_bag(original, got, bytes(mutated), [(a + 10, 0, 3)], layout)
    assert verdict == "failure" and "lost or gained bytes" in why
    # an insertion before the message only moves it
    moved = bytes(data[:a - 100]) + b"xyz" + bytes(mutated[a - 100:])
    assert fuzz.judge_bag(original, got, moved, [(a - 100, 0, 3), (a + 13, 1, 1)], layout)[0] == "accepted_unprotected"
    assert fuzz.judge_bag(original, copy.deepcopy(original), data, [], layout)[0] == "accepted_identical"


@pytest.mark.integration
def test_the_layout_parser_reads_the_recorded_bag(inputs, topics):
    """What the unprotected-bytes judgement relies on: every message's data span."""
    from ltr2_cmr import bagio

    data = inputs[1].read_bytes()
    layout = fuzz.bag_layout(data)
    with bagio.Bag(inputs[1]) as b:
        for topic, cid in topics.items():
            raws = [bytes(raw) for _, _, raw in b.raw_messages(topic)]
            assert [data[a:z] for a, z in layout.message_spans[cid]] == raws, topic
    assert np.all(np.diff(layout.anchors) > 0)
