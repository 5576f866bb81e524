"""``graspq rescore``: a recorded run through the live quality pipeline again, offline."""

from __future__ import annotations

import itertools
import json
import os
import time
from pathlib import Path
from typing import Any

import pytest

from common.service import Counters
from services.recorder.mcapio import Reading
from services.recorder.record import McapSink, RecordConfig
from services.recorder.rescore import CONFIG_ATTACHMENT, attachments_at_start
from services.recorder.rescore import main as rescore_main
from tests.helpers import Proc, free_port
from tests.test_record import messages

pytestmark = [pytest.mark.core, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parent.parent
RIG = "resc"


def metrics_of(path: Path) -> tuple[dict[float, dict[str, Any]], dict[str, int], Reading]:
    """The metrics of a recording by stamp, the message count per key path, and the reading."""
    out: dict[float, dict[str, Any]] = {}
    counts: dict[str, int] = {}
    with open(path, "rb") as stream:
        reading = Reading(stream)
        for rec in reading:
            name = rec.topic.split("/", 2)[2]
            counts[name] = counts.get(name, 0) + 1
            if name == "quality/metrics":
                data = json.loads(rec.data)
                out[data["stamp"]] = data
    return out, counts, reading


def synthetic(path: Path, seconds: float = 1.0, metrics: dict[str, Any] | None = None) -> None:
    """A recording of joints, forces and pose at 100 Hz, as graspq record writes one."""
    with open(path, "wb") as stream:
        sink = McapSink(stream, RecordConfig(rig=RIG, output=str(path)), Counters())
        start = time.time() - 5.0
        for i in range(int(seconds * 100)):
            stamp = start + 0.01 * i
            for name, payload in messages(stamp, i).items():
                sink.write(int((stamp + 0.001) * 1e9), f"graspq/{RIG}/{name}", payload)
        if metrics is not None:
            from common.messages import pack

            sink.write(int((start + 0.5) * 1e9), f"graspq/{RIG}/quality/metrics", pack({**metrics, "stamp": start}))
        sink.finish({})


def live_contacts(url: str, timeout: float = 150.0) -> list[list[str]]:
    """Subscribe to ``/contacts`` of a ``graspq foxglove`` server: the fingers drawn touching in
    each update, until one has any, the server closes or ``timeout`` s pass."""
    from foxglove.messages import SceneUpdate
    from google.protobuf.json_format import MessageToDict
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from tests.test_foxglove import decoder

    scene = decoder(SceneUpdate)
    deadline = time.monotonic() + timeout
    with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=30) as ws:  # type: ignore[list-item]
        channel = None
        while channel is None and time.monotonic() < deadline:
            message = ws.recv(timeout=30)
            if isinstance(message, str) and json.loads(message).get("op") == "advertise":
                channel = next((c["id"] for c in json.loads(message)["channels"] if c["topic"] == "/contacts"), None)
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel}]}))
        updates: list[list[str]] = []
        while time.monotonic() < deadline and not any(updates):
            try:
                message = ws.recv(timeout=5)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the run ended
                break
            if isinstance(message, bytes) and message[0] == 1:
                update = MessageToDict(scene.FromString(message[13:]), preserving_proto_field_name=True)
                assert len(update["entities"]) == 4, update  # one per finger, touching or not
                updates.append([e["id"] for e in update["entities"] if "spheres" in e])
    return updates


