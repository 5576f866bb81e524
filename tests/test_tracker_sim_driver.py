"""The Fastrak driver against the byte-exact simulator over real ptys, in ASCII and binary."""

from __future__ import annotations

import os
import termios
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import serial
from scipy.spatial.transform import Rotation

from services.tracker import protocol as proto
from services.tracker.driver import CYCLE, Alignment, FastrakDriver, NoResponse, PortError, TrackerPose
from services.tracker.simulator import FastrakSimulator
from tests.helpers import Proc

pytestmark = pytest.mark.timeout(30)

# Worst-case error of each format, in metres and radians of rotation.
PRECISION = {
    "binary": (1e-6, 1e-5),  # float32 cm and unit values / degrees
    "ascii": (0.0051e-2, 2.7e-4),  # 0.01 cm; 4-decimal quaternion or 3 x 0.005 degree Euler angles
}
COMBOS = [(f, o) for f in ("ascii", "binary") for o in ("quaternion", "euler")]


def poses_until(driver: FastrakDriver, cond: Callable[[TrackerPose], bool], timeout: float = 3.0) -> list[TrackerPose]:
    """Read until a pose satisfies ``cond`` (bounded in time); return everything read."""
    deadline = time.monotonic() + timeout
    got: list[TrackerPose] = []
    while time.monotonic() < deadline:
        got += driver.read(0.05)
        if got and cond(got[-1]):
            return got
    raise AssertionError(f"no matching pose in {timeout} s; last {got[-1:]}, counters {dict(driver.counters)}")


def fresh(driver: FastrakDriver, n: int = 4) -> TrackerPose:
    """A pose read after ``n`` records, so none predates the caller's last set_pose."""
    got: list[TrackerPose] = []
    deadline = time.monotonic() + 3.0
    while len(got) < n and time.monotonic() < deadline:
        got += driver.read(0.05)
    assert len(got) >= n, dict(driver.counters)
    return got[-1]


def angle(q1: tuple[float, ...] | np.ndarray, q2: tuple[float, ...] | np.ndarray) -> float:
    r1, r2 = (Rotation.from_quat(np.asarray(q), scalar_first=True) for q in (q1, q2))
    return float((r1.inv() * r2).magnitude())


@pytest.fixture
def sim() -> Iterator[FastrakSimulator]:
    with FastrakSimulator() as s:
        yield s


@pytest.mark.parametrize(("fmt", "orientation"), COMBOS)
def test_random_poses_round_trip(sim: FastrakSimulator, fmt: str, orientation: str) -> None:
    rng = np.random.default_rng(6)
    with FastrakDriver(sim.path, fmt=fmt, orientation=orientation) as drv:
        assert drv.counters["device_errors"] == 0  # every command sent is one the simulator knows
        assert sim.state()["metric"] and sim.state()["binary"] == (fmt == "binary")
        pos_tol, rot_tol = PRECISION[fmt]
        for _ in range(5):
            pos = rng.uniform([0.05, -0.8, -0.8], [1.5, 0.8, 0.8])
            quat = Rotation.random(random_state=rng).as_quat(scalar_first=True)
            sim.set_pose(1, pos, quat)
            pose = fresh(drv)
            assert np.abs(np.subtract(pose.position, pos)).max() <= pos_tol
            assert angle(pose.orientation, quat) <= rot_tol
            assert np.linalg.norm(pose.orientation) == pytest.approx(1.0) and pose.orientation[0] >= 0
        assert drv.counters["dropped_bad_record"] == 0


def test_power_on_record_is_inches_ascii_47_bytes(sim: FastrakSimulator) -> None:
    sim.set_pose(1, (0.254, -0.127, 0.0), (1, 0, 0, 0))
    with serial.serial_for_url(sim.path, baudrate=115200, timeout=1.0) as port:
        port.write(b"P")
        assert port.read(47) == b"01   10.00  -5.00   0.00   0.00   0.00   0.00\r\n"


