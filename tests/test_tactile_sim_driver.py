"""OptoForce driver against the byte-exact simulator: over a pty and a socket, in-process and as
a separate process; config ack, newtons, zero, status bits, faults, backlog, unplug and replug."""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Iterator

import pytest
import serial

from common.pty import Pty
from services.tactile import protocol as p
from services.tactile.driver import AckTimeout, OptoForceDriver, PortSpec, Sample
from services.tactile.simulator import OptoForceSimulator
from tests.helpers import Proc, wait_for

pytestmark = pytest.mark.timeout(60)
COUNT = 1 / 400.9  # one count, in newtons, at the default scale


@pytest.fixture(params=["pty", "socket"])
def sim(request: pytest.FixtureRequest) -> Iterator[OptoForceSimulator]:
    with OptoForceSimulator(4, speed=100, transport=request.param) as s:
        yield s


def driver_for(*ports: PortSpec | str, **kw: object) -> OptoForceDriver:
    options: dict[str, object] = {"speed": 1000, "zero_on_open": False, "backoff": (0.05, 0.2)}
    options.update(kw)
    return OptoForceDriver(list(ports), **options)  # type: ignore[arg-type]


def sample_where(driver: OptoForceDriver, predicate: Callable[[Sample], bool], timeout: float = 3.0) -> Sample:
    """The first sample satisfying ``predicate`` within ``timeout`` s (TimeoutError otherwise)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sample = driver.read(timeout=0.1)
        if sample is not None and predicate(sample):
            return sample
    raise TimeoutError("no matching sample")


def fresh(driver: OptoForceDriver) -> Sample:
    """A sample read after everything queued so far (i.e. after the last command)."""
    time.sleep(0.03)
    driver.read_all(timeout=0)
    return sample_where(driver, lambda s: True)


# ---------------------------------------------------------------- the simulator on its own


def test_simulator_acks_config_byte_exact_and_streams_at_that_speed() -> None:
    with OptoForceSimulator(1, speed=100, serial="ISE174") as sim:
        port = serial.serial_for_url(sim.url, baudrate=1_000_000, timeout=0.05)
        try:
            port.reset_input_buffer()
            port.write(p.encode_config(p.Config(1000, 50, False)) + p.SERIAL_QUERY)
            parser = p.FrameParser()
            records: list[p.Record] = []
            deadline = time.monotonic() + 2
            while len([r for r in records if isinstance(r, p.DataFrame)]) < 50:
                assert time.monotonic() < deadline
                records += parser.feed(port.read(port.in_waiting or 1))
        finally:
            port.close()
    assert p.Ack(0) in records and p.SerialNumber("ISE174") in records
    assert sim.configs == [p.Config(1000, 50, False)]
    after_ack = records[records.index(p.Ack(0)) + 1 :]
    counters = [r.counter for r in after_ack if isinstance(r, p.DataFrame)]
    assert all(b - a == 1 for a, b in itertools.pairwise(counters))  # 1 ms step


def test_simulator_close_removes_its_port() -> None:
    sim = OptoForceSimulator(4).start()
    path = sim.url
    assert os.path.islink(path)
    sim.close()
    sim.close()
    assert not os.path.exists(path)


# ---------------------------------------------------------------- contract: pty and socket


def test_driver_sends_config_and_converts_counts_per_axis(sim: OptoForceSimulator) -> None:
    sim.scale = [100.0, 200.0, 400.0]
    sim.set_forces({"index": [-1.0, 2.0, -3.0], "thumb": [0.0, 0.0, -10.0]})  # on the sensor
    with driver_for(sim.url, scales={"index": [100, 200, 400]}, filter=50) as driver:
        assert sim.configs[-1] == p.Config(1000, 50, False)
        sample = sample_where(driver, lambda s: s.forces["index"][2] != 0)
        assert sample.forces["index"] == pytest.approx((1.0, -2.0, 3.0))
        assert sample.forces["thumb"][2] == pytest.approx(4000 / 400.9)
        assert sample.forces["middle"] == (0.0, 0.0, 0.0)
        assert set(sample.forces) == {"index", "middle", "ring", "thumb"}
        assert driver.status()[0]["serial"] == "ISE0A129"


def test_zero_tares_and_keeps_speed_and_filter(sim: OptoForceSimulator) -> None:
    sim.offset = [25] * 12
    sim.set_forces({"ring": [-0.5, 0.0, -5.0]})
    with driver_for(sim.url, speed=333, filter=5) as driver:
        loaded = fresh(driver)
        assert loaded.forces["ring"][2] == pytest.approx(5.0 - 25 * COUNT, abs=COUNT)
        driver.zero()
        assert sim.config == p.Config(333, 5, True)
        assert fresh(driver).forces["ring"] == pytest.approx((0, 0, 0), abs=COUNT)
        driver.unzero()
        assert sim.config == p.Config(333, 5, False)
        assert fresh(driver).forces["ring"][2] == pytest.approx(5.0 - 25 * COUNT, abs=COUNT)


def test_disconnect_reports_loss_and_resumes(sim: OptoForceSimulator) -> None:
    states: list[tuple[int, str]] = []
    with driver_for(sim.url, on_state=lambda i, s, d: states.append((i, s))) as driver:
        sample_where(driver, lambda s: True)
        sim.disconnect(0.3)
        wait_for(lambda: (0, "lost") in states, timeout=3)
        assert not driver.connected(0)
        assert driver.wait_connected(5)
        sim.set_forces({"middle": [0, 0, -2]})
        resumed = sample_where(driver, lambda s: s.forces["middle"][2] > 1)
        assert resumed.forces["middle"][2] == pytest.approx(2.0, abs=COUNT)
        status = driver.status()[0]
        assert status["connects"] == 2 and status["losses"] == 1
        assert sim.configs[-1] == p.Config(1000, 15, False)  # reconfigured after the replug


# ---------------------------------------------------------------- in-process details


def test_overload_and_sensor_error_are_per_finger() -> None:
    with OptoForceSimulator(4, speed=1000) as sim, driver_for(sim.url) as driver:
        sim.set_forces({"thumb": [0, 0, 45.0]})
        sample = sample_where(driver, lambda s: s.overload["thumb"])
        assert not any(sample.overload[f] for f in ("index", "middle", "ring"))
        assert p.status_flags(sample.status)["overload"] == ["fz"]
        sim.set_forces({"thumb": [0, 0, 0]})
        sim.set_sensor_error("ring", 2)
        sample = sample_where(driver, lambda s: bool(s.errors["ring"]))
        assert sample.errors == {"index": "", "middle": "", "ring": "sensor_failure", "thumb": ""}
        assert not sample.overload["thumb"]


def test_faults_are_counted_by_reason_and_the_stream_goes_on() -> None:
    drops: list[str] = []
    with (
        OptoForceSimulator(4, speed=1000) as sim,
        driver_for(sim.url, on_drop=lambda reason, detail: drops.append(reason)) as driver,
    ):
        sample_where(driver, lambda s: True)
        faults: list[tuple[Callable[[], None], str | None]] = [
            (lambda: sim.inject_garbage(b"\x55" * 200), "resync"),
            (lambda: sim.inject_bad_checksums(3), "checksum"),
            (sim.inject_unknown, "unknown_frame"),
            (sim.inject_serial_reply, None),
            (lambda: sim.inject_frame_loss(2), "counter_gap"),
        ]
        for inject, reason in faults:
            seen = len(drops)
            inject()
            if reason is not None:
                wait_for(lambda: reason in drops[seen:], timeout=3)  # noqa: B023
            before = sim.counter
            sample_where(driver, lambda s: 0 < (s.counter - before) % 65536 < 1000)  # noqa: B023
    # Bursts count once per burst; counter gaps count frames (3 bad-checksum + 2 lost frames).
    assert drops.count("resync") == drops.count("checksum") == drops.count("unknown_frame") == 1
    assert drops.count("counter_gap") == 5
    assert driver.counters.snapshot() == {"resync": 1, "checksum": 1, "unknown_frame": 1, "counter_gap": 5}


def test_backlog_is_reported_and_skipped_to_the_newest_frame() -> None:
    with OptoForceSimulator(4, speed=100) as sim, driver_for(sim.url, speed=10) as driver:
        sample_where(driver, lambda s: True)
        sim.inject_backlog(200)
        wait_for(lambda: driver.counters["behind"] >= 100, timeout=3)
        # the pty passes the 200 frames in several chunks: read until the last one is through
        burst: list[Sample] = []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and max((s.counter for s in burst), default=0) < 200 * 100:
            burst += driver.read_all(timeout=0.1)
        assert max(s.counter for s in burst) >= 200 * 100  # the burst's newest frame was delivered
        assert len(burst) < 100  # ... but not the burst frame by frame


def test_consumer_that_lags_gets_the_newest_samples() -> None:
    with (
        OptoForceSimulator(4, speed=1000) as sim,
        driver_for(sim.url, queue_size=10) as driver,
    ):
        wait_for(lambda: driver.counters["behind"] > 50, timeout=3)
        samples = driver.read_all(timeout=0)
        assert len(samples) <= 10
        assert (sim.counter - samples[-1].counter) % 65536 < 100


def test_single_channel_daqs_map_to_fingers() -> None:
    with (
        OptoForceSimulator(1, fingers=["thumb"], speed=1000, serial="A1") as thumb,
        OptoForceSimulator(1, fingers=["middle"], speed=1000, serial="B2") as middle,
    ):
        thumb.set_forces({"thumb": [0, 0, -1.0]})
        middle.set_forces({"middle": [0, 0, -2.0]})
        ports = [PortSpec(thumb.url, {1: "thumb"}), PortSpec(middle.url, {1: "middle"})]
        with driver_for(*ports, scales={"B2": [200, 200, 200]}) as driver:
            a = sample_where(driver, lambda s: s.port == 0 and "thumb" in s.forces)
            b = sample_where(driver, lambda s: s.port == 1 and "middle" in s.forces)
        assert set(a.forces) == {"thumb"} and set(b.forces) == {"middle"}
        assert a.forces["thumb"][2] == pytest.approx(1.0, abs=COUNT)
        assert b.forces["middle"][2] == pytest.approx(802 / 200)  # scale by serial


def test_no_ack_is_a_timeout_error() -> None:
    with Pty() as silent, pytest.raises(TimeoutError):
        driver = driver_for(silent.path, open_timeout=0.5, ack_timeout=0.05)
        with driver:
            pass
    assert issubclass(AckTimeout, TimeoutError)


def test_port_appearing_late_is_picked_up() -> None:
    sim = OptoForceSimulator(4, speed=1000)
    url = sim.url
    sim.disconnect()  # unplugged before the driver starts
    try:
        with driver_for(url, open_timeout=None) as driver:
            wait_for(lambda: driver.status()[0]["state"] == "waiting", timeout=3)
            sim.start()
            sim.reconnect()
            assert driver.wait_connected(5)
            sample_where(driver, lambda s: True)
    finally:
        sim.close()


# ---------------------------------------------------------------- separate processes


def test_driver_against_simulator_process() -> None:
    with Proc(
        "-m", "services.tactile.simulator", "--channels", "4", "--speed", "1000",
        "--force", "index=0,0,-1.5",
    ) as proc:  # fmt: skip
        url = proc.readline(timeout=15)
        assert os.path.exists(url)
        with driver_for(url) as driver:
            sample = sample_where(driver, lambda s: s.forces["index"][2] > 1)
            assert sample.forces["index"][2] == pytest.approx(1.5, abs=COUNT)
            driver.zero()
            assert fresh(driver).forces["index"] == pytest.approx((0, 0, 0), abs=COUNT)
        assert proc.stop() == 0
    assert not os.path.exists(url)


def test_simulator_on_a_given_pty_master_fd() -> None:
    from services.tactile.simulator import SimulatorError

    with Pty() as pty, OptoForceSimulator(4, speed=1000, fd=pty.master) as sim:
        sim.set_forces({3: [0, 0, -1.0]})  # by channel number
        with driver_for(pty.path) as driver:
            sample = sample_where(driver, lambda s: s.forces["thumb"][2] > 0.5)
            assert sample.forces["thumb"][2] == pytest.approx(1.0, abs=COUNT)
        with pytest.raises(SimulatorError):
            sim.disconnect()
        with pytest.raises(ValueError, match="pinky"):
            sim.set_forces({"pinky": [0, 0, 1]})


# ---------------------------------------------------------------- the force convention


def test_a_press_reads_negative_counts_and_publishes_positive_z() -> None:
    """The simulator speaks the real DAQ's convention (a press is Fz < 0 in counts); the driver's
    default sign turns it into the force the fingertip applies (+z), and sign +1 would not."""
    with OptoForceSimulator(4, speed=1000) as sim:
        sim.set_forces({"index": [0.0, 0.0, -2.0]})
        with driver_for(sim.url) as driver:
            sample = sample_where(driver, lambda s: s.forces["index"][2] != 0)
            assert sample.raw["index"][2] == round(-2.0 * 400.9) and sample.counts[2] < 0
            assert sample.forces["index"] == pytest.approx((0.0, 0.0, 2.0), abs=COUNT)
        with driver_for(sim.url, signs={"index": 1}) as flipped:
            sample = sample_where(flipped, lambda s: s.forces["index"][2] != 0)
            assert sample.forces["index"] == pytest.approx((0.0, 0.0, -2.0), abs=COUNT)


def test_axis_map_offsets_and_bad_settings() -> None:
    turn = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # sensor turned 90 deg about z
    with OptoForceSimulator(4, speed=1000) as sim:
        sim.set_forces({"thumb": [-1.0, 0.0, -3.0]})
        with driver_for(sim.url, axes={"thumb": turn}, offsets={"thumb": [0, 0, -401]}) as driver:
            sample = sample_where(driver, lambda s: s.forces["thumb"][2] != 0)
            # counts (-401, 0, -1203) - offsets (0, 0, -401) = (-401, 0, -802) -> -turn @ (-1, 0, -2)
            assert sample.forces["thumb"] == pytest.approx((0.0, 1.0, 2.0), abs=2 * COUNT)
            driver.set_offsets({})
            assert fresh(driver).forces["thumb"] == pytest.approx((0.0, 1.0, 3.0), abs=2 * COUNT)
    for bad in ({"signs": {"index": 0.5}}, {"axes": {"index": [[1, 1, 0], [0, 1, 0], [0, 0, 1]]}}):
        with pytest.raises(ValueError, match="index"):
            driver_for("loop://", **bad)
    with pytest.raises(ValueError, match=r"offsets\.ring"):
        driver_for("loop://", offsets={"ring": [0, float("nan"), 0]})


def test_a_hook_that_raises_does_not_end_the_reader() -> None:
    def boom(*_: object) -> None:
        raise RuntimeError("consumer bug")

    with OptoForceSimulator(4, speed=1000) as sim, driver_for(sim.url, on_state=boom, on_drop=boom) as driver:
        sample_where(driver, lambda s: True)  # streaming: garbage now is a resync, not part of the first sync
        sim.inject_garbage(b"\x00\x01\x02")  # a drop, through the raising hook
        wait_for(lambda: driver.counters["resync"] >= 1, timeout=5)
        sim.disconnect(0.2)  # a state change, through the raising hook
        time.sleep(0.3)
        assert driver.wait_connected(5)
        sim.set_forces({"ring": [0, 0, -1.0]})
        assert sample_where(driver, lambda s: s.forces["ring"][2] > 0.5).port == 0
        assert driver.counters["resync"] >= 1
