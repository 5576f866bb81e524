"""Driver against the simulated hand: in-process (virtual bus, slcan on a pty) and as a separate process."""

from __future__ import annotations

import json
import os
import random
import signal
import time
from collections.abc import Iterator
from typing import Any

import can
import msgpack
import numpy as np
import pytest

from common.kinematics import LOWER, UPPER
from common.pty import Pty
from services.hand import protocol as p
from services.hand.control import HandControl, TargetError, load_settings, parse_servo, parse_target
from services.hand.driver import AllegroDriver, HandNotFound, JointSet, UnsupportedHand
from services.hand.simulator import AllegroSimulator, SlcanSimulator
from services.hand.slcan import SlcanDevice, encode_frame, parse_frame
from tests.helpers import Proc, wait_for

pytestmark = pytest.mark.timeout(60)

# a generous watchdog: a loaded test machine must not fake a dead hand (silence tests still trip it)
FAST: dict[str, Any] = {"backoff": (0.05, 0.2), "reply_timeout": 1.0, "watchdog_periods": 20}


class Rig:
    """A simulator and the way to reach it (interface, channel) for one backend."""

    def __init__(self, backend: str, **sim_kwargs: Any) -> None:
        sim_kwargs.setdefault("record_sets", 100_000)
        self.slcan: SlcanSimulator | None = None
        if backend == "virtual":
            self.sim = AllegroSimulator(**sim_kwargs).start()
            self.interface, self.channel = "virtual", self.sim.channel
        else:
            self.slcan = SlcanSimulator(**sim_kwargs).start()
            self.sim = self.slcan.sim
            self.interface, self.channel = "slcan", self.slcan.path

    def driver(self, **kwargs: Any) -> AllegroDriver:
        bus_kwargs = {"sleep_after_open": 0} if self.interface == "slcan" else {}
        return AllegroDriver(self.interface, self.channel, bus_kwargs=bus_kwargs, **{**FAST, **kwargs})

    def close(self) -> None:
        self.sim.close()
        if self.slcan is not None:
            self.slcan.close()