@pytest.mark.parametrize("cycle", ["all", "shared"])
def test_two_stations_and_cycle_sharing(cycle: str) -> None:
    with FastrakSimulator(receivers=(1, 2), cycle=cycle) as sim:
        sim.set_pose(1, (0.2, 0.0, 0.0), (1, 0, 0, 0))
        sim.set_pose(2, (0.5, 0.1, 0.0), proto.euler_to_quat(30, 0, 0))
        with FastrakDriver(sim.path, stations=(1, 2)) as drv:
            got: list[TrackerPose] = []
            for _ in range(40):
                got += drv.read(0.05)
                if len(got) >= 20:
                    break
            by = {p.station: p for p in got}
            assert set(by) == {1, 2}
            assert by[2].position == pytest.approx((0.5, 0.1, 0.0), abs=1e-6)
            assert angle(by[2].orientation, proto.euler_to_quat(30, 0, 0)) < 1e-5
        per_cycle = sim.counters["streamed"] / sim.counters["cycles"]
        assert per_cycle == pytest.approx(2.0 if cycle == "all" else 1.0, abs=1e-9)


def test_only_configured_stations_stream(sim: FastrakSimulator) -> None:
    with FastrakDriver(sim.path, stations=(1,)):
        assert sim.state()["enabled"] == [1]


def test_partial_error_garbage_and_bit_error_records(sim: FastrakSimulator) -> None:
    errors: list[proto.ErrorRecord] = []
    drops: list[str] = []
    with FastrakDriver(sim.path, on_error=errors.append, on_drop=lambda r, d: drops.append(r)) as drv:
        fresh(drv)
        sim.inject_partial()
        sim.inject_error(-3, b"O1,3")
        sim.inject_bytes(b"\r\n0\x00\r\n2 junk\r\n")
        poses_until(drv, lambda p: drv.counters["device_errors"] >= 1 and drv.counters["dropped_garbage"] >= 1)
        assert errors and errors[0].code == -3 and errors[0].echo == "O1,3"
        assert drv.last_error is errors[0]
        assert drv.counters["dropped_bad_record"] >= 1 and "bad_record" in drops
        sim.set_bit_error("7")
        assert poses_until(drv, lambda p: p.bit_error == "7")[-1].position == pytest.approx((0.3, 0, 0))
        sim.set_bit_error(None)
        poses_until(drv, lambda p: p.bit_error is None)
        assert drv.connected and drv.counters["outages"] == 0


def test_hemisphere_sign_flip_and_hemisphere_tracking(sim: FastrakSimulator) -> None:
    sim.set_pose(1, (-0.3, 0.1, 0.2), (1, 0, 0, 0))
    with FastrakDriver(sim.path) as drv:  # +X hemisphere: the device flips X, Y, Z
        assert fresh(drv).position == pytest.approx((0.3, -0.1, -0.2), abs=1e-6)
    with FastrakDriver(sim.path, hemisphere=(0, 0, 0)) as drv:
        assert fresh(drv).position == pytest.approx((-0.3, 0.1, 0.2), abs=1e-6)


def test_alignment_maps_tracker_to_lab(sim: FastrakSimulator) -> None:
    q_a = proto.euler_to_quat(90, 0, 0)
    align = Alignment((1.0, 2.0, 3.0), (q_a[0], q_a[1], q_a[2], q_a[3]))
    q = proto.euler_to_quat(10, 20, 30)
    sim.set_pose(1, (0.3, 0.0, 0.1), q)
    with FastrakDriver(sim.path, alignment=align) as drv:
        pose = fresh(drv)
    assert pose.position == pytest.approx((1.0, 2.3, 3.1), abs=1e-6)
    expected = Rotation.from_quat(q_a, scalar_first=True) * Rotation.from_quat(q, scalar_first=True)
    assert angle(pose.orientation, expected.as_quat(scalar_first=True)) < 1e-5
    back_p, back_q = align.invert(np.array(pose.position), np.array(pose.orientation))
    assert back_p == pytest.approx((0.3, 0.0, 0.1), abs=1e-6) and angle(back_q, q) < 1e-5


