"""Secure by default: a real ``graspq router`` on loopback with usrpwd login and per-role access
control; sessions log in with the client configs the router wrote (docs/security.md)."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from common import security
from common.keys import Keys
from common.messages import Event
from common.session import SessionError, ZenohOptions, open_session
from tests.helpers import ROOT, Proc, free_port, port_open, query_map, start_router, wait_for

pytestmark = [pytest.mark.core, pytest.mark.timeout(120)]
RIG = "sec"
KEYS = Keys(RIG)
TARGET = KEYS.of("hand", "target")


def login(endpoint: str, config: Path | None) -> zenoh.Session:
    """A client session to ``endpoint`` with the client config ``config`` (None: anonymous)."""
    return open_session(ZenohOptions(mode="client", connect=[endpoint], config_file=str(config) if config else None))


@pytest.fixture
def secure(tmp_path: Path) -> Iterator[tuple[str, security.Credentials]]:
    """A secured router for rig ``sec`` and the credentials it made."""
    secrets = tmp_path / "secrets"
    proc, endpoint = start_router(args=("--secrets", str(secrets), "--rig", RIG))
    with proc:
        assert str(secrets) in proc.readline()
        yield endpoint, security.prepare(secrets, RIG)


class Inbox:
    """Samples a subscriber received, by key."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def count(self, key: str) -> int:
        with self.lock:
            return self.keys.count(key)


def test_the_router_makes_private_credentials_once_and_keeps_them(tmp_path: Path) -> None:
    secrets = tmp_path / "graspq" / "lab"
    args = ("-m", "common.router", "--init-only", "--rig", "lab", "--secrets", str(secrets))
    with Proc(*args) as first:
        assert first.popen.wait(30) == 0, first.output()
        assert str(secrets) in first.readline()
    assert stat.S_IMODE(secrets.stat().st_mode) == 0o700
    files = {p.name for p in secrets.iterdir()}
    assert files == {"passwords", "router.json5", *(f"{role}.json5" for role in security.ROLES)}
    for path in secrets.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    passwords = security.read_passwords(secrets / "passwords")
    assert set(passwords) == set(security.ROLES) and len(set(passwords.values())) == len(passwords)
    with Proc(*args) as second:
        assert second.popen.wait(30) == 0, second.output()
    assert security.read_passwords(secrets / "passwords") == passwords
    # each role's client config logs in as that role and nothing else
    hand = zenoh.Config.from_file(str(secrets / "hand.json5"))
    assert json.loads(hand.get_json("transport/auth/usrpwd/user")) == "hand"
    assert json.loads(hand.get_json("transport/auth/usrpwd/password")) == passwords["hand"]
    router = zenoh.Config.from_file(str(secrets / "router.json5"))
    assert json.loads(router.get_json("access_control/enabled")) is True
    assert json.loads(router.get_json("scouting/multicast/enabled")) is False


def test_the_default_directory_is_under_the_user_config_home(tmp_path: Path) -> None:
    with Proc("-m", "common.router", "--init-only", "--rig", "lab2", env={"XDG_CONFIG_HOME": str(tmp_path)}) as init:
        assert init.popen.wait(30) == 0, init.output()
    assert security.read_passwords(tmp_path / "graspq" / "lab2" / "passwords").keys() == set(security.ROLES)


def test_router_json5_secures_a_router_as_zenohd_would(tmp_path: Path) -> None:
    """The file compose gives zenohd, here given to ``graspq router --zenoh-config``."""
    creds = security.prepare(tmp_path / "secrets", RIG)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Proc("-m", "common.router", "--zenoh-config", str(creds.router_config), "--listen", endpoint) as router:
        wait_for(lambda: port_open(port) or router.popen.poll() is not None, timeout=30)
        assert router.popen.poll() is None, router.output()
        with pytest.raises(SessionError):
            login(endpoint, None)
        with login(endpoint, creds.config("viewer")) as viewer:
            assert list(viewer.info.routers_zid())
    # the checked-in example holds the same access control as one generated for rig "default"
    generated = security.prepare(tmp_path / "default", "default").router_config
    example = ROOT / "config" / "zenoh" / "router.json5"
    acl = [json.loads(zenoh.Config.from_file(str(p)).get_json("access_control")) for p in (generated, example)]
    assert acl[0] == acl[1] and acl[0]["enabled"] is True


