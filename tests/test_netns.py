"""Separate 'machines': network namespaces this test makes (tests/netlab.py), each joined to the
router's by its own veth link. The rig as a lab spreads it: the router on one, the device services
on another, the quality service on a third and a script on a fourth; logged in with the
credentials the router made, where graspq has them (common/security.py)."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.netlab import DEVICES, HAS_SECURITY, Lab, NsProc, missing_tools, state_env

pytestmark = [
    pytest.mark.core,
    pytest.mark.timeout(240),
    pytest.mark.skipif(missing_tools() is not None, reason=str(missing_tools())),
]

RIG = "netns"
GRASP = (
    '{"mu": 0.5, "edges": 8, "contacts": ['
    '{"position": [1, 0, 0], "normal": [-1, 0, 0]},'
    '{"position": [-0.5, 0.8660254037844386, 0], "normal": [0.5, -0.8660254037844386, 0]},'
    '{"position": [-0.5, -0.8660254037844386, 0], "normal": [0.5, 0.8660254037844386, 0]}]}'
)


def finished(proc: NsProc, timeout: float = 60.0) -> tuple[int, str]:
    out = proc.communicate(timeout)
    return int(proc.popen.returncode), out


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    made = Lab(["devices", "quality", "client"], env=state_env(str(tmp_path)))
    try:
        made.__enter__()
    except subprocess.CalledProcessError as exc:  # e.g. a container without CAP_SYS_ADMIN
        pytest.skip(f"network namespaces unavailable: {exc.stderr.strip()}")
    try:
        yield made
    finally:
        made.close()


class Logins:
    """Each role's client config (None everywhere when graspq has no authentication)."""

    def __init__(self, tmp_path: Path) -> None:
        self.creds = None
        if HAS_SECURITY:
            from common import security

            self.creds = security.prepare(tmp_path / "secrets", RIG)

    def router_args(self) -> tuple[str, ...]:
        return ("--secrets", str(self.creds.directory), "--rig", RIG) if self.creds else ()

    def args(self, role: str) -> tuple[str, ...]:
        return ("--zenoh-config", str(self.creds.config(role))) if self.creds else ()


def start_rig(lab: Lab, logins: Logins) -> None:
    lab.start_router(*logins.router_args())
    for device in DEVICES:
        lab.run("devices", "-m", f"services.{device}", "--sim", "--connect", lab.endpoint("devices"),
                "--rig", RIG, *logins.args(device))  # fmt: skip
    lab.run("quality", "-m", "services.quality", "--connect", lab.endpoint("quality"), "--rig", RIG,
            *logins.args("quality"))  # fmt: skip


def logs(lab: Lab) -> str:
    return "\n".join(f"--- {' '.join(p.args[:2])}:\n{p.output()[-1500:]}" for p in lab.procs)


def test_metrics_flow_from_the_devices_host_to_a_script_on_another(lab: Lab, tmp_path: Path) -> None:
    logins = Logins(tmp_path)
    start_rig(lab, logins)
    viewer = logins.args("viewer")
    collector = lab.run("client", "-m", "tests.netlab", "collect", "--connect", lab.endpoint("client"),
                        "--rig", RIG, "--seconds", "3", "--warmup", "1", "--wait", "120", *viewer)  # fmt: skip
    code, out = finished(collector, timeout=200)
    assert code == 0 and out.strip(), logs(lab)
    result = json.loads(out.strip().splitlines()[-1])
    assert result.get("count", 0) > 0, f"{result}\n{logs(lab)}"
    assert result["rate"] > 10, result
    # it answered status too; on a busy host the metrics can fall under half their rate, and the
    # status then says so (degraded, naming the rate the forces allow)
    quality = result["quality"]
    assert quality.get("state") in ("running", "stale") or "the forces allow" in quality.get("detail", ""), result
    query = lab.run("client", "-m", "common", "query", "quality/evaluate", "--rig", RIG, "--connect",
                    lab.endpoint("client"), "--payload", GRASP, "--timeout", "5", *viewer)  # fmt: skip
    code, out = finished(query)
    assert code == 0, query.output()
    assert json.loads(out)["unit"]["q_lrw"] == pytest.approx(0.6, rel=1e-9)  # validation.md