def test_alignment_from_mapping_names_bad_fields() -> None:
    a = Alignment.from_mapping({"translation_m": [0, 0, 1], "rotation_wxyz": [0, 1, 0, 0]})
    assert a.rotation_wxyz == (0.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"alignment\.rotation_wxyz"):
        Alignment.from_mapping({"rotation_wxyz": [2, 0, 0, 0]})
    with pytest.raises(ValueError, match=r"alignment\.translation_m"):
        Alignment.from_mapping({"translation_m": [0, 0]})
    with pytest.raises(ValueError, match="'scale'"):
        Alignment.from_mapping({"scale": 2})


def test_boresight_and_unboresight(sim: FastrakSimulator) -> None:
    q0 = proto.euler_to_quat(40, -20, 10)
    sim.set_pose(1, (0.3, 0, 0), q0)
    with FastrakDriver(sim.path) as drv:
        drv.boresight()
        poses_until(drv, lambda p: angle(p.orientation, (1, 0, 0, 0)) < 1e-5)
        turn = Rotation.from_euler("ZYX", [30, 0, 0], degrees=True)
        moved = (turn * Rotation.from_quat(q0, scalar_first=True)).as_quat(scalar_first=True)
        sim.set_pose(1, (0.3, 0, 0), moved)
        poses_until(drv, lambda p: angle(p.orientation, turn.as_quat(scalar_first=True)) < 1e-5)
        drv.unboresight(1)
        poses_until(drv, lambda p: angle(p.orientation, moved) < 1e-5)
        with pytest.raises(ValueError, match="station"):
            drv.boresight(3)


def test_silence_then_resume(sim: FastrakSimulator) -> None:
    states: list[str] = []
    with FastrakDriver(sim.path, silence_timeout=0.2, on_state=lambda s, d: states.append(s)) as drv:
        fresh(drv)
        sim.silence(0.6)
        poses_until(drv, lambda p: drv.counters["resumed"] >= 1, timeout=5.0)
        assert drv.counters["silences"] >= 1
        assert states[0] == "running" and "degraded" in states and states[-1] == "running"


def test_records_read_together_are_back_dated_not_given_one_stamp(sim: FastrakSimulator) -> None:
    """A busy host reads the port late and gets several records at once: each keeps a stamp of its
    own (a consumer drops a repeated stamp as a duplicate), a cycle apart, the newest at read time."""
    with FastrakDriver(sim.path) as drv:
        fresh(drv)
        time.sleep(0.2)  # about 24 records wait in the pty
        before = time.time()
        got = drv.read(0.05)
        assert len(got) >= 5, len(got)
        stamps = [p.stamp for p in got]
        gaps = np.diff(stamps)
        assert (gaps > 0).all(), stamps
        assert gaps[1:] == pytest.approx(CYCLE, abs=1e-6)  # the first may be clamped to the last stamp
        assert stamps[-1] >= before


def test_power_cycle_is_reconfigured(sim: FastrakSimulator) -> None:
    with FastrakDriver(sim.path, fmt="binary", silence_timeout=0.2) as drv:
        fresh(drv)
        sim.power_cycle()  # back to ASCII, inches, continuous off: the stream stops
        poses_until(drv, lambda p: drv.counters["resumed"] >= 1, timeout=5.0)
        assert sim.state()["binary"] and sim.state()["metric"]
        assert fresh(drv).position == pytest.approx((0.3, 0, 0), abs=1e-6)


def test_port_loss_retry_and_resume(tmp_path: Path) -> None:
    link = tmp_path / "fastrak"
    states: list[str] = []
    first = FastrakSimulator().start()
    try:
        os.symlink(first.path, link)
        with FastrakDriver(str(link), retry_initial=0.05, on_state=lambda s, d: states.append(s)) as drv:
            fresh(drv)
            first.close()  # unplugged: the pty is gone
            deadline = time.monotonic() + 3.0
            while drv.connected and time.monotonic() < deadline:
                drv.read(0.05)
            assert not drv.connected and states[-1] == "degraded"
            for _ in range(3):  # the port is still gone: retries fail, reads stay bounded
                assert drv.read(0.05) == []
            with FastrakSimulator() as second:  # replugged as a new pty behind the same name
                second.set_pose(1, (0.7, 0.0, 0.0), (1, 0, 0, 0))
                os.unlink(link)
                os.symlink(second.path, link)
                got = poses_until(drv, lambda p: p.position[0] == pytest.approx(0.7), timeout=8.0)
                assert got and drv.connected and states[-1] == "running"
                assert drv.counters["reconnect_attempts"] >= 2 and drv.counters["resumed"] == 1
    finally:
        first.close()


