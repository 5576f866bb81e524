"""Real Zenoh over loopback: a router and two clients exchange every message type and a query."""

from __future__ import annotations

import json
import math
import queue
import threading

import pytest
import zenoh

from common.keys import Keys
from common.messages import ENCODING, Forces, Joints, Message, Pose, pack, unpack_map
from common.service import Service, ServiceConfig
from common.session import ZenohOptions, make_config
from tests.helpers import client, query_map, wait_for

pytestmark = pytest.mark.timeout(60)

MESSAGES: list[Message] = [
    Joints(1.0, 1, [0.1] * 16),
    Forces(1.0, 2, {"index": [0.0, 0.0, 1.0]}),
    Pose(1.0, 3, [0.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0]),
]


def test_multicast_scouting_is_off_in_every_default() -> None:
    for mode in ("client", "peer", "router"):
        config = make_config(ZenohOptions(mode=mode))
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_two_clients_exchange_each_message_type(router: str) -> None:
    keys = Keys("contract")
    got: queue.Queue[tuple[str, str, bytes]] = queue.Queue()
    with client(router) as sub_session, client(router) as pub_session:
        sub = sub_session.declare_subscriber(
            f"{keys.root}/**",
            lambda s: got.put((str(s.key_expr), str(s.encoding), s.payload.to_bytes())),
        )
        routes = {Joints: keys.joints, Forces: keys.forces, Pose: keys.pose}
        publishers = {
            cls: pub_session.declare_publisher(key, encoding=zenoh.Encoding(ENCODING)) for cls, key in routes.items()
        }

        def matched() -> bool:
            return all(p.matching_status.matching for p in publishers.values())

        wait_for(matched, timeout=10)
        for msg in MESSAGES:
            publishers[type(msg)].put(msg.encode())
        received = [got.get(timeout=5) for _ in MESSAGES]
        sub.undeclare()
    by_key = {key: (enc, payload) for key, enc, payload in received}
    for msg in MESSAGES:
        encoding, payload = by_key[routes[type(msg)]]
        assert encoding == ENCODING
        assert type(msg).decode(payload) == msg


def test_query_between_clients(router: str) -> None:
    key = "graspq/contract/test/echo"

    def answer(query: zenoh.Query) -> None:
        request = unpack_map(query.payload.to_bytes()) if query.payload else {}
        query.reply(key, pack({"echo": request.get("x"), "params": str(query.parameters)}))

    with client(router) as server, client(router) as asker:
        queryable = server.declare_queryable(key, answer)
        replies = wait_for(
            lambda: [
                unpack_map(r.ok.payload.to_bytes())
                for r in asker.get(f"{key}?n=3", payload=pack({"x": 41}), timeout=1.0)
                if r.ok is not None
            ],
            timeout=10,
        )
        queryable.undeclare()
    assert replies == [{"echo": 41, "params": "n=3"}]


def test_service_status_and_liveliness(router: str) -> None:
    stop = threading.Event()
    config = ServiceConfig(rig="contract", zenoh=ZenohOptions(connect=[router]), stop=stop)
    with Service("probe", config) as svc, client(router) as session:
        svc.set_state("running")
        svc.set_device(model="probe-1")
        svc.counters.inc("received", 3)
        svc.counters.drop("bad_payload", "test")
        status = wait_for(lambda: query_map(session, svc.keys.status("probe"), 1.0))[0]
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get(svc.keys.alive_all, timeout=2)]
    assert status["state"] == "running"
    assert status["device"] == {"model": "probe-1"}
    assert status["counters"]["received"] == 3
    assert status["counters"]["dropped"] == {"bad_payload": 1}
    assert status["uptime"] >= 0 and math.isfinite(status["uptime"])
    assert "graspq/contract/@alive/probe" in tokens
    with client(router) as session:

        def gone() -> bool:
            return not list(session.liveliness().get("graspq/contract/@alive/*", timeout=1.0))

        assert wait_for(gone, timeout=10)


def test_device_queries_refuse_wildcards(router: str) -> None:
    from common.service import exact_key

    calls: list[str] = []
    key = "graspq/contract/tactile/zero"

    def on_zero(query: zenoh.Query) -> None:
        if exact_key(query, key):
            calls.append(str(query.key_expr))
            query.reply(key, b"ok")

    with client(router) as server, client(router) as asker:
        queryable = server.declare_queryable(key, on_zero)
        wait_for(lambda: [r for r in asker.get(key, timeout=1.0) if r.ok is not None], timeout=10)
        replies = list(asker.get("graspq/contract/**", timeout=2.0))
        queryable.undeclare()
    assert calls == [key]
    assert replies and all(r.err is not None for r in replies)
    assert "exact key" in replies[0].err.payload.to_string()


def test_state_logs_each_change_of_state_and_its_detail_at_most_once_a_second(caplog) -> None:
    """A stale stream's detail changes with every sample (its age): one log line, not 1,000 a second."""
    import logging

    svc = Service("quality", ServiceConfig())
    with caplog.at_level(logging.INFO, logger="graspq.quality"):
        for k in range(200):
            svc.set_state("stale", f"joints stale ({0.06 + 0.001 * k:.3f} s old)")
        svc.set_state("running")
        svc.set_state("stale", "pose stale (0.100 s old)")
    lines = [r.getMessage() for r in caplog.records]
    first = "state stale: joints stale (0.060 s old)"
    assert lines == [first, "state running", "state stale: pose stale (0.100 s old)"]
    assert svc.status()["detail"] == "pose stale (0.100 s old)"  # status always has the newest


def test_an_error_reply_in_any_bytes_is_a_query_error_not_a_crash(router: str) -> None:
    """A replier's error payload is not always text: the client names it instead of raising on it."""
    from common.client import QueryError, get

    key = "graspq/contract/tactile/zero"
    with client(router) as server, client(router) as asker:
        queryable = server.declare_queryable(key, lambda q: q.reply_err(b"\xff\x00not text"))
        try:
            wait_for(lambda: list(asker.get(key, timeout=1.0)), timeout=10)
            with pytest.raises(QueryError, match="not text"):
                get(asker, key, timeout=2.0)
        finally:
            queryable.undeclare()


def test_status_can_be_read_while_fields_are_added() -> None:
    """A service adds its status fields as it starts, while a status query may already be reading
    them on one of Zenoh's threads: each read gives the fields added so far, never an error."""
    svc = Service("probe", ServiceConfig())
    svc.add_status("slow", lambda: threading.Event().wait(0.002))  # gives up the GIL mid-read
    errors: list[BaseException] = []
    done = threading.Event()

    def read() -> None:
        for _ in range(500):  # bounded: about 1 s
            if done.is_set():
                return
            try:
                svc.status()
            except RuntimeError as exc:  # "dictionary changed size during iteration"
                errors.append(exc)
                return

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for k in range(200):
            svc.add_status(f"field{k}", lambda k=k: k)
            threading.Event().wait(0.001)
    finally:
        done.set()
        reader.join(timeout=10)
    assert not errors, errors
    status = svc.status()
    assert status["field199"] == 199 and status["slow"] is False
