"""The host's slcan bus (services/hand/bus.py) reads what python-can's reads, from one read a
chunk; and the driver hands out the newest of the position sets a busy host let queue up."""

from __future__ import annotations

import os
import random
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
from can.interfaces.slcan import slcanBus

from common.pty import Pty
from services.hand import protocol as p
from services.hand.bus import SlcanBus, open_bus
from services.hand.slcan import encode_frame
from tests.test_hand_sim_driver import Rig, moving_joints, read_sets

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def port() -> Iterator[Pty]:
    with Pty() as pty:
        yield pty


def random_frames(rng: random.Random, n: int) -> list[can.Message]:
    frames = []
    for _ in range(n):
        ext, remote, dlc = rng.random() < 0.3, rng.random() < 0.1, rng.randint(0, 8)
        arb = rng.randrange(1 << 29) if ext else rng.randrange(1 << 11)
        data = b"" if remote else bytes(rng.randrange(256) for _ in range(dlc))
        frames.append(can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=remote, dlc=dlc, data=data))
    return frames


def received(bus: can.BusABC, n: int, limit: float = 5.0) -> list[can.Message]:
    out: list[can.Message] = []
    end = time.monotonic() + limit
    while len(out) < n and time.monotonic() < end:
        msg = bus.recv(0.1)
        if msg is not None:
            out.append(msg)
    return out


def fields(msg: can.Message) -> tuple[object, ...]:
    return msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, bytes(msg.data)


@pytest.mark.parametrize("kind", [slcanBus, SlcanBus])
def test_frames_and_replies_in_one_write_come_out_as_python_cans_do(port: Pty, kind: type[slcanBus]) -> None:
    rng = random.Random(7)
    frames = random_frames(rng, 300)
    stream = b"\r\x07".join(encode_frame(m) or b"" for m in frames[:150])  # with an OK and an error reply
    stream += b"".join(encode_frame(m) or b"" for m in frames[150:])
    with kind(channel=port.path, bitrate=1_000_000, sleep_after_open=0) as bus:
        for start in range(0, len(stream), 997):  # chunks that cut lines anywhere
            os.write(port.master, stream[start : start + 997])
        got = received(bus, len(frames))
    assert [fields(m) for m in got] == [fields(m) for m in frames]


def test_a_line_cut_across_writes_waits_for_its_end(port: Pty) -> None:
    line = encode_frame(p.position_frame(2, (10, -20, 30, -40))) or b""
    with SlcanBus(channel=port.path, bitrate=1_000_000, sleep_after_open=0) as bus:
        os.write(port.master, line[:9])
        assert bus.recv(0.05) is None
        os.write(port.master, line[9:])
        msg = bus.recv(1.0)
    assert msg is not None and fields(msg) == fields(p.position_frame(2, (10, -20, 30, -40)))


def test_a_zero_timeout_does_not_wait_for_a_byte(port: Pty) -> None:
    with SlcanBus(channel=port.path, bitrate=1_000_000, sleep_after_open=0) as bus:
        reads = [0]
        read = bus.serialPortOrig.read

        def counted(size: int = 1) -> bytes:
            reads[0] += 1
            return read(size)

        bus.serialPortOrig.read = counted  # type: ignore[method-assign]
        assert all(bus.recv(0.0) is None for _ in range(20))
        assert reads[0] == 0  # python-can's slcan reads (and waits up to 1 ms) each time
        os.write(port.master, encode_frame(p.servo(True)) or b"")
        assert received(bus, 1) and reads[0] >= 1


def test_open_bus_uses_python_cans_interfaces_and_this_slcan() -> None:
    with open_bus("virtual", "graspq-open-bus", 1_000_000) as bus:
        assert isinstance(bus, can.BusABC) and not isinstance(bus, slcanBus)
    with Pty() as pty, open_bus("slcan", pty.path, 1_000_000, sleep_after_open=0) as bus:
        assert isinstance(bus, SlcanBus)


@pytest.mark.parametrize("backend", ["virtual", "slcan"])
def test_sets_queued_while_the_host_was_busy_give_the_newest(backend: str) -> None:
    rig = Rig(backend)
    try:
        moving_joints(rig.sim)
        with rig.driver(watchdog_periods=200) as drv:
            read_sets(drv, 3)
            time.sleep(0.12)  # about 40 sets queue up (3 ms period)
            js = drv.read(1.0)
            assert js is not None
            sent = [tuple(s) for s in rig.sim.sent_sets]
            newer = len(sent) - 1 - max(i for i, s in enumerate(sent) if s == tuple(int(v) for v in js.raw))
            assert newer <= 3, f"{newer} sets newer than the one returned"
            assert drv.counters["behind"] >= 20
            after = read_sets(drv, 5)  # and the stream goes on, one fresh set at a time
            assert np.all(np.diff([s.seq for s in after]) >= 1)
    finally:
        rig.close()
