"""``graspq ros2 --router``: the bridge as the rig's router, with ``graspq router``'s login and
access control, so graspq's samples reach ROS without a second hop (docs/ros2.md)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from common import security
from common.messages import Forces
from common.session import SessionError
from services.ros2 import codec
from tests.helpers import Proc, client, free_port, port_open, query_map, wait_for
from tests.test_ros2_bridge import DDS, Collector
from tests.test_ros2_format import independent
from tests.test_security import login

pytestmark = [pytest.mark.core, pytest.mark.timeout(120)]
RIG = "hosted"
FORCES = f"graspq/{RIG}/tactile/forces"
INDEX = f"0/graspq/{RIG}/tactile/index/wrench/{DDS[codec.WRENCH_STAMPED]}/{codec.type_hash(codec.WRENCH_STAMPED)}"
ROS_SIDE = f"0/graspq/{RIG}/**"


@contextlib.contextmanager
def hosted(*args: str) -> Iterator[tuple[Proc, str]]:
    """``graspq ros2 --router`` on a free loopback port."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Proc("-m", "services.ros2", "--router", "--listen", endpoint, "--rig", RIG, "--no-sensor-tf", *args) as proc:
        wait_for(lambda: port_open(port) or proc.popen.poll() is not None, timeout=20)
        assert proc.popen.poll() is None, proc.output()
        yield proc, endpoint


def send_until(session: zenoh.Session, got: Collector, force: list[float]) -> bytes:
    """Publish forces until the subscriber's declaration has reached the bridge and one arrived;
    the first WrenchStamped payload."""

    def sent() -> list[tuple[bytes, bytes | None]]:
        session.put(FORCES, Forces(1000.0, 0, {"index": force}).encode())
        return got.on(INDEX)

    return bytes(wait_for(sent, timeout=20, step=0.1)[0][0])


def test_open_router_bridges_to_ros_and_answers_its_status() -> None:
    with hosted("--no-auth") as (proc, endpoint):
        with client(endpoint) as device, client(endpoint) as node:
            got = Collector(node, ROS_SIDE)
            wrench = independent(codec.WRENCH_STAMPED, send_until(device, got, [0.25, -0.5, 3.0]))
            assert (wrench.wrench.force.x, wrench.wrench.force.z) == (0.25, 3.0)
            assert wrench.header.frame_id == "index_sensor"
            # the bridge answers status from its start; it is running once its node is up
            key = f"graspq/{RIG}/ros2/status"
            status = wait_for(lambda: [r for r in query_map(node, key, timeout=1.0) if r["state"] == "running"], 10)[0]
            assert status["ros2"]["node"] == "graspq_bridge"
            got.sub.undeclare()
        assert proc.stop() == 0
        assert "--no-auth: no login and no access control" in proc.output()


def test_secured_router_gives_ros_keys_to_the_ros2_role_only(tmp_path: Path) -> None:
    secrets = tmp_path / "secrets"
    with hosted("--secrets", str(secrets)) as (proc, endpoint):
        assert f"credentials for rig {RIG!r} in {secrets}" in proc.readline()
        creds = security.prepare(secrets, RIG)  # the router's, read back
        with pytest.raises(SessionError):
            login(endpoint, None).close()  # anonymous: refused, as by graspq router
        with (
            login(endpoint, creds.config("tactile")) as device,
            login(endpoint, creds.config("ros2")) as node,
            login(endpoint, creds.config("viewer")) as viewer,
        ):
            on_node, on_viewer = Collector(node, ROS_SIDE), Collector(viewer, ROS_SIDE)
            wrench = independent(codec.WRENCH_STAMPED, send_until(device, on_node, [0.0, 0.0, 1.5]))
            assert wrench.wrench.force.z == 1.5
            assert on_viewer.samples == []  # the ROS side is the ros2 role's alone
            for got in (on_node, on_viewer):
                got.sub.undeclare()


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("--no-auth",), "--no-auth: a router's setting, only with --router"),
        (("--secrets", "/tmp/x"), "--secrets: a router's setting, only with --router"),
        (("--router", "--listen", "nonsense"), "--connect/--listen: 'nonsense' is not an endpoint"),
        (("--router", "--mode", "client"), "--mode client: --router makes the bridge a router"),
    ],
)
def test_router_flags_without_router_are_one_sentence(args: tuple[str, ...], says: str) -> None:
    with Proc("-m", "services.ros2", *args) as proc:
        assert proc.popen.wait(30) == 2
        assert says in proc.output()
