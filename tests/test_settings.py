"""One way to configure: flag > environment > --zenoh-config file > default, for every command.

The resolution itself is checked in-process (common.session.resolve, make_config, the rig, the
YAML loader and each command's error for a bad file); then each command runs as a subprocess
against a real router with GRASPQ_RIG, GRASPQ_CONNECT or a Zenoh config file and no flags, and
the test checks it is found where those settings say.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from common import cli
from common.client import Client
from common.session import DEFAULT_ENDPOINT, DEFAULT_LISTEN, DEFAULT_RECONNECT, make_config, resolve
from common.settings import load_yaml, rig_name
from tests.helpers import ROOT, Proc, free_port, port_open, start_router, wait_for

GRASPQ_VARS = (
    "GRASPQ_CONNECT",
    "GRASPQ_LISTEN",
    "GRASPQ_MODE",
    "GRASPQ_RIG",
    "GRASPQ_ZENOH_CONFIG",
    "GRASPQ_RECONNECT",
)


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No graspq setting leaks in from the shell; device state files go to the test's folder."""
    for name in (*GRASPQ_VARS, "GRASPQ_TACTILE_CONFIG", "GRASPQ_TRACKER_CONFIG", "GRASPQ_HAND_POSES"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    monkeypatch.setenv("GRASPQ_STATE_DIR", str(tmp_path / "state"))


def zenoh_file(tmp_path: Path, body: dict[str, Any], name: str = "zenoh.json5") -> str:
    path = tmp_path / name
    path.write_text(json.dumps(body))
    return str(path)


def get(config: Any, key: str) -> Any:
    return json.loads(config.get_json(key))


# resolution, in-process ----------------------------------------------------------------
def test_flag_beats_environment_beats_file_beats_default(tmp_path: Path) -> None:
    path = zenoh_file(tmp_path, {"mode": "peer", "connect": {"endpoints": ["tcp/127.0.0.1:9001"]}})
    env = {"GRASPQ_ZENOH_CONFIG": path}
    from_file = resolve(env=env)
    assert (from_file.mode, from_file.connect, from_file.config_file) == ("peer", ["tcp/127.0.0.1:9001"], path)
    env_too = resolve(env={**env, "GRASPQ_CONNECT": "tcp/127.0.0.1:9002", "GRASPQ_MODE": "client"})
    assert (env_too.mode, env_too.connect) == ("client", ["tcp/127.0.0.1:9002"])
    flag = resolve(connect=["tcp/127.0.0.1:9003"], mode="router", env={**env, "GRASPQ_CONNECT": "tcp/127.0.0.1:9002"})
    assert (flag.mode, flag.connect) == ("router", ["tcp/127.0.0.1:9003"])
    default = resolve(env={})
    assert (default.mode, default.endpoints(), default.listen) == ("client", [DEFAULT_ENDPOINT], [])


def test_a_config_file_keeps_its_security_and_transport_settings(tmp_path: Path) -> None:
    body = {
        "connect": {"endpoints": ["tcp/127.0.0.1:9001"], "timeout_ms": 1234},
        "listen": {"endpoints": ["tcp/127.0.0.1:9100"]},
        "transport": {
            "auth": {"usrpwd": {"user": "hand", "password": "secret"}},
            "link": {"tls": {"root_ca_certificate": "/etc/ca.pem"}},
        },
        "access_control": {"enabled": True, "default_permission": "allow"},
        "scouting": {"multicast": {"enabled": True}},
    }
    options = resolve(config_file=zenoh_file(tmp_path, body), env={})
    config = make_config(options)
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:9001"]  # not the default endpoint
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:9100"]
    assert get(config, "connect/timeout_ms") == 1234
    assert get(config, "transport/auth/usrpwd/user") == "hand"
    assert get(config, "transport/link/tls/root_ca_certificate") == "/etc/ca.pem"
    assert get(config, "access_control/enabled") is True
    assert get(config, "scouting/multicast/enabled") is False  # forced off, whatever the file says
    overridden = make_config(resolve(config_file=options.config_file, env={"GRASPQ_CONNECT": "tcp/127.0.0.1:9002"}))
    assert get(overridden, "connect/endpoints") == ["tcp/127.0.0.1:9002"]
    assert get(overridden, "transport/auth/usrpwd/user") == "hand"


def test_reconnect_period_default_file_environment(tmp_path: Path) -> None:
    retry = get(make_config(resolve(env={})), "connect/retry")
    assert retry["period_max_ms"] == round(DEFAULT_RECONNECT * 1000)
    assert retry["period_init_ms"] <= retry["period_max_ms"]
    file_retry = {"period_init_ms": 1000, "period_max_ms": 4000, "period_increase_factor": 2}
    path = zenoh_file(tmp_path, {"connect": {"retry": file_retry}})
    assert get(make_config(resolve(config_file=path, env={})), "connect/retry")["period_max_ms"] == 4000
    env = {"GRASPQ_RECONNECT": "2"}
    assert get(make_config(resolve(config_file=path, env=env)), "connect/retry")["period_max_ms"] == 2000
    with pytest.raises(ValueError, match="GRASPQ_RECONNECT"):
        resolve(env={"GRASPQ_RECONNECT": "soon"})


def test_router_settings_ignore_the_clients_variables(tmp_path: Path) -> None:
    env = {"GRASPQ_CONNECT": "tcp/127.0.0.1:9002", "GRASPQ_MODE": "client"}
    options = resolve(router=True, env=env)
    assert (options.mode, options.connect, options.listen) == ("router", [], [DEFAULT_LISTEN])
    path = zenoh_file(tmp_path, {"listen": {"endpoints": ["tcp/127.0.0.1:9100"]}})
    assert resolve(router=True, config_file=path, env=env).listen == ["tcp/127.0.0.1:9100"]


def test_rig_flag_then_environment_then_default() -> None:
    assert rig_name("a", env={"GRASPQ_RIG": "b"}) == "a"
    assert rig_name(None, env={"GRASPQ_RIG": "b"}) == "b"
    assert rig_name(None, env={}) == "default"
    with pytest.raises(ValueError, match="GRASPQ_RIG"):
        rig_name(None, env={"GRASPQ_RIG": "a/b"})


@pytest.mark.parametrize(
    ("text", "problem"),
    [(None, "no such file"), ("mu: [1\n", "not valid YAML"), ("- 1\n- 2\n", "must hold a mapping")],
)
def test_yaml_errors_name_the_file(tmp_path: Path, text: str | None, problem: str) -> None:
    path = tmp_path / "settings.yaml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_yaml(path, "--config")
    message = str(info.value)
    assert message.startswith(f"--config {path}: {problem}")
    assert "\n" not in message


BAD_FILES = {
    "missing.yaml": None,
    "bad.yaml": "mu: [1\n",
    "missing.json5": None,
    "bad.json5": "{ mode: ",
}
COMMANDS = [
    ("quality", "--config", "yaml"),
    ("tactile", "--config", "yaml"),
    ("tracker", "--config", "yaml"),
    ("hand", "--poses", "yaml"),
    ("world", "--scenario", "yaml"),
    *((name, "--zenoh-config", "json5") for name in ("router", "hand", "tactile", "tracker", "quality", "world")),
    *((name, "--zenoh-config", "json5") for name in ("query", "watch", "status")),
]


@pytest.mark.parametrize(("command", "flag", "kind"), COMMANDS)
@pytest.mark.parametrize("bad", ["missing", "bad"])
def test_every_command_gives_one_sentence_and_exit_2_for_a_bad_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, flag: str, kind: str, bad: str
) -> None:
    name = f"{bad}.{kind}"
    path = tmp_path / name
    if BAD_FILES[name] is not None:
        path.write_text(str(BAD_FILES[name]))
    argv = [command, *(["quality/latest"] if command == "query" else []), flag, str(path)]
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == err.splitlines()[-1], err  # one line
    assert err.startswith(f"graspq {command}: error: {flag} {path}: ")
    assert ("no such file" if bad == "missing" else "not ") in err