@pytest.mark.skipif(not HAS_SECURITY, reason="graspq has no authentication yet (common/security.py)")
def test_an_anonymous_client_is_refused_and_a_viewer_cannot_command_the_hand(lab: Lab, tmp_path: Path) -> None:
    logins = Logins(tmp_path)
    start_rig(lab, logins)
    endpoint = lab.endpoint("client")
    # the rig is up and reachable from the client host with a login
    status = lab.run("client", "-m", "common", "query", "hand/status", "--rig", RIG, "--connect", endpoint,
                     "--timeout", "5", *logins.args("viewer"))  # fmt: skip
    code, _ = finished(status)
    for _ in range(30):  # until the hand service is up on the other host
        if code == 0:
            break
        status = lab.run("client", "-m", "common", "query", "hand/status", "--rig", RIG, "--connect", endpoint,
                         "--timeout", "5", *logins.args("viewer"))  # fmt: skip
        code, _ = finished(status)
    assert code == 0, status.output() + logs(lab)
    anonymous = lab.run("client", "-m", "common", "query", "hand/status", "--rig", RIG, "--connect", endpoint,
                        "--timeout", "5")  # fmt: skip
    code, out = finished(anonymous)
    assert code != 0 and not out.strip(), f"an anonymous session was answered: {out}"
    # a viewer's commands do not reach the hand; then the operator's do (so the path was open).
    # Counted as they arrive (the simulated hand's watchdog may turn the servo off on a busy host).
    script = (
        "import sys, time, msgpack\n"
        "from common.messages import unpack_map\n"
        "from common.session import ZenohOptions, open_session\n"
        "cfg, ep, rig, check = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == 'check'\n"
        "with open_session(ZenohOptions(mode='client', connect=[ep], config_file=cfg)) as s:\n"
        "    time.sleep(1.0)\n"
        "    s.put(f'graspq/{rig}/hand/servo', 'on')\n"
        "    s.put(f'graspq/{rig}/hand/target', msgpack.packb({'pose': 'pinch'}))\n"
        "    time.sleep(2.0)\n"
        "    if check:\n"
        "        for r in s.get(f'graspq/{rig}/hand/status', timeout=5):\n"
        "            c = unpack_map(r.ok.payload.to_bytes())['counters']\n"
        "            print(c.get('servo_on', 0) + c.get('targets', 0))\n"
    )
    assert logins.creds is not None
    viewer = lab.run("client", "-c", script, str(logins.creds.config("viewer")), endpoint, RIG, "check")
    code, out = finished(viewer)
    assert code == 0 and out.split() == ["0"], f"the hand took a viewer's commands: {out} {viewer.output()}"
    operator = lab.run("client", "-c", script, str(logins.creds.config("operator")), endpoint, RIG, "check")
    code, out = finished(operator)
    assert code == 0 and out.split() == ["2"], f"the operator's commands: {out} {operator.output()}"


def test_the_namespaces_are_removed(tmp_path: Path) -> None:
    """Everything a Lab makes is gone after it, also when its body fails."""
    from tests.netlab import sh

    names: list[str] = []
    sleeper: list[NsProc] = []
    with pytest.raises(RuntimeError), Lab(["a", "b"]) as made:
        names = [made.router_ns, *(h.ns for h in made.by_name.values())]
        sleeper.append(made.run("a", "-c", "import time; time.sleep(60)"))
        raise RuntimeError("the body fails")
    assert sleeper and not sleeper[0].alive()
    left = sh("ip", "netns", "list")
    assert names and not any(name in left for name in names), left
