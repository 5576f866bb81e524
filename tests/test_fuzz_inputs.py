"""Hypothesis over every subscriber and queryable of every service (issue 16), on the real rig on
loopback: random bytes, deep JSON and msgpack, msgpack maps with list keys, huge strings, valid
messages with one field of a wrong type. Afterwards every service is up, answers status, and
counted what it dropped; every query got a reply; no exception escaped a callback.

``FUZZ_EXAMPLES`` sets the examples per key (default 200; the device queries, which act on a
simulated device each time, get a quarter of them).
"""

from __future__ import annotations

import functools
import json
import os
import string
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from common.messages import ENCODING, FINGERS, Forces, Joints, Pose, unpack_map
from tests.helpers import Proc, client, query_map, service_status, wait_for
from tests.netlab import DEVICES, GRASP, LoopbackRig, MetricsLog, answers, raised

pytestmark = [pytest.mark.core, pytest.mark.timeout(1200)]

RIG = "fuzz"
EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "200"))
REPLY_TIMEOUT = 10.0  # s a query may take to answer (a tare waits for the sensor)

#: a valid payload per key, for the wrong-type strategy to break one field of
TEMPLATES: dict[str, Any] = {
    "hand/target": {"pose": "open"},
    "hand/servo": "off",
    "hand/joints": unpack_map(Joints(time.time(), 1, [0.0] * 16).encode()),
    "tactile/forces": unpack_map(Forces(time.time(), 1, {f: [0.0, 0.0, 0.0] for f in FINGERS}).encode()),
    "tracker/pose": unpack_map(Pose(time.time(), 1, [0.0, 0.0, 0.3], [1.0, 0.0, 0.0, 0.0]).encode()),
    "quality/params": {"mu": 0.5, "edges": 6, "rho": 1.0, "measures": []},
    "quality/evaluate": GRASP,
    "sim/scene": {"object": "cylinder", "position": [0.0, 0.0, 0.1], "orientation": [1.0, 0.0, 0.0, 0.0]},
}
#: key -> the services that take it (each must count what it drops)
SUBSCRIBERS = {
    "hand/target": ("hand",),
    "hand/servo": ("hand",),
    "hand/joints": ("quality",),
    "tactile/forces": ("quality",),
    "tracker/pose": ("quality",),
    "quality/params": ("quality",),
    "sim/scene": ("world",),
}
QUERYABLES = {
    "quality/params": "quality",
    "quality/latest": "quality",
    "quality/history": "quality",
    "quality/evaluate": "quality",
    "tactile/zero": "tactile",
    "tracker/boresight": "tracker",
    **{f"{name}/status": name for name in (*DEVICES, "quality", "world")},
}
ACTS_ON_DEVICE = ("tactile/zero", "tracker/boresight")


# payloads --------------------------------------------------------------------------------------
ints = st.integers(min_value=-(2**63), max_value=2**64 - 1)  # what msgpack can carry
json_values = st.recursive(
    st.none() | st.booleans() | ints | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=20,
)


@st.composite
def deep(draw: st.DrawFn) -> bytes:
    """JSON or msgpack nested deeper than any decoder's recursion, under the 64 KiB cap."""
    depth = draw(st.integers(min_value=500, max_value=30_000))
    if draw(st.booleans()):
        return b"[" * depth + b"]" * depth
    return b"\x91" * depth + b"\xc0"  # msgpack: an array of one, ``depth`` times, then nil


@st.composite
def list_keys(draw: st.DrawFn) -> bytes:
    """A msgpack map whose keys are arrays (or maps), beside the fields a message has."""
    base = dict(draw(st.sampled_from([t for t in TEMPLATES.values() if isinstance(t, dict)])))
    key = tuple(draw(st.lists(ints, min_size=0, max_size=3)))
    base[key] = draw(json_values)
    return bytes(msgpack.packb(base))


@st.composite
def huge(draw: st.DrawFn) -> bytes:
    """Text far over every cap, raw or as a msgpack string (the 10 MiB that stalled the hand)."""
    size = draw(st.sampled_from([64 * 1024 + 1, 1 << 20, 10 << 20]))
    text = draw(st.sampled_from(["x", "\u00e9", "\x00", "7"])) * size
    return bytes(msgpack.packb(text)) if draw(st.booleans()) else text.encode()


