"""The tracker service as a user runs it: ``python -m services.tracker --sim`` over a real router."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from common.messages import Pose, unpack_map
from services.tracker.__main__ import build_config, build_parser
from services.tracker.__main__ import main as cli_main
from services.tracker.service import TrackerConfig
from tests.helpers import ROOT, Proc, client, query_map, service_status, wait_for


@pytest.mark.timeout(60)
def test_sim_service_publishes_poses_at_the_device_rate(router: str) -> None:
    rig = "trk"
    poses: list[Pose] = []
    hand: list[Pose] = []
    lock = threading.Lock()

    def keep(into: list[Pose]) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            with lock:
                into.append(Pose.decode(sample.payload.to_bytes()))

        return cb

    with client(router) as session:
        subs = [
            session.declare_subscriber(f"graspq/{rig}/tracker/pose", keep(poses)),
            session.declare_subscriber(f"graspq/{rig}/tracker/hand", keep(hand)),
        ]
        args = ("-m", "services.tracker", "--sim", "--connect", router, "--rig", rig, "--receiver", "hand=2")
        with Proc(*args) as proc:
            wait_for(lambda: len(poses) >= 240 or proc.popen.poll() is not None, timeout=30)
            assert proc.popen.poll() is None, proc.output()
            with lock:
                got, got_hand = list(poses), list(hand)
            assert {p.station for p in got} == {1} and {p.station for p in got_hand} == {2}
            seqs = [p.seq for p in got]
            assert seqs == sorted(set(seqs)), "poses out of order or repeated"
            # a stream publisher drops a sample its transport cannot take at once (docs/
            # protocol.md), which a busy host does now and then; the service numbers each pose it publishes
            lost = seqs[-1] - seqs[0] + 1 - len(seqs)
            assert lost <= len(seqs) // 100, f"{lost} of {seqs[-1] - seqs[0] + 1} poses lost"
            rate = (len(got) - 1) / (got[-1].stamp - got[0].stamp)
            assert 80.0 < rate < 160.0, rate  # the 120 Hz cycle, loosely (bench/ measures it)
            assert all(0.3 < p.position[0] < 0.5 for p in got)  # the demo circle, in metres

            status = service_status(router, rig, "tracker")
            assert status["state"] == "running"
            assert status["device"]["format"] == "binary" and status["device"]["sim"] is True
            assert status["counters"]["published"] >= 240

            (ok,) = query_map(session, f"graspq/{rig}/tracker/boresight?station=hand")
            assert ok == {"ok": True, "station": 2, "reset": False}
            errs = list(session.get(f"graspq/{rig}/tracker/boresight?station=3", timeout=5.0))
            assert len(errs) == 1 and errs[0].err is not None
            assert "station" in unpack_map(errs[0].err.payload.to_bytes())["error"]
            assert proc.stop() == 0, proc.output()
        for sub in subs:
            sub.undeclare()


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--format", "xml"], "format"),
        (["--orientation", "matrix"], "orientation"),
        (["--baud", "fast"], "--baud"),
        (["--station", "7"], "station"),
        (["--receiver", "hand"], "--receiver"),
        (["--receiver", "pose=2"], "receivers"),
        (["--receiver", "hand=1"], "receivers.hand"),
        (["--config", "/nonexistent.yaml"], "--config"),
    ],
)
def test_bad_flags_are_one_sentence_and_exit_2(argv: list[str], field: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err, err


def test_config_file_then_flags(tmp_path: Path) -> None:
    path = tmp_path / "t.yaml"
    path.write_text(
        "tracker:\n  port: /dev/ttyS9\n  format: ascii\n  receivers: {hand: 2}\n"
        "  alignment: {translation_m: [0, 0, 1], rotation_wxyz: [0, 1, 0, 0]}\n"
    )
    config = build_config(build_parser().parse_args(["--config", str(path), "--format", "binary"]))
    assert isinstance(config, TrackerConfig)
    assert (config.port, config.format, config.receivers) == ("/dev/ttyS9", "binary", {"hand": 2})
    assert config.alignment is not None and config.alignment.translation_m == (0.0, 0.0, 1.0)
    assert config.stations == (1, 2)
    path.write_text("tracker:\n  speed: 3\n")
    with pytest.raises(ValueError, match="speed"):
        build_config(build_parser().parse_args(["--config", str(path)]))


def test_shipped_config_is_valid() -> None:
    config = build_config(build_parser().parse_args(["--config", str(ROOT / "config" / "tracker.yaml")]))
    assert config.port == "/dev/ttyUSB0" and config.station == 1 and config.format == "binary"


@pytest.mark.timeout(60)
def test_main_in_a_thread_stops_cleanly(router: str) -> None:
    from common.session import ZenohOptions
    from services.tracker.service import main

    stop = threading.Event()
    config = TrackerConfig(rig="thr", zenoh=ZenohOptions(connect=[router]), sim=True, format="ascii", stop=stop)
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(main(config)))
    got: list[bytes] = []
    with client(router) as session:
        sub = session.declare_subscriber("graspq/thr/tracker/pose", lambda s: got.append(s.payload.to_bytes()))
        thread.start()
        try:
            wait_for(lambda: len(got) >= 10, timeout=20)
        finally:
            stop.set()
            thread.join(10)
        sub.undeclare()
    assert result == [0]
    assert Pose.decode(got[-1]).station == 1
    assert not thread.is_alive()
