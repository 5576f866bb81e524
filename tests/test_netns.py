"""Two 'machines' (network namespaces this test creates, joined by a veth pair, with 20 ms of delay
where netem exists): the router and the quality service on one, a script querying from the other."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from tests.helpers import ROOT

pytestmark = [
    pytest.mark.timeout(90),
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2"),
]

SUFFIX = str(os.getpid())
LAB, DESK = f"gq-lab-{SUFFIX}", f"gq-desk-{SUFFIX}"
LAB_IP, DESK_IP = "10.231.0.1", "10.231.0.2"  # inside the test's own namespaces only


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=10)


@pytest.fixture
def two_hosts() -> Iterator[None]:
    try:
        sh("ip", "netns", "add", LAB)
        sh("ip", "netns", "add", DESK)
        sh("ip", "link", "add", f"gql{SUFFIX}"[:15], "type", "veth", "peer", "name", f"gqd{SUFFIX}"[:15])
        for ns, dev, addr in ((LAB, f"gql{SUFFIX}"[:15], LAB_IP), (DESK, f"gqd{SUFFIX}"[:15], DESK_IP)):
            sh("ip", "link", "set", dev, "netns", ns)
            sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            sh("ip", "-n", ns, "link", "set", dev, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        # 20 ms of delay between the hosts where the kernel has netem (not every machine does)
        subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                DESK,
                "tc",
                "qdisc",
                "add",
                "dev",
                f"gqd{SUFFIX}"[:15],
                "root",
                "netem",
                "delay",
                "20ms",
            ],
            capture_output=True,
            check=False,
            timeout=10,
        )
    except subprocess.CalledProcessError as exc:
        for ns in (LAB, DESK):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
        pytest.skip(f"network namespaces unavailable: {exc.stderr.decode().strip()}")
    try:
        yield
    finally:
        for ns in (LAB, DESK):  # deleting a namespace removes its end of the veth pair too
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False, timeout=10)


def in_ns(ns: str, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, *args],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def test_a_script_on_another_host_scores_a_grasp_remotely(two_hosts: None) -> None:
    endpoint = f"tcp/{LAB_IP}:7447"
    router = in_ns(LAB, "-m", "common.router", "--listen", endpoint)
    quality = in_ns(LAB, "-m", "services.quality", "--connect", endpoint, "--rig", "net")
    try:
        grasp = (
            '{"mu": 0.5, "edges": 8, "contacts": ['
            '{"position": [1, 0, 0], "normal": [-1, 0, 0]},'
            '{"position": [-0.5, 0.8660254037844386, 0], "normal": [0.5, -0.8660254037844386, 0]},'
            '{"position": [-0.5, -0.8660254037844386, 0], "normal": [0.5, 0.8660254037844386, 0]}]}'
        )
        deadline = time.monotonic() + 40
        out = b""
        while time.monotonic() < deadline:  # until the service is up on the other host
            query = in_ns(DESK, "-m", "common", "query", "quality/evaluate", "--rig", "net", "--connect", endpoint,
                          "--payload", grasp, "--timeout", "2")  # fmt: skip
            out, err = query.communicate(timeout=30)
            if query.returncode == 0:
                break
            time.sleep(0.5)
        assert query.returncode == 0, err
        assert json.loads(out)["unit"]["q_lrw"] == pytest.approx(0.6, rel=1e-9)  # validation.md
    finally:
        stop(quality)
        stop(router)