def test_a_bad_credentials_file_is_one_sentence_and_exit_2(tmp_path: Path) -> None:
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    (secrets / "passwords").write_text("hand-without-a-password\n")
    with Proc("-m", "common.router", "--secrets", str(secrets), "--listen", f"tcp/127.0.0.1:{free_port()}") as bad:
        assert bad.popen.wait(30) == 2
    assert "line 1 is not user:password" in bad.output()
    with Proc("-m", "common.router", "--tls-cert", str(tmp_path / "none.pem"), "--tls-key", "x") as bad:
        assert bad.popen.wait(30) == 2
    assert "--tls-cert" in bad.output()


def test_anonymous_and_wrong_password_sessions_are_refused(
    secure: tuple[str, security.Credentials], tmp_path: Path
) -> None:
    endpoint, creds = secure
    with pytest.raises(SessionError):
        login(endpoint, None)
    wrong = tmp_path / "wrong.json5"
    wrong.write_text(json.dumps(security.client_settings("viewer", creds.passwords["viewer"] + "x")))
    with pytest.raises(SessionError):
        login(endpoint, wrong)
    stranger = tmp_path / "stranger.json5"
    stranger.write_text(json.dumps(security.client_settings("viewer", creds.passwords["hand"])))
    with pytest.raises(SessionError):
        login(endpoint, stranger)  # another role's password is no key to this one
    with login(endpoint, creds.config("viewer")) as viewer:
        assert list(viewer.info.routers_zid())


def test_a_viewer_reads_metrics_but_cannot_command_the_hand_nor_tare(secure: tuple[str, security.Credentials]) -> None:
    endpoint, creds = secure
    with (
        login(endpoint, creds.config("hand")) as hand,
        login(endpoint, creds.config("tactile")) as tactile,
        login(endpoint, creds.config("quality")) as quality,
        login(endpoint, creds.config("viewer")) as viewer,
        login(endpoint, creds.config("operator")) as operator,
    ):
        commands = Inbox()
        tares: list[str] = []
        hand_sub = hand.declare_subscriber(TARGET, commands)

        def on_tare(query: zenoh.Query) -> None:
            tares.append(str(query.key_expr))
            query.reply(KEYS.of("tactile", "zero"), b"ok")

        zero = tactile.declare_queryable(KEYS.of("tactile", "zero"), on_tare)
        status = tactile.declare_queryable(KEYS.status("tactile"), lambda q: q.reply(KEYS.status("tactile"), b"up"))
        seen = Inbox()
        viewer_sub = viewer.declare_subscriber(KEYS.metrics, seen)
        # the operator's command reaches the hand: the path is open, so the viewer's refusal below is the ACL's
        wait_for(lambda: operator.put(TARGET, b'"open"') or commands.count(TARGET))
        wait_for(lambda: quality.put(KEYS.metrics, b"m") or seen.count(KEYS.metrics), timeout=10)
        assert wait_for(lambda: list(viewer.get(KEYS.status("tactile"), timeout=2.0)), timeout=10)[0].ok is not None
        before = commands.count(TARGET)
        for _ in range(20):
            viewer.put(TARGET, b'"grasp"')
            viewer.put(KEYS.of("hand", "servo"), b'"on"')
        assert not [r for r in viewer.get(KEYS.of("tactile", "zero"), timeout=2.0) if r.ok is not None]
        assert tares == []
        # a round trip after the viewer's puts: anything they carried would have arrived by now
        operator.put(TARGET, b'"open"')
        wait_for(lambda: commands.count(TARGET) > before, timeout=10)
        assert commands.count(TARGET) == before + 1
        assert [r.ok is not None for r in operator.get(KEYS.of("tactile", "zero"), timeout=5.0)] == [True]
        assert tares == [KEYS.of("tactile", "zero")]
        for entity in (hand_sub, zero, status, viewer_sub):
            entity.undeclare()