@pytest.fixture(params=["virtual", "slcan"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    r = Rig(request.param)
    yield r
    r.close()


@pytest.fixture
def vrig() -> Iterator[Rig]:
    r = Rig("virtual")
    yield r
    r.close()


def read_sets(drv: AllegroDriver, n: int, limit: float = 5.0) -> list[JointSet]:
    out: list[JointSet] = []
    end = time.monotonic() + limit
    while len(out) < n and time.monotonic() < end:
        js = drv.read(0.1)
        if js is not None:
            out.append(js)
    assert len(out) == n, f"got {len(out)} of {n} sets; counts {dict(drv.counters)}"
    return out


def run_until_degraded(drv: AllegroDriver, limit: float = 3.0) -> None:
    end = time.monotonic() + limit
    while drv.state != "degraded" and time.monotonic() < end:
        drv.read(0.05)
    assert drv.state == "degraded"


def recover(drv: AllegroDriver, limit: float = 5.0) -> JointSet:
    end = time.monotonic() + limit
    while time.monotonic() < end:
        js = drv.read(0.1)
        if js is not None:
            return js
    raise AssertionError(f"driver did not recover: {drv.state} {drv.detail} {dict(drv.counters)}")


# ------------------------------------------------------------ start-up, decoding, shutdown


def test_startup_reads_info_and_streams_sets(rig: Rig) -> None:
    q = np.linspace(-0.2, 0.9, 16)
    rig.sim.set_positions(q)
    with rig.driver() as drv:
        assert drv.state == "running"
        assert drv.info is not None and drv.info.side == "right" and drv.info.serial == "A0SIM01R"
        assert drv.info.hw_version == 0x0402
        sets = read_sets(drv, 1)
        skipped = drv.counters["behind"]  # (the sets skipped for the first one are not in the span)
        sets += read_sets(drv, 19)
        assert rig.sim.periods == (3, 0, 0, 0) and not rig.sim.servo_on
        # one set after another, but for those a busy host skipped for a newer one
        seqs = [s.seq for s in sets]
        assert np.all(np.diff(seqs) > 0)
        assert seqs[-1] - seqs[0] == 19 + drv.counters["behind"] - skipped
        np.testing.assert_allclose(sets[-1].position, q, atol=p.RAD_PER_COUNT)
        assert sets[-1].temperature is not None and np.all(sets[-1].temperature == 35)
        assert drv.counters["unknown_id"] == drv.counters["garbled"] == 0


def test_shutdown_sends_zero_torque_servo_off_and_zero_period(rig: Rig) -> None:
    drv = rig.driver().open()
    read_sets(drv, 3)
    assert drv.set_servo(True)
    sent = drv.send_torques(np.full(16, 100.0))
    assert sent is not None and list(sent) == [100] * 16
    wait_for(lambda: rig.sim.torques()[0] == 100, timeout=5)
    drv.close()
    drv.close()  # idempotent
    wait_for(lambda: rig.sim.periods == (0, 0, 0, 0), timeout=5)
    assert not rig.sim.servo_on
    assert [c for _, c in list(rig.sim.torque_log)[-4:]] == [(0, 0, 0, 0)] * 4
    assert rig.sim.counts["config"] == 0  # the flash-writing frame is never sent


def test_torques_are_clamped_and_gated_by_servo(vrig: Rig) -> None:
    with vrig.driver() as drv:
        read_sets(drv, 2)
        assert drv.send_torques(np.full(16, 100.0)) is None  # servo off: nothing sent
        assert vrig.sim.counts["torque_frames"] == 0
        drv.set_servo(True)
        zeros = vrig.sim.counts["torque_frames"]  # servo on is preceded by zero torques
        assert zeros in (0, 4)
        drv.send_torques(np.full(16, 5000.0))
        wait_for(lambda: vrig.sim.torques()[1] != 0, timeout=5)
        np.testing.assert_array_equal(vrig.sim.torques(), p.TORQUE_CLAMPS)


def test_temperatures_and_status_bits_are_polled(vrig: Rig) -> None:
    with vrig.driver(poll_interval=0.05) as drv:
        vrig.sim.heat(13, 50.0)  # 85 C: fault and throttling
        end = time.monotonic() + 5
        js = None
        while time.monotonic() < end:
            js = drv.read(0.1)
            if js is not None and js.status is not None and js.status.temperature_fault:
                break
        assert js is not None and js.status is not None and js.temperature is not None
        assert js.status.temperature_fault and js.status.throttling
        assert js.temperature[13] == 85


def test_garbled_unknown_remote_and_v3_frames_are_counted(rig: Rig) -> None:
    with rig.driver() as drv:
        read_sets(drv, 2)
        rig.sim.inject(can.Message(arbitration_id=0x080, data=b"\x01\x02\x03", is_extended_id=False))
        rig.sim.inject(can.Message(arbitration_id=0x7F0, data=b"\x00", is_extended_id=False))
        rig.sim.inject(can.Message(arbitration_id=0x3D3, data=bytes(8), is_extended_id=False))
        rig.sim.inject(p.request(p.POSITION))
        rig.sim.inject(p.position_frame(0, (1, 2, 3, 4), device=1))
        end = time.monotonic() + 5
        while time.monotonic() < end and drv.counters["other_device"] == 0:
            drv.read(0.05)
        read_sets(drv, 5)
        assert drv.counters["garbled"] == 1
        assert drv.counters["unknown_id"] == 1
        assert drv.counters["v3"] == 1
        assert drv.counters["remote"] == 1
        assert drv.counters["other_device"] == 1
        assert drv.state == "running"


def test_dropped_frame_restarts_the_set(vrig: Rig) -> None:
    with vrig.driver() as drv:
        read_sets(drv, 3)
        vrig.sim.drop_next(1)
        read_sets(drv, 5)
        assert drv.counters["incomplete_set"] >= 1
        assert drv.state == "running"


def moving_joints(sim: AllegroSimulator) -> None:
    """Every physics step moves every joint by about 2 counts, so sets of different cycles differ."""
    step = [0]

    def sawtooth(q_old: np.ndarray, q_new: np.ndarray) -> np.ndarray:
        step[0] += 1
        return np.full(16, 0.2 + 2e-4 * (step[0] % 4000))

    sim.set_joint_blocker(sawtooth)


def drop_plan(rng: random.Random, n: int, p_drop: float) -> list[bool]:
    """Random frame drops in runs of at most 3: a silent loss of a multiple of 4 frames starting
    mid-set is the one loss no host can see without a device sequence (docs/hand.md)."""
    plan, run = [], 0
    for _ in range(n):
        drop = run < 3 and rng.random() < p_drop
        run = run + 1 if drop else 0
        plan.append(drop)
    return plan


def test_no_torn_set_under_drops_reorders_and_reader_stalls(rig: Rig) -> None:
    """Every set returned is one the hand sent, whatever was lost, reordered or parsed late."""
    rng = random.Random(15)
    moving_joints(rig.sim)
    with rig.driver(watchdog_periods=200) as drv:
        read_sets(drv, 3)
        got: list[JointSet] = []

        def read_some(n: int, *, reorder: bool = False) -> None:
            end, start = time.monotonic() + 20, len(got)
            sent_at_reorder = -10
            while len(got) - start < n and time.monotonic() < end:
                if reorder and len(rig.sim.sent_sets) - sent_at_reorder >= 3:
                    sent_at_reorder = len(rig.sim.sent_sets)
                    rig.sim.reorder_next(1)  # one set at a time: CAN never reorders, see drop_plan
                if rng.random() < 0.2:
                    time.sleep(rng.uniform(0.001, 0.012))  # the reader is preempted: frames queue up
                js = drv.read(0.1)
                if js is not None:
                    got.append(js)
            assert len(got) - start == n, f"{len(got) - start} of {n} sets; {dict(drv.counters)}"

        rig.sim.drop_frames(drop_plan(rng, 1200, 0.2))
        read_some(150)
        broken = drv.counters["incomplete_set"]
        assert broken > 20  # the drops happened and were seen
        read_some(100, reorder=True)
        assert drv.counters["incomplete_set"] > broken + 10
        sent = set(rig.sim.sent_sets)
        torn = [js.seq for js in got if tuple(int(v) for v in js.raw) not in sent]
        assert not torn, f"sets {torn} match no set the hand sent"
        assert len({tuple(js.raw) for js in got}) > 50  # the joints moved: a torn set would show


def test_set_parsed_far_apart_is_accepted(rig: Rig) -> None:
    """The reader stalls between the frames of one set (host preemption): the set still counts."""
    moving_joints(rig.sim)
    with rig.driver() as drv:
        read_sets(drv, 3)
        bus = drv._bus
        assert bus is not None
        recv = bus.recv
        stalls = [0]

        def stalled_recv(timeout: float | None = None) -> can.Message | None:
            msg = recv(timeout)
            if msg is not None and msg.arbitration_id == p.arbitration_id(p.POSITION + 1) and stalls[0] < 10:
                stalls[0] += 1
                time.sleep(0.02)  # nearly 7 periods between frames 1 and 2 of this set
            return msg

        bus.recv = stalled_recv  # type: ignore[method-assign]
        before, skipped = drv.counters["sets"], drv.counters["behind"]
        sets = read_sets(drv, 12)
        assert stalls[0] == 10
        # every set assembled was returned, or skipped for a newer one queued behind it
        assert drv.counters["incomplete_set"] == 0
        assert drv.counters["sets"] - before == 12 + drv.counters["behind"] - skipped
        sent = set(rig.sim.sent_sets)
        assert all(tuple(int(v) for v in js.raw) in sent for js in sets)


def test_garbled_slcan_line_is_a_bus_fault_and_sets_resume() -> None:
    """python-can's slcan parser raises ValueError on a malformed line: a counted fault, not the end."""
    r = Rig("slcan")
    try:
        assert r.slcan is not None
        with r.driver() as drv:
            read_sets(drv, 3)
            drv.set_servo(True)
            r.slcan.garble()
            run_until_degraded(drv)
            assert drv.counters["bus_error"] == 1 and drv.faults == 1
            assert "ValueError" in drv.detail and not drv.servo_on
            wait_for(lambda: not r.sim.servo_on, timeout=5)
            recover(drv)
            read_sets(drv, 10)
            assert drv.state == "running" and drv.counters["reopen"] >= 1
            r.slcan.garble(b"t0848ZZ\r")  # not hex: bytearray.fromhex raises another ValueError
            run_until_degraded(drv)
            assert drv.counters["bus_error"] == 2
            recover(drv)
            garbled, broken = drv.counters["garbled"], drv.counters["incomplete_set"]
            r.slcan.garble(b"t08480102\r")  # parses, as a finger-1 frame 2 bytes long: dropped, no fault
            end = time.monotonic() + 5
            while drv.counters["garbled"] == garbled and time.monotonic() < end:
                drv.read(0.05)
            assert drv.counters["garbled"] == garbled + 1 and drv.counters["bus_error"] == 2
            assert drv.counters["incomplete_set"] == broken + 1  # it ends the set it fell into
            read_sets(drv, 5)
    finally:
        r.close()


def test_watchdog_zeroes_torque_and_reopens(rig: Rig) -> None:
    with rig.driver() as drv:
        read_sets(drv, 2)
        drv.set_servo(True)
        drv.send_torques(np.full(16, 50.0))
        wait_for(lambda: rig.sim.torques()[0] == 50, timeout=5)
        rig.sim.silent = True
        run_until_degraded(drv)
        assert drv.counters["watchdog"] >= 1 and drv.faults >= 1 and not drv.servo_on
        wait_for(lambda: not rig.sim.servo_on and rig.sim.periods == (0, 0, 0, 0), timeout=5)
        assert np.all(rig.sim.torques() == 0)
        for _ in range(5):  # the silent hand does not answer: reopen fails, read never raises
            assert drv.read(0.05) is None
        rig.sim.silent = False
        recover(drv)
        assert drv.state == "running" and drv.counters["reopen"] >= 1
        assert not rig.sim.servo_on  # a fault leaves the servo off


def test_error_frame_is_a_fault(vrig: Rig) -> None:
    with vrig.driver() as drv:
        read_sets(drv, 2)
        vrig.sim.inject(can.Message(is_error_frame=True, arbitration_id=0x40))
        run_until_degraded(drv)
        assert drv.counters["error_frame"] == 1
        recover(drv)


def test_no_hand_raises_or_degrades() -> None:
    drv = AllegroDriver("virtual", "nobody-here", **FAST)
    with pytest.raises(HandNotFound) as info:
        drv.open()
    assert isinstance(info.value, TimeoutError)
    drv.close()
    drv.open(strict=False)
    assert drv.state == "degraded"
    assert drv.read(0.1) is None
    drv.close()


def test_device_ids_share_a_bus() -> None:
    with AllegroSimulator(device_id=2) as sim:
        with AllegroDriver("virtual", sim.channel, device_id=2, **FAST) as drv:
            read_sets(drv, 3)
        with pytest.raises(HandNotFound):
            AllegroDriver("virtual", sim.channel, device_id=0, **FAST).open()


def test_v3_hand_is_refused() -> None:
    channel = "v3-hand"
    with can.Bus(interface="virtual", channel=channel) as v3:
        import threading

        stop = threading.Event()

        def stream() -> None:  # a v3 hand streaming positions from its finger boards
            while not stop.is_set():
                for src in range(3, 7):
                    v3.send(
                        can.Message(arbitration_id=(0x0F << 6) | (1 << 3) | src, data=bytes(8), is_extended_id=False)
                    )
                stop.wait(0.003)

        t = threading.Thread(target=stream, daemon=True)
        t.start()
        try:
            with pytest.raises(UnsupportedHand):
                AllegroDriver("virtual", channel, **FAST).open()
        finally:
            stop.set()
            t.join(2)


# ------------------------------------------------------------ separate process over slcan on a pty


def test_simulator_process_over_slcan_and_dead_bus() -> None:
    with Proc("-m", "services.hand.simulator", "--slcan") as sim:
        path = sim.readline(timeout=15)
        assert path.startswith("/dev/pts/")
        drv = AllegroDriver("slcan", path, bus_kwargs={"sleep_after_open": 0}, **FAST).open()
        try:
            first = read_sets(drv, 5)[-1]
            drv.set_servo(True)
            end = time.monotonic() + 5
            last = first
            while time.monotonic() < end and last.position[1] - first.position[1] < 0.1:
                js = drv.read(0.1)
                if js is not None:
                    last = js
                    drv.send_torques(np.full(16, 200.0))
            assert last.position[1] - first.position[1] >= 0.1  # the joints follow the torque
            assert sim.stop() == 0  # the hand process goes away: a dead bus
            run_until_degraded(drv)
            for _ in range(5):
                assert drv.read(0.05) is None
            assert drv.counters["bus_error"] + drv.counters["watchdog"] >= 1
        finally:
            drv.close()


def test_simulator_process_garbles_a_line_on_sigusr1() -> None:
    with Proc("-m", "services.hand.simulator", "--slcan") as sim:
        path = sim.readline(timeout=15)
        with AllegroDriver("slcan", path, bus_kwargs={"sleep_after_open": 0}, **FAST) as drv:
            read_sets(drv, 5)
            os.kill(sim.pid, signal.SIGUSR1)
            run_until_degraded(drv)
            assert drv.counters["bus_error"] == 1
            recover(drv)
            read_sets(drv, 5)


# ------------------------------------------------------------ slcan adapter side


def test_slcan_line_codec() -> None:
    msg = p.position_frame(1, (1, -2, 3, -4))
    line = encode_frame(msg)
    assert line == b"t08480100FEFF0300FCFF\r"
    back = parse_frame(line[:-1].decode())
    assert back is not None and back.arbitration_id == 0x084 and bytes(back.data) == bytes(msg.data)
    rtr = parse_frame("r2000")
    assert rtr is not None and rtr.is_remote_frame and rtr.arbitration_id == 0x200
    assert parse_frame("t08480102") is None  # too short
    assert parse_frame("tXYZ0") is None
    assert encode_frame(can.Message(is_error_frame=True)) is None


def test_slcan_device_needs_open_channel_and_1mbit() -> None:
    import os

    with Pty() as pty, SlcanDevice(pty.master) as dev:
        host = os.open(pty.path, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(host, b"t1000\r")
            assert dev.recv(0.2) is None and dev.counts["closed"] == 1
            os.write(host, b"S6\rO\rt1000\r")  # 500 kbit/s: the hand does not hear it
            assert dev.recv(0.2) is None and dev.counts["bitrate_mismatch"] == 1
            os.write(host, b"C\rS8\rO\rt1000\r")
            msg = dev.recv(0.5)
            assert msg is not None and msg.arbitration_id == 0x100 and msg.dlc == 0
            dev.send(p.servo(False))
            time.sleep(0.05)
            assert os.read(host, 256).endswith(b"t1040\r")
        finally:
            os.close(host)


# ------------------------------------------------------------ grasp commands


POSES = load_settings().poses


def test_parse_target_forms() -> None:
    q = [0.1] * 16
    for payload in (msgpack.packb(q), json.dumps(q).encode()):
        np.testing.assert_allclose(parse_target(payload, POSES).position, q)
    deg = parse_target(json.dumps({"position": [10] * 16, "unit": "deg"}), POSES)
    np.testing.assert_allclose(deg.position, np.deg2rad(10))
    for payload in (b"open", msgpack.packb({"pose": "open"}), b'{"pose": "open"}', "open"):
        t = parse_target(payload, POSES)
        assert t.pose == "open"
        np.testing.assert_allclose(t.position, POSES["open"])
    bad = {
        b"clench": "unknown pose",
        msgpack.packb([0.1] * 15): "16 angles",
        b'[1, 2, "x", 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16]': "numbers",
        json.dumps([float("nan")] * 16).replace("NaN", "NaN").encode(): "finite",
        msgpack.packb({"foo": 1}): "'pose' or 'position'",
        b"\xff\xfe\xfd": "neither",
        msgpack.packb(3): "16 angles, a pose name",
    }
    for payload, reason in bad.items():
        with pytest.raises(TargetError, match=reason):
            parse_target(payload, POSES)


def test_parse_servo_forms() -> None:
    for payload, on in (
        (b"on", True),
        (b"off", False),
        (msgpack.packb(True), True),
        (b"0", False),
        (b'{"on": true}', True),
    ):
        assert parse_servo(payload) is on
    with pytest.raises(TargetError):
        parse_servo(b"maybe")


def control_steps(ctl: HandControl, n: int, limit: float = 10.0) -> JointSet:
    last = None
    end = time.monotonic() + limit
    done = 0
    while done < n and time.monotonic() < end:
        js = ctl.run_once(0.1)
        if js is not None:
            last, done = js, done + 1
    assert last is not None and done == n
    return last


def test_no_command_moves_the_hand_while_servo_is_off(vrig: Rig) -> None:
    with vrig.driver() as drv:
        ctl = HandControl(drv, load_settings())
        q0 = vrig.sim.positions()
        res = ctl.request_target("pinch")
        assert res.accepted and "servo is off" in res.reason
        control_steps(ctl, 100)
        assert vrig.sim.counts["torque_frames"] == 0
        np.testing.assert_array_equal(vrig.sim.positions(), q0)


def test_pd_follows_a_named_pose_and_clamps_targets(vrig: Rig) -> None:
    with vrig.driver() as drv:
        ctl = HandControl(drv, load_settings())
        ctl.request_servo(True)
        assert ctl.request_target(b"pinch").accepted
        target = POSES["pinch"]
        end = time.monotonic() + 10
        while time.monotonic() < end:
            js = control_steps(ctl, 10)
            if np.max(np.abs(js.position - target)) < 0.01:
                break
        assert np.max(np.abs(js.position - target)) < 0.01
        assert drv.servo_on and vrig.sim.servo_on
        res = ctl.request_target(msgpack.packb([3.0] * 16))
        assert res.accepted and res.clamped == tuple(range(16)) and "clamped" in res.reason
        np.testing.assert_allclose(res.position, UPPER)
        low = ctl.request_target(msgpack.packb([-3.0] * 16))
        np.testing.assert_allclose(low.position, LOWER)
        bad = ctl.request_target(b"\x00\x01")
        assert not bad.accepted and bad.reason


def test_fault_latches_servo_off(vrig: Rig) -> None:
    with vrig.driver() as drv:
        ctl = HandControl(drv, load_settings())
        ctl.request_servo(True)
        ctl.request_target("home")
        control_steps(ctl, 20)
        assert drv.servo_on
        vrig.sim.silent = True
        end = time.monotonic() + 3
        while drv.faults == 0 and time.monotonic() < end:
            ctl.run_once(0.05)
        vrig.sim.silent = False
        control_steps(ctl, 20)
        assert not drv.servo_on and not ctl.servo_requested and ctl.servo_reason == "fault"
        frames = vrig.sim.counts["torque_frames"]
        control_steps(ctl, 20)
        assert vrig.sim.counts["torque_frames"] == frames  # nothing sent until a new servo on


def test_world_hooks_external_torque_and_blocker() -> None:
    with AllegroSimulator() as sim:
        sim.stop()  # step by hand, not by the simulator's clock
        sim.set_external_torque(np.full(16, 0.02))

        def block(q_old: np.ndarray, q_new: np.ndarray) -> np.ndarray:
            out = q_new.copy()
            out[1] = min(out[1], 0.3)  # an object in the way of the index proximal joint
            return out

        sim.set_joint_blocker(block)
        for _ in range(500):
            sim.step(0.003)
        q = sim.positions()
        assert q[1] == 0.3 and sim.velocities()[1] == 0.0
        assert q[5] > 0.3  # the middle finger is free
        sim.set_external_torque(None)
        sim.set_joint_blocker(None)


def test_a_servo_the_hand_turned_off_is_latched_and_sent_again(vrig: Rig) -> None:
    """The hand reports its servo off while the driver commands torque (a lost servo frame, or the
    hand's own timeout): a fault, latched until a servo put, which sends the servo frame again."""
    with vrig.driver(poll_interval=0.1) as drv:
        ctl = HandControl(drv, load_settings())
        ctl.request_servo(True)
        ctl.request_target("home")
        control_steps(ctl, 50)
        assert drv.servo_on and vrig.sim.servo_on and drv.counters["servo_lost"] == 0
        with vrig.sim._lock:
            vrig.sim.servo_on = False  # behind the driver's back
        end = time.monotonic() + 5
        while drv.servo_on and time.monotonic() < end:
            ctl.run_once(0.05)
        control_steps(ctl, 5)
        assert drv.counters["servo_lost"] == 1 and not drv.servo_on
        assert ctl.fault is not None and "servo off" in ctl.fault and not ctl.servo_requested
        frames = vrig.sim.counts["torque_frames"]
        control_steps(ctl, 20)
        assert vrig.sim.counts["torque_frames"] == frames  # nothing sent until a new servo on
        ctl.request_servo(True)
        control_steps(ctl, 50)
        assert drv.servo_on and vrig.sim.servo_on and ctl.fault is None
        assert vrig.sim.counts["torque_frames"] > frames and drv.counters["servo_lost"] == 1