def test_a_bad_file_from_the_environment_is_named_by_its_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GRASPQ_ZENOH_CONFIG", "/nonexistent/zenoh.json5")
    with pytest.raises(ValueError, match=r"^GRASPQ_ZENOH_CONFIG /nonexistent/zenoh.json5: no such file$"):
        resolve()


def test_the_exit_code_reaches_the_shell(tmp_path: Path) -> None:
    """The same, through the ``graspq`` entry point in a real process."""
    out = subprocess.run(
        [sys.executable, "-m", "common.cli", "tactile", "--sim", "--zenoh-config", str(tmp_path / "none.json5")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.strip() == f"graspq tactile: error: --zenoh-config {tmp_path / 'none.json5'}: no such file"


# every command as a process -------------------------------------------------------------
@pytest.fixture(scope="module")
def rig_router() -> Iterator[str]:
    proc, endpoint = start_router()
    with proc:
        yield endpoint


def run(*args: str, env: dict[str, str], timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    full_env = {**os.environ, **env}
    return subprocess.run(
        [sys.executable, "-m", "common.cli", *args],
        cwd=ROOT,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.timeout(240)  # the quality service may compile its core first on a busy machine
def test_every_command_honours_the_rig_the_environment_and_the_config_file(
    rig_router: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = f"settings{os.getpid()}"
    # A config file that reaches the router: the commands given it have no --connect at all.
    path = zenoh_file(tmp_path, {"mode": "client", "connect": {"endpoints": [rig_router]}})
    # A GRASPQ_CONNECT that goes nowhere: it is above the file, so it wins over the file's endpoint.
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    by_env = {"GRASPQ_RIG": rig, "GRASPQ_CONNECT": rig_router}
    by_file_var = {"GRASPQ_RIG": rig, "GRASPQ_ZENOH_CONFIG": path}
    services = [
        Proc("-m", "common.cli", "hand", "--sim", env=by_env),
        Proc("-m", "common.cli", "tactile", "--sim", "--zenoh-config", path, env={"GRASPQ_RIG": rig}),
        Proc("-m", "common.cli", "tracker", "--sim", env=by_file_var),
        Proc("-m", "common.cli", "quality", "--zenoh-config", path, env={"GRASPQ_RIG": rig}),
    ]
    try:
        names = {"hand", "tactile", "tracker", "quality"}

        def all_answer() -> list[dict[str, Any]] | None:
            for proc in services:
                assert proc.popen.poll() is None, proc.output()[-2000:]
            out = run("status", "--json", "--window", "0.5", "--zenoh-config", path, env={"GRASPQ_RIG": rig})
            rows = json.loads(out.stdout) if out.returncode == 0 else []
            return rows if {r["service"] for r in rows if "rates" in r} >= names else None

        rows = wait_for(all_answer, timeout=180, step=1.0)
        assert {r["service"] for r in rows} == names
        # status, plain lines without a terminal, by GRASPQ_CONNECT + GRASPQ_RIG
        out = run("status", "--timeout", "5", env=by_env)
        assert out.returncode == 0, out.stderr
        assert sorted(line.split()[0] for line in out.stdout.splitlines()) == [f"service={n}" for n in sorted(names)]
        assert "servo=" in next(line for line in out.stdout.splitlines() if line.startswith("service=hand"))
        # query: a short key goes under GRASPQ_RIG; GRASPQ_CONNECT is above the file's endpoint
        env = {"GRASPQ_RIG": rig, "GRASPQ_CONNECT": nowhere}
        out = run("query", "hand/status", "--timeout", "1", "--zenoh-config", path, env=env)
        assert out.returncode == 1
        assert nowhere.removeprefix("tcp/") in out.stderr or "no reply" in out.stderr, out.stderr
        out = run("query", "hand/status", "--indent", "0", env=by_file_var)
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout.splitlines()[0])["rig"] == rig
        # watch, no terminal: plain lines about this rig's metrics key, and quality's status is reached
        out = run("watch", "--duration", "6", env=by_file_var)
        assert out.returncode == 0, out.stderr
        lines = out.stdout.splitlines()
        assert lines, out.stderr
        assert all(line.startswith(("seq=", "waiting for metrics on ")) for line in lines), lines
        assert any(line.startswith("seq=") or f"graspq/{rig}/quality/metrics (quality " in line for line in lines)
        # the client, from the environment alone
        monkeypatch.setenv("GRASPQ_RIG", rig)
        monkeypatch.setenv("GRASPQ_ZENOH_CONFIG", path)
        with Client() as client:
            assert client.status("tracker")["rig"] == rig
            assert client.options.connect == [rig_router]
    finally:
        for proc in services:
            proc.stop()


def test_the_router_listens_where_its_config_file_says(tmp_path: Path) -> None:
    port = free_port()
    path = zenoh_file(tmp_path, {"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}})
    # GRASPQ_CONNECT names where clients go; the router must not try to connect there.
    with Proc(
        "-m", "common.cli", "router", "--no-auth", "--zenoh-config", path, env={"GRASPQ_CONNECT": DEFAULT_ENDPOINT}
    ) as router:
        wait_for(lambda: port_open(port) or router.popen.poll() is not None, timeout=20)
        assert router.popen.poll() is None, router.output()
        with Client(connect=[f"tcp/127.0.0.1:{port}"]) as client:
            assert client.statuses(timeout=0.5) == []  # reached, and nothing on rig default answers