def test_a_device_role_publishes_only_its_own_keys(secure: tuple[str, security.Credentials]) -> None:
    endpoint, creds = secure
    with (
        login(endpoint, creds.config("tactile")) as tactile,
        login(endpoint, creds.config("viewer")) as viewer,
    ):
        seen = Inbox()
        sub = viewer.declare_subscriber(f"{KEYS.root}/**", seen)
        # the viewer hears the tactile service's own key first: from here a forged put would arrive
        wait_for(lambda: tactile.put(KEYS.forces, b"f") or seen.count(KEYS.forces), timeout=10)
        heard = seen.count(KEYS.forces)
        forged = (KEYS.joints, KEYS.metrics, KEYS.pose, TARGET, KEYS.of("sim", "truth"))
        for key in forged:
            tactile.put(key, b"forged")
        token = tactile.liveliness().declare_token(KEYS.alive("hand"))  # pretending the hand is up
        own = tactile.liveliness().declare_token(KEYS.alive("tactile"))
        tactile.put(KEYS.forces, b"f")  # sent after the forged ones, on the same session: arrives after them
        wait_for(lambda: seen.count(KEYS.forces) > heard, timeout=10)
        alive = wait_for(lambda: [str(r.ok.key_expr) for r in viewer.liveliness().get(KEYS.alive_all) if r.ok])
        assert alive == [KEYS.alive("tactile")]
        assert not [key for key in seen.keys if key != KEYS.forces]
        for entity in (sub, token, own):
            entity.undeclare()


def test_wildcard_queries_are_refused_to_every_role(secure: tuple[str, security.Credentials]) -> None:
    endpoint, creds = secure
    with (
        login(endpoint, creds.config("tactile")) as tactile,
        login(endpoint, creds.config("operator")) as operator,
    ):
        asked: list[str] = []

        def on_zero(query: zenoh.Query) -> None:
            asked.append(str(query.key_expr))
            query.reply(KEYS.of("tactile", "zero"), b"ok")

        zero = tactile.declare_queryable(KEYS.of("tactile", "zero"), on_zero)
        wait_for(lambda: [r for r in operator.get(KEYS.of("tactile", "zero"), timeout=1.0) if r.ok], timeout=10)
        assert not list(operator.get(f"{KEYS.root}/**", timeout=2.0))
        assert asked == [KEYS.of("tactile", "zero")]
        zero.undeclare()


def test_metrics_flow_end_to_end_between_logged_in_services(
    secure: tuple[str, security.Credentials], tmp_path: Path
) -> None:
    """Real hand and tactile simulators and the quality service, each with its own role's config."""
    endpoint, creds = secure
    common = ("--connect", endpoint, "--rig", RIG)
    settings = ("--config", "config/quality.yaml")
    with (
        Proc("-m", "services.hand", *common, "--sim", "--zenoh-config", str(creds.config("hand"))) as hand,
        Proc("-m", "services.tactile", *common, "--sim", "--zenoh-config", str(creds.config("tactile"))) as tactile,
        Proc("-m", "services.tracker", *common, "--sim", "--zenoh-config", str(creds.config("tracker"))) as tracker,
        Proc("-m", "services.quality", *common, "--zenoh-config", str(creds.config("quality")), *settings) as quality,
        login(endpoint, creds.config("viewer")) as viewer,
    ):
        procs = (hand, tactile, tracker, quality)
        got: dict[str, int] = {"joints": 0, "forces": 0, "metrics": 0}

        def count(name: str) -> Callable[[zenoh.Sample], None]:
            return lambda sample: got.__setitem__(name, got[name] + 1)

        subs = [viewer.declare_subscriber(getattr(KEYS, name), count(name)) for name in got]
        try:
            wait_for(lambda: all(got.values()) or any(p.popen.poll() is not None for p in procs), timeout=60)
        finally:
            for sub in subs:
                sub.undeclare()
        assert all(got.values()), (got, quality.output()[-2000:])
        alive = {str(r.ok.key_expr).rsplit("/", 1)[1] for r in viewer.liveliness().get(KEYS.alive_all) if r.ok}
        assert alive == {"hand", "tactile", "tracker", "quality"}
        status = query_map(viewer, KEYS.status("quality"))[0]
        assert status["service"] == "quality"


def openssl_ca(directory: Path) -> tuple[Path, Path, Path]:
    """A throwaway CA and a router certificate for ``localhost``/127.0.0.1 signed by it."""
    ca_key, ca, key, csr, cert = (directory / n for n in ("ca.key", "ca.pem", "router.key", "router.csr", "router.pem"))
    ext = directory / "san.ext"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    new_key = ("-newkey", "rsa:2048", "-nodes", "-keyout")
    run("req", "-x509", *new_key, str(ca_key), "-out", str(ca), "-days", "2", "-subj", "/CN=graspq test CA")
    run("req", *new_key, str(key), "-out", str(csr), "-subj", "/CN=localhost")
    sign = ("-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial", "-days", "2", "-extfile", str(ext))
    run("x509", "-req", "-in", str(csr), "-out", str(cert), *sign)
    return ca, cert, key


@pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl to make test certificates")
def test_an_authenticated_session_over_tls(tmp_path: Path) -> None:
    ca, cert, key = openssl_ca(tmp_path)
    port = free_port()
    secrets = tmp_path / "secrets"
    args = ["--secrets", str(secrets), "--rig", RIG, "--tls-ca", str(ca)]
    args += ["--tls-cert", str(cert), "--tls-key", str(key)]
    with Proc("-m", "common.router", "--listen", f"tls/127.0.0.1:{port}", *args) as router:
        wait_for(lambda: port_open(port) or router.popen.poll() is not None, timeout=30)
        assert router.popen.poll() is None, router.output()
        creds = security.prepare(secrets, RIG, security.Tls(cert, key, ca))
        endpoint = f"tls/localhost:{port}"
        with login(endpoint, creds.config("operator")) as operator, login(endpoint, creds.config("hand")) as hand:
            commands = Inbox()
            sub = hand.declare_subscriber(TARGET, commands)
            wait_for(lambda: operator.put(TARGET, b'"open"') or commands.count(TARGET))
            sub.undeclare()
        # the same login without the CA cannot check the router's certificate
        plain = tmp_path / "no-ca.json5"
        plain.write_text(json.dumps(security.client_settings("operator", creds.passwords["operator"])))
        with pytest.raises(SessionError):
            login(endpoint, plain)


def test_the_up_rig_logs_every_child_in_with_its_role(tmp_path: Path) -> None:
    """``graspq up``'s router is secured and each child gets its own role's config."""
    from services.world.rig import Rig
    from services.world.scenario import load as load_scenario

    scenario = load_scenario(None)
    with Rig(None, scenario, f"sec{os.getpid()}", free_port(), tmp_path / "logs") as rig:
        rig.start()
        assert rig.credentials is not None
        with pytest.raises(SessionError):
            login(rig.endpoint, None)
        for name in ("hand", "quality"):
            status = service_status_as(rig.endpoint, rig.rig, name, rig.credentials.config("viewer"))
            assert status["service"] == name
        for name, proc in rig.procs.items():
            line = Path(f"/proc/{proc.pid}/cmdline").read_text().split("\0")
            if name != "router":
                assert line[line.index("--zenoh-config") + 1] == str(rig.credentials.config(name)), name


def service_status_as(endpoint: str, rig: str, service: str, config: Path) -> dict[str, object]:
    with login(endpoint, config) as session:
        replies = wait_for(lambda: query_map(session, f"graspq/{rig}/{service}/status", timeout=1.0), timeout=30)
        return dict(replies[0])


def test_the_replay_role_publishes_the_streams_but_never_commands(secure: tuple[str, security.Credentials]) -> None:
    """``graspq replay`` republishes recorded streams: its role may put them, and its own status,
    but not a command to the hand nor another service's status."""
    endpoint, creds = secure
    with login(endpoint, creds.config("replay")) as replay, login(endpoint, creds.config("viewer")) as viewer:
        seen = Inbox()
        sub = viewer.declare_subscriber(f"{KEYS.root}/**", seen)
        wait_for(lambda: replay.put(KEYS.forces, b"f") or seen.count(KEYS.forces), timeout=10)
        for key in (KEYS.joints, KEYS.pose, KEYS.metrics):
            replay.put(key, b"recorded")
        for key in (TARGET, KEYS.of("hand", "servo"), KEYS.of("quality", "params"), KEYS.status("hand")):
            replay.put(key, b"forged")
        status = replay.declare_queryable(KEYS.status("replay"), lambda q: q.reply(KEYS.status("replay"), b"up"))
        replay.put(KEYS.forces, b"last")  # after everything above, on the same session
        wait_for(lambda: seen.count(KEYS.forces) >= 2, timeout=10)
        # callbacks may run on several threads: wait for each allowed stream rather than assume order
        wait_for(lambda: all(seen.count(k) for k in (KEYS.joints, KEYS.pose, KEYS.metrics)), timeout=10)
        assert [seen.count(k) for k in (KEYS.joints, KEYS.pose, KEYS.metrics)] == [1, 1, 1]
        assert [seen.count(k) for k in (TARGET, KEYS.of("hand", "servo"), KEYS.of("quality", "params"))] == [0, 0, 0]
        assert seen.count(KEYS.status("hand")) == 0
        replies = wait_for(lambda: [r for r in viewer.get(KEYS.status("replay"), timeout=2.0) if r.ok], timeout=10)
        assert replies[0].ok.payload.to_bytes() == b"up"
        for entity in (sub, status):
            entity.undeclare()


