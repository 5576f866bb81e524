"""``--streams udp``: joints, forces, pose and metrics best effort on a UDP link beside each TCP
one, so a lost packet costs one sample instead of holding the stream (docs/network.md)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from common.session import STREAM_OPEN_TIMEOUT_MS, make_config, resolve
from tests.helpers import Proc
from tests.netlab import Lab, missing_tools, sh

pytestmark = pytest.mark.timeout(240)

#: two sessions over the router: a service's stream and command publishers, and a subscriber;
#: 50 of each per phase, the counts printed after each; the second phase waits for a file
PROBE = """
import json, os, sys, time
from common.service import Service, ServiceConfig
from common.session import open_session, resolve
options = resolve(connect=[sys.argv[1]])
got = {"stream": 0, "command": 0}
def count(name):
    return lambda sample: got.__setitem__(name, got[name] + 1)
with Service("probe", ServiceConfig(rig="streams", zenoh=options)) as svc, open_session(options) as other:
    subs = [other.declare_subscriber(f"graspq/streams/{name}", count(name)) for name in got]
    stream = svc.publisher("graspq/streams/stream", drop=True)
    command = svc.publisher("graspq/streams/command")
    time.sleep(1.0)
    for phase in range(2):
        deadline = time.monotonic() + 30
        while phase and not os.path.exists(sys.argv[2]) and time.monotonic() < deadline:
            time.sleep(0.05)
        got.update(stream=0, command=0)
        for _ in range(50):
            stream.put(b"s")
            command.put(b"c")
            time.sleep(0.01)
        time.sleep(1.0)
        print(json.dumps({**got, "stream_link": svc.status().get("stream_link")}), flush=True)
"""


def get(config: Any, key: str) -> Any:
    return json.loads(config.get_json(key))


def test_udp_streams_add_a_udp_twin_to_each_tcp_endpoint() -> None:
    options = resolve(connect=["tcp/10.1.2.3:7447#so_sndbuf=65000", "tcp/[::1]:7448?prio=1-7"], streams="udp", env={})
    config = make_config(options)
    assert get(config, "connect/endpoints") == [
        {"strategy": "allOf", "locators": ["tcp/10.1.2.3:7447#so_sndbuf=65000", "udp/10.1.2.3:7447?rel=0"]},
        {"strategy": "allOf", "locators": ["tcp/[::1]:7448?prio=1-7", "udp/[::1]:7448?prio=1-7;rel=0"]},
    ]
    assert get(config, "transport/unicast/max_links") == 2
    assert get(config, "transport/unicast/open_timeout") == STREAM_OPEN_TIMEOUT_MS  # each try of a lost handshake
    router = make_config(resolve(router=True, env={"GRASPQ_STREAMS": "udp"}))
    assert get(router, "listen/endpoints") == ["tcp/127.0.0.1:7447", "udp/127.0.0.1:7447?rel=0"]
    plain = make_config(resolve(connect=["tcp/10.1.2.3:7447"], env={}))
    assert get(plain, "connect/endpoints") == ["tcp/10.1.2.3:7447"]
    assert get(plain, "transport/unicast/max_links") == 1
    assert get(plain, "transport/unicast/open_timeout") == 10000  # Zenoh's own


@pytest.mark.parametrize(
    ("kwargs", "env", "field"),
    [
        ({"streams": "quic"}, {}, "--streams: 'quic' is not one of tcp, udp"),
        ({}, {"GRASPQ_STREAMS": "fast"}, "GRASPQ_STREAMS: 'fast' is not one of tcp, udp"),
        ({"streams": "udp", "connect": ["tls/10.1.2.3:7447"]}, {}, "--streams udp: 'tls/10.1.2.3:7447' is not a tcp/"),
    ],
)
def test_bad_streams_settings_are_one_sentence(kwargs: dict[str, Any], env: dict[str, str], field: str) -> None:
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("(", r"\(")):
        resolve(env=env, **kwargs)


def counts(proc: Proc) -> dict[str, int]:
    line = proc.readline(timeout=120)
    assert line.startswith("{"), proc.output()[-2000:]
    return dict(json.loads(line))


def probe(lab: Lab, tmp_path: Path, between: Callable[[], None]) -> tuple[dict[str, int], dict[str, int]]:
    """The probe's two phases, ``between`` run between them."""
    go = tmp_path / f"go-{len(lab.procs)}"
    proc = lab.run("host", "-c", PROBE, lab.endpoint("host"), str(go))
    first = counts(proc)
    between()
    go.touch()
    return first, counts(proc)


def drop_udp(ns: str) -> None:
    rules = (
        "table inet gqudp {\n chain input { type filter hook input priority 0; policy accept;\n"
        "  meta l4proto udp drop\n }\n}\n"
    )
    sh("nft", "-f", "-", ns=ns, stdin=rules)


@pytest.mark.skipif(missing_tools(loss=True) is not None, reason=str(missing_tools(loss=True)))
def test_streams_travel_on_the_udp_link_and_commands_on_the_tcp_one(tmp_path: Path) -> None:
    """UDP blocked at the router between two phases: with ``--streams udp`` the stream is lost
    and the commands kept (so the stream was on the UDP link); a session opened while UDP is
    blocked has its TCP link alone and carries both on it; the default keeps both on TCP."""
    every = {"stream": 50, "command": 50}
    with Lab(["host"], transport="tcp+udp") as lab:
        lab.start_router()
        on_udp, lost = {**every, "stream_link": "udp"}, {"stream": 0, "command": 50, "stream_link": "udp"}
        assert probe(lab, tmp_path, lambda: drop_udp(lab.router_ns)) == (on_udp, lost)
        on_tcp = {**every, "stream_link": "tcp"}  # opened three times for a UDP link, then kept on TCP
        assert probe(lab, tmp_path, lambda: None) == (on_tcp, on_tcp)
    with Lab(["host"]) as lab:
        lab.start_router()
        plain = {**every, "stream_link": None}  # the default says nothing of a UDP link
        assert probe(lab, tmp_path, lambda: drop_udp(lab.router_ns)) == (plain, plain)
