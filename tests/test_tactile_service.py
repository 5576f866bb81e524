"""``python -m services.tactile --sim`` as a user runs it: forces over Zenoh, zero query, status,
and bad flags rejected with one sentence and exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from common.messages import FINGERS, Forces, unpack_map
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


def test_sim_service_publishes_forces_and_tares_on_query(router: str, tmp_path: Path) -> None:
    state = tmp_path / "tare.json"
    args = ["--sim", "--connect", router, "--rig", "t5", "--no-zero", "--state-file", str(state)]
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

            assert zero(session, "t5") == {"ok": True, "zero": True, "fingers": list(FINGERS)}
            wait_for(lambda: abs(got[-1].fingers["index"][2]) < COUNT, timeout=5)
            assert json.loads(state.read_text())["offsets"]["index"][2] == pytest.approx(-2 * 400.9, abs=1)
            assert zero(session, "t5", clear=True) == {"ok": True, "zero": False, "fingers": []}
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
        (["--sim", "--sign", "index=2"], "sign.index"),
        (["--sim", "--sign", "x"], "--sign"),
        (["--sim", "--tare-threshold", "0"], "tare_threshold"),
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
        state_file="",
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


def _run_service(
    router: str, rig: str, until: Callable[[dict[str, Any]], bool] = lambda _: True, **fields: object
) -> tuple[list[Forces], dict[str, Any]]:
    """Run the in-process service until it has published 30 messages and its status satisfies
    ``until``; the messages and that status."""
    from common.session import ZenohOptions
    from services.tactile.service import TactileConfig, main

    stop = threading.Event()
    config = TactileConfig(rig=rig, zenoh=ZenohOptions(mode="client", connect=[router]), sim=True, stop=stop,
                           **fields)  # type: ignore[arg-type]  # fmt: skip
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(main(config)))
    got: list[Forces] = []
    with client(router) as session:
        sub = session.declare_subscriber(
            f"graspq/{rig}/tactile/forces", lambda s: got.append(Forces.decode(s.payload.to_bytes()))
        )
        runner.start()
        try:
            wait_for(lambda: len(got) > 30, timeout=20)
            status = wait_for(
                lambda: (lambda st: st if until(st) else None)(service_status(router, rig, "tactile")), 15
            )
        finally:
            stop.set()
            runner.join(timeout=10)
            sub.undeclare()
    assert result == [0]
    return got, status


def test_tare_on_open_only_without_load_and_offsets_survive_a_restart(router: str, tmp_path: Path) -> None:
    """Issue 16: a restart with the object held must not tare the grasp away."""
    state = tmp_path / "tactile.json"
    light = 0.3  # under tare_threshold (0.5 N): tared on open, and stored
    got, status = _run_service(router, "t5c", state_file=str(state), sim_forces={"index": [0, 0, light]})
    assert got[-1].fingers["index"] == pytest.approx([0, 0, 0], abs=2 * COUNT)
    assert status["tare"]["state"] == "tared"
    stored = json.loads(state.read_text())["offsets"]["index"]
    assert stored[2] == pytest.approx(-light * 400.9, abs=1)

    held = 2.0  # restarted with an object held: not tared, the stored offsets kept
    got, status = _run_service(router, "t5c", state_file=str(state), sim_forces={"index": [0, 0, held]})
    assert got[-1].fingers["index"][2] == pytest.approx(held - light, abs=2 * COUNT)
    tare = status["tare"]
    assert tare["state"] == "kept" and "tare_threshold" in tare["reason"]
    assert json.loads(state.read_text())["offsets"]["index"] == stored

    # no stored offsets and a load on open: nothing is tared, and status says why
    got, status = _run_service(router, "t5c", state_file=str(tmp_path / "new.json"), sim_forces={"index": [0, 0, held]})
    assert got[-1].fingers["index"][2] == pytest.approx(held, abs=2 * COUNT)
    assert status["tare"]["state"] == "untared"


def test_a_flipped_sign_is_named_in_status(router: str) -> None:
    """With sign +1 a press reads as a pull into the dome; status names the setting to fix."""
    got, status = _run_service(
        router, "t5d", until=lambda st: bool(st["sign_check"]), state_file="", zero_on_open=False,
        sign={"default": 1.0}, sim_forces={"middle": [0, 0, 1.5]},
    )  # fmt: skip
    assert got[-1].fingers["middle"][2] == pytest.approx(-1.5, abs=2 * COUNT)
    flagged = status["sign_check"]
    assert set(flagged) == {"middle"} and "sign.middle" in flagged["middle"]
    assert status["state"] == "degraded" and "sign.middle" in status["detail"]


def test_an_error_in_the_publish_loop_is_counted_and_the_service_goes_on(
    router: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 15: nothing a library raises ends the service (here: Zenoh failing one put)."""
    from common.service import Service

    real = Service.publish
    failures = {"left": 3}

    def flaky(self: Service, pub: zenoh.Publisher, msg: Any) -> None:
        if failures["left"] > 0:
            failures["left"] -= 1
            raise zenoh.ZError("injected: put failed")
        real(self, pub, msg)

    monkeypatch.setattr(Service, "publish", flaky)
    got, status = _run_service(
        router, "t5e", until=lambda st: st["state"] == "running", state_file="", sim_forces={"ring": [0, 0, 1.0]}
    )
    assert got and failures["left"] == 0
    assert status["counters"]["dropped"]["loop_error"] == 3
