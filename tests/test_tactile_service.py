"""``python -m services.tactile --sim`` as a user runs it: forces over Zenoh, zero query, status,
and bad flags rejected with one sentence and exit code 2."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
import zenoh

from common.messages import Forces, unpack_map
from services.tactile.__main__ import main as cli_main
from tests.helpers import ROOT, Proc, client, service_status, wait_for

pytestmark = pytest.mark.timeout(60)
COUNT = 1 / 400.9


def zero(session: zenoh.Session, rig: str, clear: bool = False) -> dict[str, object]:
    key = f"graspq/{rig}/tactile/zero" + ("?clear" if clear else "")
    replies = list(session.get(key, timeout=5))
    assert len(replies) == 1
    reply = replies[0]
    assert reply.ok is not None, reply.err
    return unpack_map(reply.ok.payload.to_bytes())


def test_sim_service_publishes_forces_and_tares_on_query(router: str) -> None:
    args = ["--sim", "--connect", router, "--rig", "t5", "--no-zero"]
    args += ["--sim-force", "index=0,0,2", "--scale", "index=400.9,400.9,400.9"]
    with Proc("-m", "services.tactile", *args) as proc, client(router) as session:
        lock = threading.Lock()
        got: list[Forces] = []

        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                got.append(Forces.decode(sample.payload.to_bytes()))

        sub = session.declare_subscriber("graspq/t5/tactile/forces", on_sample)
        try:
            wait_for(lambda: len(got) >= 50, timeout=20)
            with lock:
                msg = got[-1]
            assert set(msg.fingers) == {"index", "middle", "ring", "thumb"}
            assert msg.fingers["index"] == pytest.approx([0, 0, 2.0], abs=COUNT)
            assert msg.overload == {f: False for f in msg.fingers}
            with lock:
                seqs = [m.seq for m in got]
            assert seqs == sorted(seqs)

            assert zero(session, "t5") == {"ok": True, "zero": True}
            wait_for(lambda: abs(got[-1].fingers["index"][2]) < COUNT, timeout=5)
            assert zero(session, "t5", clear=True) == {"ok": True, "zero": False}
            wait_for(lambda: got[-1].fingers["index"][2] > 1.9, timeout=5)

            status = service_status(router, "t5", "tactile")
            assert status["state"] == "running"
            counters = status["counters"]
            assert counters["published"] > 0 and counters["received"] >= counters["published"]
            assert counters["zeroed"] == 2
            assert status["ports"][0]["state"] == "connected"
        finally:
            sub.undeclare()
        assert proc.stop() == 0, proc.output()


@pytest.mark.parametrize(
    ("flags", "field"),
    [
        (["--sim", "--speed", "500"], "speed"),
        (["--sim", "--speed", "0"], "speed"),
        (["--sim", "--filter", "7"], "filter"),
        (["--sim", "--channels", "3"], "channels"),
        (["--sim", "--scale", "index=1,2"], "--scale"),
        (["--sim", "--scale", "index=0,1,1"], "scale.index"),
        ([], "ports"),
        (["--sim", "--rig", "a/b"], "--rig"),
        (["--sim", "--config", "/nonexistent.yaml"], "--config"),
    ],
)
def test_bad_flags_exit_2_naming_the_field(flags: list[str], field: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main(flags)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0]


def test_config_file_is_read_and_unknown_fields_rejected(
    tmp_path: pytest.TempPathFactory, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.tactile.__main__ import build, parser

    good = tmp_path / "t.yaml"  # type: ignore[operator]
    good.write_text("tactile:\n  speed: 100\n  channel_map: [{1: thumb, 2: index}]\n  sim: true\n")
    config = build(parser().parse_args(["--config", str(good), "--filter", "50"]))
    assert (config.speed, config.filter, config.channel_map) == (100, 50, [{1: "thumb", 2: "index"}])
    bad = tmp_path / "b.yaml"  # type: ignore[operator]
    bad.write_text("tactile:\n  sped: 100\n")
    with pytest.raises(SystemExit) as exc:
        cli_main(["--config", str(bad)])
    assert exc.value.code == 2 and "'sped'" in capsys.readouterr().err


def test_shipped_config_file_is_valid() -> None:
    from services.tactile.__main__ import build, parser

    config = build(parser().parse_args(["--config", str(ROOT / "config/tactile.yaml"), "--sim"]))
    assert config.channel_map == [{1: "index", 2: "middle", 3: "ring", 4: "thumb"}]
    assert config.speed == 1000


def test_cli_help_runs_as_a_subprocess() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.tactile", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 0 and "--port" in out.stdout
    time.sleep(0)


def test_in_process_single_channel_daqs_merge_into_one_message(router: str) -> None:
    from common.session import ZenohOptions
    from services.tactile.service import TactileConfig, main

    stop = threading.Event()
    config = TactileConfig(
        rig="t5b",
        zenoh=ZenohOptions(mode="client", connect=[router]),
        channels=1,
        sim=True,
        zero_on_open=False,
        sim_forces={"thumb": [0.0, 0.0, 1.0], "ring": [0.5, 0.0, 0.0]},
        stop=stop,
    )
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(main(config)))
    got: list[Forces] = []
    with client(router) as session:
        sub = session.declare_subscriber(
            "graspq/t5b/tactile/forces",
            lambda s: got.append(Forces.decode(s.payload.to_bytes())),
        )
        runner.start()
        try:
            wait_for(lambda: len(got) > 20 and len(got[-1].fingers) == 4, timeout=15)
            msg = got[-1]
            assert msg.fingers["thumb"] == pytest.approx([0, 0, 1.0], abs=COUNT)
            assert msg.fingers["ring"] == pytest.approx([0.5, 0, 0], abs=COUNT)
            assert msg.fingers["index"] == msg.fingers["middle"] == [0.0, 0.0, 0.0]
            status = service_status(router, "t5b", "tactile")
            assert len(status["ports"]) == 4
            assert [p["fingers"] for p in status["ports"]] == [{"1": f} for f in ("index", "middle", "ring", "thumb")]
        finally:
            stop.set()
            runner.join(timeout=10)
            sub.undeclare()
    assert result == [0]