@st.composite
def wrong_type(draw: st.DrawFn, key: str) -> bytes:
    """The key's valid payload with one field (or the whole) replaced by any value."""
    template = TEMPLATES.get(key, {})
    value: Any
    if isinstance(template, dict) and template and draw(st.booleans()):
        value = dict(template)
        value[draw(st.sampled_from(sorted(value)))] = draw(json_values)
    else:
        value = draw(json_values)
    if draw(st.booleans()):
        return json.dumps(value, allow_nan=True).encode()
    return bytes(msgpack.packb(value))


#: one of each class, sent to every key whatever hypothesis draws
CLASSES = (
    b"x" * (10 << 20),  # the 10 MiB text that stalled the hand
    b"[" * 30_000 + b"]" * 30_000,  # JSON deeper than the decoder's recursion, under 64 KiB
    b"\x91" * 30_000 + b"\xc0",  # msgpack as deep
    bytes(msgpack.packb({(1, 2): 3, "v": 1})),  # a map with an array key
    bytes(msgpack.packb({"v": "1", "stamp": [], "seq": {}})),  # wrong types
    b"\xff\xfe\x00garbage",
)


def payloads(key: str) -> st.SearchStrategy[bytes]:
    return st.one_of(
        st.binary(max_size=2048),
        deep(),
        list_keys(),
        huge(),
        wrong_type(key),
        st.text(max_size=200).map(str.encode),
    )


encodings = st.sampled_from([ENCODING, "application/json", "text/plain", None])
parameters = st.text(alphabet=string.ascii_letters + string.digits + "=;.-_", max_size=30)


# the rig ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LoopbackRig]:
    running = LoopbackRig(RIG, str(tmp_path_factory.mktemp("state")))
    world = Proc("-m", "services.world", "--connect", running.endpoint, "--rig", RIG, env=running.env,
                 prefix=raised("world"))  # fmt: skip
    running.procs["world"] = world
    try:
        with client(running.endpoint) as s:
            for name in running.procs:
                wait_for(functools.partial(answers, s, RIG, name), timeout=90, step=0.5)
        yield running
    finally:
        running.close()


@pytest.fixture(scope="module")
def session(rig: LoopbackRig) -> Iterator[zenoh.Session]:
    with client(rig.endpoint) as s:
        yield s


#: drops a busy simulated rig makes by itself (lost force samples, the tracker's repeated poses,
#: CAN sets cut short): not evidence that a fuzzed input was counted
BACKGROUND = {"missing_forces", "duplicate_pose", "incomplete_set", "behind", "counter_gap"}


def dropped(session: zenoh.Session, service: str) -> dict[str, int]:
    status = query_map(session, f"graspq/{RIG}/{service}/status", timeout=REPLY_TIMEOUT)[0]
    return dict(status["counters"]["dropped"])


def grown(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    """Drop reasons that grew, less the background ones."""
    return {r: n - before.get(r, 0) for r, n in after.items() if n > before.get(r, 0) and r not in BACKGROUND}


def log_sizes(rig: LoopbackRig) -> dict[str, int]:
    return {name: len(proc.output()) for name, proc in rig.procs.items()}


def check_alive(rig: LoopbackRig, session: zenoh.Session, since: dict[str, int]) -> None:
    """Every service runs and answers status; none printed a traceback since ``since`` (an
    exception that escaped a Zenoh callback: Zenoh prints it, nothing counts it)."""
    for name, proc in rig.procs.items():
        assert proc.popen.poll() is None, f"{name} exited: {proc.output()[-3000:]}"
        answered = query_map(session, f"graspq/{RIG}/{name}/status", timeout=REPLY_TIMEOUT)
        assert answered, f"{name} did not answer status in {REPLY_TIMEOUT} s; its log:\n{proc.output()[-3000:]}"
        new = proc.output()[since.get(name, 0) :]
        assert "Traceback" not in new, f"an exception escaped a callback of {name}:\n{new[-3000:]}"


def rig_report(rig: LoopbackRig, session: zenoh.Session) -> str:
    """Each service's state and detail (or that it did not answer) and the tail of its log: what a
    failure needs to say why (a service starved on a busy host, or one that stopped)."""
    parts = []
    for name, proc in rig.procs.items():
        try:
            replies = query_map(session, f"graspq/{RIG}/{name}/status", timeout=2.0)
            said = f"{replies[0]['state']}: {replies[0]['detail']}" if replies else "no status reply"
        except RuntimeError as exc:
            said = f"status refused: {exc}"
        parts.append(f"--- {name}: {said}\n{proc.output()[-1500:]}")
    return "\n".join(parts)


def classes(**fixed: Any) -> Any:
    """Decorate a ``@given`` test so it also runs each of CLASSES with ``fixed`` arguments."""

    def wrap(test: Any) -> Any:
        for payload in CLASSES:
            test = example(payload=payload, **fixed)(test)
        return test

    return wrap


FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
)