def test_the_ros2_role_bridges_ros_keys_and_its_streams_but_never_commands(
    secure: tuple[str, security.Credentials],
) -> None:
    """``graspq ros2`` (and the ROS nodes that log in as its role): ROS topics and graph tokens,
    the streams ``--in`` feeds to quality, never a command; other roles do not see the ROS side."""
    endpoint, creds = secure
    topic = f"7/graspq/{RIG}/hand/joints/sensor_msgs::msg::dds_::JointState_/RIHS01_ab"
    with (
        login(endpoint, creds.config("ros2")) as bridge,
        login(endpoint, creds.config("ros2")) as node,
        login(endpoint, creds.config("viewer")) as viewer,
    ):
        on_ros, on_rig, seen_by_viewer = Inbox(), Inbox(), Inbox()
        subs = [
            # as a ROS node declares them: under the topics the role owns (a "7/**" would be refused)
            node.declare_subscriber("7/graspq/**", on_ros),
            viewer.declare_subscriber(f"{KEYS.root}/**", on_rig),
            viewer.declare_subscriber("7/graspq/**", seen_by_viewer),
        ]
        wait_for(lambda: bridge.put(topic, b"cdr") or on_ros.count(topic), timeout=10)
        token = bridge.liveliness().declare_token(f"@ros2_lv/7/{bridge.info.zid()}/0/0/NN/%/%/graspq_bridge")
        tokens = wait_for(lambda: [r.ok.key_expr for r in node.liveliness().get("@ros2_lv/**", timeout=2.0) if r.ok],
                          timeout=10)  # fmt: skip
        assert any("graspq_bridge" in str(k) for k in tokens)
        bridge.put(KEYS.joints, b"from ros")  # what --in republishes
        for key in (TARGET, KEYS.of("hand", "servo"), KEYS.of("quality", "params"), KEYS.status("hand")):
            bridge.put(key, b"forged")
        bridge.put(KEYS.forces, b"last")  # after everything above, on the same session
        wait_for(lambda: on_rig.count(KEYS.forces) and on_rig.count(KEYS.joints), timeout=10)
        assert [on_rig.count(k) for k in (TARGET, KEYS.of("hand", "servo"), KEYS.of("quality", "params"))] == [0, 0, 0]
        assert on_rig.count(KEYS.status("hand")) == 0
        assert seen_by_viewer.count(topic) == 0  # the ROS side is the ros2 role's alone
        token.undeclare()
        for sub in subs:
            sub.undeclare()


def test_the_operator_marks_each_hold_on_experiment_events(tmp_path: Path) -> None:
    """``graspq up``'s operator brackets each hold with markers a viewer (and so a recorder) receives."""
    from services.world.operator import Operator
    from services.world.rig import Rig
    from services.world.scenario import load as load_scenario

    scenario = load_scenario(None)
    events: list[Event] = []
    with Rig(None, scenario, f"mark{os.getpid()}", free_port(), tmp_path / "logs") as rig:
        rig.start()
        assert rig.credentials is not None
        keys = Keys(rig.rig)
        with (
            login(rig.endpoint, rig.credentials.config("viewer")) as viewer,
            login(rig.endpoint, rig.credentials.config("operator")) as session,
        ):
            sub = viewer.declare_subscriber(keys.of("experiment", "events"), lambda s: events.append(
                Event.decode(s.payload.to_bytes())))  # fmt: skip
            wait_for(lambda: query_map(session, keys.status("quality"), timeout=1.0), timeout=30)
            grasp = scenario.grasps[0]
            records = Operator(session, keys, scenario, hold=0.3).run(lambda s: time.sleep(s) or False, grasps=[grasp])
            wait_for(lambda: len(events) >= 4, timeout=10)
            sub.undeclare()
    assert records[0].complete
    assert [(e.event, e.grasp, e.trial) for e in events] == [
        ("run_start", None, None),
        ("hold_start", grasp.name, 0),
        ("hold_end", grasp.name, 0),
        ("run_end", None, None),
    ]
    assert [e.seq for e in events] == [0, 1, 2, 3]
    assert events[2].stamp - events[1].stamp >= 0.3  # the hold lies between its markers