def test_up_record_then_rescore_gives_the_recorded_metrics_again(tmp_path: Path) -> None:
    """The Done-when of issue 18: a short simulated run recorded by ``graspq up --record``, then
    re-scored; unchanged parameters give every recorded set's numbers again (to 1e-9), another mu
    gives other numbers from the same sets."""
    rig = f"rr{os.getpid()}"
    args = ["-m", "services.world.up", "--headless", "--grasps", "I", "--duration", "0.6", "--record"]
    args += ["--rig", rig, "--port", str(free_port()), "--out", str(tmp_path), "--foxglove", str(free_port())]
    with Proc(*args) as up:
        lines: list[str] = []
        while not lines or not lines[-1].startswith("Foxglove: open a connection to"):
            assert len(lines) < 50, lines
            lines.append(up.readline(timeout=180))  # after the services are up (a stale core compiles first)
        url = lines[-1].split()[-1]
        touching = live_contacts(url)  # the same run, live in a Foxglove client
        code = up.popen.wait(200)
        stdout = "\n".join(lines) + (up.popen.stdout.read().decode() if up.popen.stdout else "")
    assert code in (0, 3), stdout + up.output()  # 3: a grasp invalid on a busy host; the recording is kept
    # the viewer saw the run's metrics; a valid grasp had fingers touching
    assert touching, "Foxglove received no contacts update"
    if code == 0:
        assert any(touching)
    run = tmp_path / "run.mcap"
    assert f"wrote {run}" in stdout, stdout
    # graspq report of the recording, written by up: the same grasp, judged the same way
    report = tmp_path / "report"
    assert (report / "quality.png").is_file() and (report / "table.md").is_file(), stdout
    (live,) = json.loads((tmp_path / "results.json").read_text())
    (offline,) = json.loads((report / "table.json").read_text())
    assert offline["grasp"] == live["grasp"] == "I" and offline["valid"] == live["valid"], (offline, live)
    recorded, counts, reading = metrics_of(run)
    assert reading.complete, reading.error
    for name in ("hand/joints", "tactile/forces", "tracker/pose", "sim/truth", "experiment/events"):
        assert counts.get(name, 0) > 0, (name, counts)
    assert len(recorded) >= 20, counts
    assert CONFIG_ATTACHMENT in attachments_at_start(str(run))

    same = tmp_path / "same.mcap"
    assert rescore_main([str(run), "-o", str(same)]) == 0
    rescored, copied, _ = metrics_of(same)
    for name in ("tactile/forces", "experiment/events", "sim/truth"):
        assert copied[name] == counts[name], name
    assert len(rescored) >= 0.9 * len(recorded), (len(rescored), len(recorded))
    assert set(rescored) <= set(recorded)
    # the recorder may miss a sample the service had (Zenoh drops for a slow subscriber): such a
    # set is re-formed from other samples and says so; every other one gives the same numbers
    differ = {s for s, m in rescored.items() if m["rescored"]["inputs_differ"]}
    assert len(differ) <= 0.2 * len(rescored), (len(differ), len(rescored))
    for stamp, new in rescored.items():
        old = recorded[stamp]
        assert new["rescored"]["seq"] == old["seq"]
        assert new["inputs"] == old["inputs"] and new["params"] == old["params"]
        if stamp in differ:
            continue
        assert [c["finger"] for c in new["contacts"]] == [c["finger"] for c in old["contacts"]]
        for a, b in zip(new["contacts"], old["contacts"], strict=True):
            assert a["position"] == pytest.approx(b["position"], abs=1e-12)
            assert a["force"] == pytest.approx(b["force"], abs=1e-12)
        for case in ("unit", "measured"):
            if old[case] is None:
                assert new[case] is None
                continue
            assert new[case]["force_closure"] == old[case]["force_closure"]
            for value in ("q_lrw", "q_lrw_sum"):
                assert new[case][value] == pytest.approx(old[case][value], abs=1e-9), (stamp, case, value)

    lower = tmp_path / "mu02.mcap"
    assert rescore_main([str(run), "-o", str(lower), "--mu", "0.2"]) == 0
    changed, _, _ = metrics_of(lower)
    assert set(changed) == set(rescored)
    assert all(m["params"]["mu"] == 0.2 for m in changed.values())
    closing = [s for s, m in rescored.items() if m["unit"]["force_closure"]]
    # none in force closure: an invalid grasp, or one the simulated hand did not close (its truth says so)
    assert closing or code == 3 or live["truth.force_closure"] == 0.0, live
    # a smaller friction cone resists less: never more, and less on the sets in force closure
    assert all(changed[s]["unit"]["q_lrw"] <= rescored[s]["unit"]["q_lrw"] + 1e-12 for s in changed)
    assert not closing or any(changed[s]["unit"]["q_lrw"] < rescored[s]["unit"]["q_lrw"] - 1e-6 for s in closing)