def test_any_port_exception_is_an_outage_not_the_end(sim: FastrakSimulator, monkeypatch: pytest.MonkeyPatch) -> None:
    """pyserial raises more than SerialException: tcflush on a hung-up pty raises termios.error
    (not an OSError). Raised while reading or while configuring, it is an outage with a reopen."""
    hung_up = termios.error(5, "Input/output error")
    with FastrakDriver(sim.path, silence_timeout=0.5, retry_initial=0.02) as drv:
        fresh(drv)
        ser = drv._ser
        assert ser is not None

        def failing_read(size: int = 1) -> bytes:
            raise hung_up

        monkeypatch.setattr(ser, "read", failing_read)
        assert drv.read(0.05) == [] and not drv.connected
        assert drv.counters["outages"] == 1
        calls = [0]
        real_reset = serial.Serial.reset_input_buffer

        def reset_once(self: serial.Serial) -> None:
            calls[0] += 1
            if calls[0] == 1:
                raise hung_up
            real_reset(self)

        monkeypatch.setattr(serial.Serial, "reset_input_buffer", reset_once)
        poses_until(drv, lambda p: drv.counters["resumed"] >= 1, timeout=8.0)
        assert calls[0] >= 2 and drv.counters["reconnect_attempts"] >= 2 and drv.connected


def test_open_on_a_silent_port_raises_or_retries() -> None:
    sim = FastrakSimulator()  # never started: nothing answers
    try:
        with pytest.raises(NoResponse):
            FastrakDriver(sim.path).open()
        drv = FastrakDriver(sim.path, retry_initial=0.05)
        drv.open(required=False)
        assert not drv.connected
        sim.start()
        poses_until(drv, lambda p: True)
        drv.close()
        drv.close()
    finally:
        sim.close()
        sim.close()


def test_simulator_answers_status_and_unknown_commands(sim: FastrakSimulator) -> None:
    with serial.serial_for_url(sim.path, baudrate=115200, timeout=1.0) as port:
        port.write(b"f\nu\r\nS")
        (status,) = proto.RecordParser((2, 4, 1), binary=True).feed(port.read(55))
        assert isinstance(status, proto.StatusRecord)
        assert status.binary and status.metric and not status.continuous and status.flags == 0x3F3
        port.write(b"Zz\r")
        port.write(b"O1,3\r")
        port.write(b"G1\r")
        data = b""
        deadline = time.monotonic() + 2.0
        while data.count(b"\r\n") < 3 and time.monotonic() < deadline:
            data += port.read(max(1, port.in_waiting))
        got = proto.RecordParser((2, 4, 1), binary=True).feed(data)
        codes = [r.code for r in got if isinstance(r, proto.ErrorRecord)]
        assert codes == [-99, -3]
        assert any(isinstance(r, proto.Reply) and r.kind == "G" for r in got)


def test_simulator_process_prints_its_pty_and_stops_on_sigterm() -> None:
    with Proc("-m", "services.tracker.simulator", "--binary", "--still") as proc:
        path = proc.readline(timeout=15)
        assert path.startswith("/dev/")
        with FastrakDriver(path, fmt="ascii") as drv:
            assert fresh(drv).position == pytest.approx((0.3, 0, 0), abs=1e-4)
        assert proc.stop() == 0


def test_missing_port_raises_or_runs_degraded(tmp_path: Path) -> None:
    states: list[str] = []
    with pytest.raises(PortError, match="cannot open"):
        FastrakDriver(str(tmp_path / "nothing")).open()
    drv = FastrakDriver(str(tmp_path / "nothing"), retry_initial=0.02, on_state=lambda s, d: states.append(s))
    drv.open(required=False)
    for _ in range(5):
        assert drv.read(0.02) == []
    assert states == ["degraded"] and drv.counters["reconnect_attempts"] >= 1
    drv.close()
    with pytest.raises(PortError, match="closed"):
        drv.read(0.01)
