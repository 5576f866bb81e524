"""``graspq record`` and ``graspq replay`` against a real router: MCAP layout, JSON Schemas, kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema
import msgpack
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer

from common.messages import ENCODING, Forces, Joints, Pose, pack, unpack_map
from services.recorder import schemas
from services.recorder.mcapio import NotRecordable, Reading, from_json, to_json
from tests.helpers import Proc, client, query_map, wait_for

pytestmark = [pytest.mark.core, pytest.mark.timeout(120)]

RIG = "rec"
ROOT = Path(__file__).resolve().parent.parent
STREAMS = ("hand/joints", "tactile/forces", "tracker/pose")


def messages(stamp: float, seq: int) -> dict[str, bytes]:
    """One message per stream, as the device services encode them."""
    q = [0.01 * (seq % 50) + 0.001 * i for i in range(16)]
    forces = {"index": [0.1 * seq, -0.5, 1.25], "thumb": [0.0, 0.2, 2.0 + 1e-9 * seq]}
    return {
        "hand/joints": Joints(stamp, seq, q, temperature=[30.5] * 16, status={"servo": True}).encode(),
        "tactile/forces": Forces(stamp, seq, forces, overload={"index": False, "thumb": False}).encode(),
        "tracker/pose": Pose(stamp, seq, [0.36, -0.05, 0.24], [0.9659258, 0.0, 0.258819, 0.0]).encode(),
    }


def validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads(schemas.load(name)[1]))


# without a network ------------------------------------------------------------------------
def test_json_round_trip_gives_back_the_msgpack_bytes() -> None:
    for path, payload in messages(1797490008.123456, 7).items():
        converted = to_json(payload)
        assert json.loads(converted.data) == unpack_map(payload), path
        assert converted.publish_time == round(1797490008.123456 * 1e9) and converted.sequence == 7
        assert from_json(converted.data) == payload  # a replayed message is the one recorded
    restamped = unpack_map(from_json(to_json(messages(100.0, 1)["tracker/pose"]).data, stamp_offset=50.0))
    assert restamped["stamp"] == 150.0
    scaled = unpack_map(from_json(to_json(messages(104.0, 1)["tracker/pose"]).data, 50.0, 0.5, 100.0))
    assert scaled["stamp"] == pytest.approx(152.0)
    plain = to_json(pack({"on": True}))  # a map without stamp or seq is kept, without times
    assert plain.publish_time is None and plain.sequence == 0
    assert to_json(pack({"v": 1, "stamp": 1.0, "seq": 2**32 + 5})).sequence == 5


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1garbage", "not_msgpack"),
        (b"on", "not_msgpack"),
        (msgpack.packb([1, 2, 3]), "not_msgpack"),
        (pack({"v": 1, "stamp": float("nan"), "seq": 0}), "not_json"),
        (pack({"v": 1, "stamp": 1.0, "seq": 0, "blob": b"\x00\x01"}), "not_json"),
    ],
)
def test_payloads_json_cannot_carry_are_refused_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(NotRecordable) as err:
        to_json(payload)
    assert err.value.reason == reason


def test_every_schema_file_is_a_valid_schema_and_each_key_finds_its_own() -> None:
    files = sorted(schemas.SCHEMA_DIR.rglob("*.json"))
    assert len(files) >= 8
    for file in files:
        jsonschema.Draft202012Validator.check_schema(json.loads(file.read_text()))
    assert schemas.schema_name("tactile/forces") == "tactile/forces"
    assert schemas.schema_name("tracker/hand") == "tracker/pose"  # another receiver is a Pose
    assert schemas.schema_name("hand/target/result") == "hand/target/result"
    assert schemas.schema_name("something/else") == schemas.FALLBACK
    assert schemas.key_path("graspq/lab/quality/metrics") == "quality/metrics"


def test_schemas_accept_the_messages_and_refuse_broken_ones() -> None:
    for path, payload in messages(1797490008.5, 3).items():
        validator(schemas.schema_name(path)).validate(unpack_map(payload))
    joints = unpack_map(messages(1.0, 1)["hand/joints"])
    bad = [
        ("hand/joints", {**joints, "position": joints["position"][:15]}),
        ("hand/joints", {k: v for k, v in joints.items() if k != "stamp"}),
        ("tactile/forces", {"v": 1, "stamp": 1.0, "seq": 0, "fingers": {"pinky": [0, 0, 1]}}),
        ("tracker/pose", {"v": 1, "stamp": 1.0, "seq": -1, "position": [0, 0, 0], "orientation": [1, 0, 0, 0]}),
        ("quality/metrics", {"v": 1, "stamp": 1.0, "seq": 0, "unit": {"q_lrw": 0.1, "force_closure": True}}),
        ("experiment/events", {"v": 1, "stamp": 1.0, "seq": 0, "event": "lunch"}),
    ]
    for path, obj in bad:
        assert not validator(path).is_valid(obj), (path, obj)
    event = {"v": 1, "stamp": 1.0, "seq": 0, "event": "hold_start", "grasp": "tripod", "trial": 2}
    validator("experiment/events").validate(event)


# with a router ----------------------------------------------------------------------------
def start_recorder(router: str, out: Path, *flags: str) -> Proc:
    """``graspq record`` as a user runs it, returned once it is subscribed."""
    proc = Proc("-m", "common.cli", "record", "-o", str(out), "--rig", RIG, "--connect", router, *flags)
    with client(router) as session:

        def running() -> bool:
            if proc.popen.poll() is not None:
                raise RuntimeError(f"graspq record exited: {proc.output()}")
            try:
                replies = query_map(session, f"graspq/{RIG}/recorder/status", 1.0)
            except RuntimeError:
                return False
            return bool(replies) and replies[0]["state"] == "running"

        try:
            wait_for(running, timeout=30)
        except BaseException:
            proc.stop()
            raise
    return proc


def probe(session: zenoh.Session) -> None:
    """Put on a probe key until the recorder has one: the route from this session to it is up."""

    def recorded() -> bool:
        session.put(f"graspq/{RIG}/test/probe", pack({"v": 1, "stamp": time.time(), "seq": 0}))
        status = query_map(session, f"graspq/{RIG}/recorder/status", 1.0)[0]
        return int(status["recording"]["messages"]) > 0

    wait_for(recorded, timeout=20, step=0.1)


def publish(session: zenoh.Session, n: int, stamp0: float, step: float = 0.002) -> dict[str, list[bytes]]:
    """``n`` messages on each stream, ``step`` s apart in stamp and in time; returns them per stream."""
    enc = zenoh.Encoding(ENCODING)
    block = zenoh.CongestionControl.BLOCK
    pubs = {p: session.declare_publisher(f"graspq/{RIG}/{p}", encoding=enc, congestion_control=block) for p in STREAMS}
    sent: dict[str, list[bytes]] = {p: [] for p in STREAMS}
    for seq in range(n):
        for path, payload in messages(stamp0 + step * seq, seq).items():
            pubs[path].put(payload)
            sent[path].append(payload)
        time.sleep(step)
    for pub in pubs.values():
        pub.undeclare()
    return sent


def read(path: Path) -> tuple[dict[str, list[Any]], Any]:
    """Messages per topic of a finished file, and its summary (read through its index)."""
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        by_topic: dict[str, list[Any]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((schema, channel, message))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return by_topic, (summary, metadata)


def test_record_then_replay_gives_the_same_messages(router: str, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    n = 300
    stamp0 = time.time() - 10.0  # stamped 10 s before receipt: a source clock behind the recorder's
    with start_recorder(router, out, "--progress", "0.2") as rec, client(router) as session:
        probe(session)
        sent = publish(session, n, stamp0)
        session.put(f"graspq/{RIG}/hand/servo", pack({"on": True}))  # a command: recorded, never replayed
        session.put(f"graspq/{RIG}/tactile/forces", b"\x00garbage")
        session.put(f"graspq/{RIG}/tactile/forces", pack({"v": 1, "stamp": 1.0, "seq": 0, "x": float("inf")}))

        def all_in() -> bool:
            status = query_map(session, f"graspq/{RIG}/recorder/status", 1.0)[0]
            return (
                int(status["recording"]["messages"]) >= 1 + 3 * n + 1
                and sum(status["counters"]["dropped"].values()) >= 2
            )

        wait_for(all_in, timeout=30, step=0.1)
        os.kill(rec.pid, signal.SIGINT)
        assert rec.popen.wait(20) == 0
        log = rec.output()
    assert "messages" in log and "drops" in log and "MB" in log  # the progress line

    by_topic, (summary, metadata) = read(out)
    assert summary is not None and summary.statistics.chunk_count >= 1  # finished: summary and index
    for path in STREAMS:
        got = by_topic[f"graspq/{RIG}/{path}"]
        assert len(got) == n, path
        for (schema, channel, message), payload in zip(got, sent[path], strict=True):
            original = unpack_map(payload)
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            assert schema.data == schemas.load(path)[1] and channel.metadata["key"] == path
            assert message.publish_time == round(original["stamp"] * 1e9)
            assert message.sequence == original["seq"]
            assert json.loads(message.data) == original
            validator(path).validate(json.loads(message.data))
        times = [m.log_time for _, _, m in got]
        assert times == sorted(times)
        assert 9e9 < times[0] - got[0][2].publish_time < 60e9  # log_time is the receive time, not the stamp
    assert len(by_topic[f"graspq/{RIG}/hand/servo"]) == 1
    assert json.loads(metadata["graspq.recording"]["dropped"]) == {"not_msgpack": 1, "not_json": 1}
    assert metadata["graspq"]["rig"] == RIG

    # replay under another rig into a subscriber
    heard: dict[str, list[dict[str, Any]]] = {p: [] for p in (*STREAMS, "hand/servo")}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        path = str(sample.key_expr).split("/", 2)[2]
        with lock:
            heard.setdefault(path, []).append(unpack_map(sample.payload.to_bytes()))

    with client(router) as session:
        subscriber = session.declare_subscriber("graspq/again/**", on_sample)
        started = time.time()
        with Proc("-m", "common.cli", "replay", str(out), "--rig", "again", "--speed", "4", "--connect", router) as rep:
            assert rep.popen.wait(60) == 0, rep.output()
        wait_for(lambda: all(len(heard[p]) >= n for p in STREAMS), timeout=10)
        subscriber.undeclare()
    assert heard["hand/servo"] == []  # commands are never replayed
    for path in STREAMS:
        replayed, originals = heard[path], [unpack_map(p) for p in sent[path]]
        assert len(replayed) == n
        # moved to the replay's clock, as far behind it as the stamp was behind its receipt (10 s)
        assert started - 40 < replayed[0]["stamp"] < time.time() - 9
        assert replayed[0]["stamp"] - originals[0]["stamp"] > 0.5  # the recording is older than the replay
        for new, old in zip(replayed, originals, strict=True):
            assert {k: v for k, v in new.items() if k != "stamp"} == {k: v for k, v in old.items() if k != "stamp"}
            # --speed 4: the stamps' distances from the first are divided by 4 (1e-6: float rounding)
            assert new["stamp"] - replayed[0]["stamp"] == pytest.approx(
                (old["stamp"] - originals[0]["stamp"]) / 4, abs=1e-6
            )


def test_a_killed_recorder_leaves_a_file_readable_to_its_last_chunk(router: str, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    with start_recorder(router, out, "--flush", "0.25") as rec:
        fake = Proc("bench/fake_streams.py", "--connect", router, "--rig", RIG, "--duration", "8")
        with fake, client(router) as session:

            def enough() -> bool:
                status = query_map(session, f"graspq/{RIG}/recorder/status", 1.0)[0]
                return int(status["recording"]["messages"]) > 3000 and out.stat().st_size > 100_000

            wait_for(enough, timeout=40, step=0.1)
            os.kill(rec.pid, signal.SIGKILL)
            rec.popen.wait(10)
    with open(out, "rb") as stream:
        reading = Reading(stream)
        found: dict[str, list[Any]] = {}
        for message in reading:
            found.setdefault(message.topic, []).append(message)
    assert not reading.complete and reading.error  # no summary, no footer: it was cut
    forces = found[f"graspq/{RIG}/tactile/forces"]
    assert len(forces) > 1000 and f"graspq/{RIG}/hand/joints" in found and f"graspq/{RIG}/tracker/pose" in found
    for topic, items in found.items():
        seqs = [m.sequence for m in items]
        assert seqs == sorted(seqs), topic  # one publisher per key: nothing reordered or torn
        for m in items:
            obj = json.loads(m.data)
            assert m.publish_time == round(obj["stamp"] * 1e9) and m.sequence == obj["seq"]
    with pytest.raises(Exception), open(out, "rb") as stream:  # noqa: B017 (which error is mcap's business)
        make_reader(stream).get_summary()


def test_recorded_quality_metrics_match_their_schema(router: str, tmp_path: Path) -> None:
    """A real quality service's metrics (and the inputs) recorded, each checked against its schema
    as stored in the file (what Foxglove reads)."""
    from tests.test_quality_service import RIG as QRIG
    from tests.test_quality_service import Fake, run_quality

    out = tmp_path / "metrics.mcap"
    flags = ("-o", str(out), "--rig", QRIG, "--connect", router)
    with run_quality(router, tmp_path), Proc("-m", "common.cli", "record", *flags) as rec, client(router) as session:
        fake = Fake(session)

        def metrics_recorded() -> bool:
            fake.send(time.time())
            try:
                status = query_map(session, f"graspq/{QRIG}/recorder/status", 1.0)[0]
            except (RuntimeError, IndexError):
                return False
            return status["recording"]["keys"].get(f"graspq/{QRIG}/quality/metrics", 0) >= 5

        wait_for(metrics_recorded, timeout=40, step=0.02)
        rec.stop()
    by_topic, _ = read(out)
    metrics = by_topic.get(f"graspq/{QRIG}/quality/metrics", [])
    assert metrics, list(by_topic)
    for items in by_topic.values():
        schema = items[0][0]
        check = jsonschema.Draft202012Validator(json.loads(schema.data))
        for _, _, message in items:
            check.validate(json.loads(message.data))
    assert any(json.loads(m.data)["unit"]["force_closure"] for _, _, m in metrics)


def test_bad_flags_are_one_sentence_and_exit_2(tmp_path: Path) -> None:
    existing = tmp_path / "x.mcap"
    existing.write_bytes(b"")
    not_mcap = tmp_path / "y.mcap"
    not_mcap.write_bytes(b"hello world")
    empty = tmp_path / "empty.mcap"
    with open(empty, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.finish()
    cases = [
        (("record", "-o", str(existing)), "exists"),
        (("record", "-o", str(tmp_path / "z.mcap"), "--duration", "0"), "--duration"),
        (("replay", str(tmp_path / "missing.mcap")), "no such file"),
        (("replay", str(not_mcap)), "not an MCAP file"),
        (("replay", str(empty), "--speed", "0"), "--speed"),
    ]
    for args, text in cases:
        with Proc("-m", "common.cli", *args) as proc:
            assert proc.popen.wait(30) == 2, args
        assert text in proc.output(), (args, proc.output())


def test_keys_given_are_all_that_is_recorded_and_loop_replays_again(router: str, tmp_path: Path) -> None:
    out = tmp_path / "forces.mcap"
    n = 100
    with start_recorder(router, out, "tactile/forces", "test/probe") as rec, client(router) as session:
        probe(session)
        sent = publish(session, n, time.time())

        def all_in() -> bool:
            status = query_map(session, f"graspq/{RIG}/recorder/status", 1.0)[0]
            return status["recording"]["keys"].get(f"graspq/{RIG}/tactile/forces", 0) >= n

        wait_for(all_in, timeout=30, step=0.1)
        assert rec.stop() == 0  # SIGTERM finishes the file too
    by_topic, (summary, _) = read(out)
    assert set(by_topic) == {f"graspq/{RIG}/tactile/forces", f"graspq/{RIG}/test/probe"}
    assert len(by_topic[f"graspq/{RIG}/tactile/forces"]) == n and summary is not None

    got: list[dict[str, Any]] = []
    with client(router) as session:
        subscriber = session.declare_subscriber(
            "graspq/looped/**", lambda s: got.append(unpack_map(s.payload.to_bytes()))
        )
        flags = ("--rig", "looped", "--loop", "--include", "tactile/*", "--speed", "10", "--connect", router)
        with Proc("-m", "common.cli", "replay", str(out), *flags) as rep:
            wait_for(lambda: len(got) >= 2 * n, timeout=30)
            assert rep.stop() == 0
        subscriber.undeclare()
    first, second = got[:n], got[n : 2 * n]
    originals = [unpack_map(p) for p in sent["tactile/forces"]]
    assert [m["seq"] for m in first] == [m["seq"] for m in second] == [m["seq"] for m in originals]
    assert second[0]["stamp"] > first[-1]["stamp"]  # each pass is stamped afresh, later
    assert all(m["fingers"] == o["fingers"] for m, o in zip(second, originals, strict=True))


def test_graspq_mark_is_recorded_as_a_schema_valid_event(router: str, tmp_path: Path) -> None:
    """An operator's markers reach the recording (one channel, JSON, its schema) as ``graspq mark`` sends them."""
    out = tmp_path / "marked.mcap"
    with start_recorder(router, out) as rec:
        with client(router) as session:
            probe(session)
        for args in (["hold_start", "--grasp", "tripod", "--trial", "1"], ["mark", "--note", "the object slipped"]):
            command = [sys.executable, "-m", "common.cli", "mark", *args, "--rig", RIG, "--connect", router]
            done = subprocess.run(command, capture_output=True, text=True, timeout=60)
            assert done.returncode == 0, done.stderr
        with client(router) as session:
            wait_for(lambda: int(query_map(session, f"graspq/{RIG}/recorder/status", 1.0)[0]["recording"]["messages"])
                     >= 3, timeout=20)  # fmt: skip
        rec.stop()
    by_topic, _ = read(out)
    items = by_topic[f"graspq/{RIG}/experiment/events"]
    events = [json.loads(message.data) for _, _, message in items]
    assert [(e["event"], e.get("grasp"), e.get("trial"), e.get("note")) for e in events] == [
        ("hold_start", "tripod", 1, None),
        ("mark", None, None, "the object slipped"),
    ]
    for schema, _, message in items:
        assert schema.data == schemas.load("experiment/events")[1]
        validator("experiment/events").validate(json.loads(message.data))
    bad = subprocess.run([sys.executable, "-m", "common.cli", "mark", "lunch", "--connect", router],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "invalid choice: 'lunch'" in bad.stderr