def test_rate_mode_scores_a_recording_without_metrics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source, out = tmp_path / "raw.mcap", tmp_path / "scored.mcap"
    synthetic(source)
    config = str(ROOT / "config/quality.yaml")
    assert rescore_main([str(source), "-o", str(out), "--quality-config", config, "--rate", "20"]) == 0
    assert "sets scored" in capsys.readouterr().out
    scored, counts, reading = metrics_of(out)
    assert reading.complete
    assert counts["hand/joints"] == counts["tactile/forces"] == counts["tracker/pose"] == 100
    stamps = sorted(scored)
    assert 15 <= len(stamps) <= 20, len(stamps)
    assert min(b - a for a, b in itertools.pairwise(stamps)) >= 0.05 - 1e-9
    for metrics in scored.values():
        assert metrics["fingers"]["thumb"] == "contact", metrics["fingers"]
        assert metrics["params"]["mu"] == 0.5  # the config's
        assert CONFIG_ATTACHMENT in attachments_at_start(str(out))


def test_a_cut_recording_is_rescored_to_its_last_chunk(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source, cut, out = tmp_path / "raw.mcap", tmp_path / "cut.mcap", tmp_path / "out.mcap"
    synthetic(source, seconds=30.0)  # several chunks
    data = source.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    config = str(ROOT / "config/quality.yaml")
    assert rescore_main([str(cut), "-o", str(out), "--quality-config", config, "--rate", "10"]) == 0
    assert "ends early" in capsys.readouterr().out
    scored, _, reading = metrics_of(out)
    assert reading.complete  # the output itself is finished
    assert 0 < len(scored) < 300


def test_a_metrics_message_without_a_stamp_is_skipped_and_counted(tmp_path: Path) -> None:
    from common.messages import pack
    from services.recorder.rescore import build, parser, rescore

    path, out = tmp_path / "odd.mcap", tmp_path / "out.mcap"
    with open(path, "wb") as stream:
        sink = McapSink(stream, RecordConfig(rig=RIG, output=str(path)), Counters())
        sink.write(time.time_ns(), f"graspq/{RIG}/quality/metrics", pack({"v": 1, "seq": 1, "inputs": {}}))
        sink.finish({})
    config = build(
        parser().parse_args([str(path), "-o", str(out), "--quality-config", str(ROOT / "config/quality.yaml")])
    )
    tally = rescore(config, progress=False)
    assert (tally.recorded, tally.malformed, tally.scored) == (1, 1, 0)
    assert "1 malformed" in tally.line()


def test_bad_input_is_one_sentence_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    raw, with_old_metrics = tmp_path / "raw.mcap", tmp_path / "old.mcap"
    synthetic(raw, seconds=0.2)
    old = {"v": 1, "seq": 1, "unit": {"q_lrw": 0.0, "q_lrw_sum": 0.0, "force_closure": False}}
    synthetic(with_old_metrics, seconds=0.2, metrics=old)
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"")
    config = str(ROOT / "config/quality.yaml")
    out = str(tmp_path / "out.mcap")
    cases = [
        ([str(tmp_path / "none.mcap"), "-o", out], "RECORDING"),
        ([str(raw), "-o", out], "--quality-config"),
        ([str(raw), "-o", str(existing), "--quality-config", config], "exists"),
        ([str(raw), "-o", out, "--quality-config", config, "--edges", "2"], "edges"),
        ([str(raw), "-o", out, "--quality-config", config, "--rate", "0"], "--rate"),
        ([str(raw), "-o", out, "--quality-config", str(tmp_path / "no.yaml")], "--quality-config"),
        ([str(with_old_metrics), "-o", out, "--quality-config", config], "--rate HZ"),
    ]
    for args, text in cases:
        assert rescore_main(args) == 2, args
        captured = capsys.readouterr()
        assert text in captured.err and captured.err.count("\n") == 1, (args, captured.err)
    assert not Path(out).exists()  # nothing half-written is left behind
    with Proc("-m", "common.cli", "rescore", *cases[1][0]) as proc:  # and through the command line
        assert proc.popen.wait(60) == 2
    assert "--quality-config" in proc.output() and "Traceback" not in proc.output(), proc.output()