# the tests -------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", sorted(SUBSCRIBERS))
def test_subscribers_survive_and_count_anything(rig: LoopbackRig, session: zenoh.Session, key: str) -> None:
    full = f"graspq/{RIG}/{key}"
    before = {name: dropped(session, name) for name in SUBSCRIBERS[key]}
    logs = log_sizes(rig)
    sent = 0

    @FUZZ
    @given(payload=payloads(key), encoding=encodings)
    @classes(encoding=ENCODING)
    @classes(encoding="application/json")
    def put(payload: bytes, encoding: str | None) -> None:
        nonlocal sent
        if encoding is None:
            session.put(full, payload)
        else:
            session.put(full, payload, encoding=zenoh.Encoding(encoding))
        sent += 1
        time.sleep(0.002)  # a burst, not a flood (the flood is the hand's own test)

    put()
    time.sleep(1.0)  # let the last ones arrive
    check_alive(rig, session, logs)
    for name, counts in before.items():
        assert grown(counts, dropped(session, name)), f"{name} counted none of the {sent} malformed puts on {key}"
    if key == "quality/params":  # the rig goes on with sane params
        session.put(full, msgpack.packb(TEMPLATES["quality/params"]), encoding=zenoh.Encoding(ENCODING))


@pytest.mark.parametrize("key", sorted(QUERYABLES))
def test_queryables_always_answer(rig: LoopbackRig, session: zenoh.Session, key: str) -> None:
    full = f"graspq/{RIG}/{key}"
    unanswered: list[str] = []
    logs = log_sizes(rig)

    @settings(FUZZ, max_examples=max(10, EXAMPLES // 4) if key in ACTS_ON_DEVICE else EXAMPLES)
    @given(payload=st.none() | payloads(key), encoding=encodings, params=parameters)
    @classes(encoding=ENCODING, params="")
    @classes(encoding="application/json", params="")
    def ask(payload: bytes | None, encoding: str | None, params: str) -> None:
        selector = f"{full}?{params}" if params else full
        kwargs: dict[str, Any] = {"timeout": REPLY_TIMEOUT}
        if payload is not None:
            kwargs["payload"] = payload
            if encoding is not None:
                kwargs["encoding"] = zenoh.Encoding(encoding)
        replies = list(session.get(selector, **kwargs))
        if not replies:
            unanswered.append(f"{selector} with {len(payload or b'')} bytes")
        elif key.endswith("/status"):
            assert replies[0].ok is not None, f"status query refused: {replies[0].err}; {rig_report(rig, session)}"

    ask()
    assert not unanswered, f"{len(unanswered)} queries got no reply, e.g. {unanswered[:3]}"
    check_alive(rig, session, logs)
    if key == "quality/params":
        list(session.get(full, payload=msgpack.packb(TEMPLATES["quality/params"]),
                         encoding=zenoh.Encoding(ENCODING), timeout=REPLY_TIMEOUT))  # fmt: skip


def test_metrics_flow_after_the_fuzz(rig: LoopbackRig, session: zenoh.Session) -> None:
    list(session.get(f"graspq/{RIG}/quality/params", payload=msgpack.packb(TEMPLATES["quality/params"]),
                     encoding=zenoh.Encoding(ENCODING), timeout=REPLY_TIMEOUT))  # fmt: skip
    with MetricsLog(session, RIG) as metrics:  # the session is the module's: end the subscriber here
        try:
            wait_for(lambda: metrics.count() > 10, timeout=30)
        except TimeoutError:
            pytest.fail(f"{metrics.count()} metrics in 30 s after the fuzz; {rig_report(rig, session)}")
        # still flowing, not stopped: a starved simulated rig runs slower than the 100 Hz it is
        # set to (beside two CPU hogs its world ran at a quarter of real time: 10 metrics a second)
        rate = metrics.rate(3.0)
        assert rate > 2, f"{rate:.1f} metrics a second after the fuzz; {rig_report(rig, session)}"
    check_alive(rig, session, log_sizes(rig))
    for name in rig.procs:
        assert service_status(rig.endpoint, RIG, name)["state"] != "error", name
