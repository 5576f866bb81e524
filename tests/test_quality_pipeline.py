"""The quality pipeline's pieces without a network: synchronisation, contacts, configuration."""

from __future__ import annotations

from collections import deque
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh
from scipy.spatial.transform import Rotation, Slerp

from common.geometry import invert, pose_matrix, slerp
from common.messages import MAX_DEPTH, Forces, MessageError, Metrics, decode_payload, pack
from common.sync import STEP_RUN, LateRun, PoseBuffer, StampBounds, StreamBuffer
from services.quality.__main__ import main as quality_main
from services.quality.config import build_config
from services.quality.core.contacts import ContactModel, contacts
from services.quality.history import MetricsRing, parse_history_parameters
from services.quality.params import QualityParams, Unservable
from services.quality.service import next_sample, next_slot
from services.quality.state import default_state_file, load_params, save_params

pytestmark = pytest.mark.core  # scores grasps: needs the compiled core (conftest)

Q = np.deg2rad([-5, 26, 58, 51, 5, 27, 59, 51, 0, 0, 10, 10, 77, 10, 68, 11])


def test_buffer_interpolates_holds_and_bounds_age() -> None:
    buf = StreamBuffer("joints")
    assert buf.add(1.0, 1, np.array([0.0])) == "ok"
    assert buf.add(1.1, 2, np.array([1.0])) == "ok"
    mid = buf.sample(1.025, max_age=0.1)
    assert mid is not None and mid.interpolated and mid.value[0] == pytest.approx(0.25)
    held = buf.sample(1.13, max_age=0.05)
    assert held is not None and not held.interpolated and held.value[0] == 1.0
    assert held.age == pytest.approx(0.03)
    assert buf.sample(1.2, max_age=0.05) is None  # newest too old
    assert buf.sample(0.9, max_age=1.0) is None  # before any data
    assert buf.sample(1.05, max_age=0.04) is None  # bracketing samples too far apart


def test_buffer_orders_late_samples_and_refuses_duplicates() -> None:
    buf = StreamBuffer("pose", maxlen=3)
    for stamp in (1.0, 1.2, 1.3):
        buf.add(stamp, 0, np.array([stamp]))
    assert buf.add(1.1, 0, np.array([1.1])) == "reordered"
    assert buf.add(1.2, 0, np.array([9.0])) == "duplicate"
    assert buf.add(0.5, 0, np.array([0.5])) == "too_old"
    assert len(buf) == 3 and buf.newest_stamp() == 1.3
    assert buf.sample(1.15, 1.0).value[0] == pytest.approx(1.15)  # type: ignore[union-attr]


def test_pose_buffer_slerps() -> None:
    buf = PoseBuffer("pose")
    q1 = Rotation.from_euler("z", 90, degrees=True).as_quat(scalar_first=True)
    buf.add(0.0, 0, np.array([0, 0, 0, 1, 0, 0, 0.0]))
    buf.add(1.0, 1, np.concatenate([[2.0, 0, 0], q1]))
    value = buf.sample(0.5, 1.0).value  # type: ignore[union-attr]
    assert value[0] == pytest.approx(1.0)
    angle = Rotation.from_quat(value[3:], scalar_first=True).as_euler("zyx", degrees=True)[0]
    assert angle == pytest.approx(45.0)


def test_slerp_and_pose_matrix_equal_scipy() -> None:
    """The written-out slerp and quaternion matrix give scipy's rotations, also for nearly equal
    and for opposite-sign quaternions."""
    rng = np.random.default_rng(6)
    for k in range(200):
        r0 = Rotation.random(random_state=rng)
        step = 10.0 ** -rng.uniform(0, 9) if k % 2 else rng.uniform(0, np.pi)
        r1 = r0 * Rotation.from_rotvec(step * Rotation.random(random_state=rng).as_rotvec() / np.pi)
        q0, q1 = r0.as_quat(scalar_first=True), r1.as_quat(scalar_first=True) * (-1.0 if k % 3 else 1.0)
        s = float(rng.uniform())
        want = Slerp([0.0, 1.0], Rotation.from_quat(np.stack([q0, q1]), scalar_first=True))([s])[0]
        got = Rotation.from_quat(slerp(q0, q1, s), scalar_first=True)
        assert (got.inv() * want).magnitude() < 1e-12
        np.testing.assert_allclose(pose_matrix([0, 0, 0], 3.0 * q1)[:3, :3], r1.as_matrix(), atol=1e-14)
    with pytest.raises(ValueError, match="orientation"):
        pose_matrix([0, 0, 0], [0, 0, 0, 0])


def test_contact_states_threshold_and_valid_region() -> None:
    model = ContactModel(threshold=0.2, max_angle=np.deg2rad(60))
    forces = {"index": [0.0, 0.0, 1.0], "middle": [0.1, 0.0, 0.05], "ring": [2.0, 0.0, 0.2]}
    found, states = contacts(model, Q, forces, np.array([0, 0, 0, 1, 0, 0, 0.0]))
    assert states == {"index": "contact", "middle": "no_contact", "ring": "outside_valid_region", "thumb": "no_data"}
    assert [c.finger for c in found] == ["index"]
    tip = model.hand.sensor_frames(Q)[0]
    np.testing.assert_allclose(found[0].position, tip[:3, 3] + model.dome_radius * tip[:3, 2], atol=1e-12)


def test_hand_receiver_gives_the_same_contacts_as_a_static_palm_pose() -> None:
    palm = pose_matrix(
        [0.3, -0.1, 0.2], Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_quat(scalar_first=True)
    )
    receiver_palm = pose_matrix([0.01, 0.02, -0.03], [1, 0, 0, 0])  # palm in the hand receiver
    hand_receiver = palm @ invert(receiver_palm)  # where the tracker sees that receiver
    pose = np.array([0.36, -0.05, 0.24, 0.9659258, 0.0, 0.258819, 0.0])
    forces = {"index": [0.2, 0.1, 1.0], "thumb": [0.0, -0.3, 2.0]}
    static, _ = contacts(ContactModel(palm_in_tracker=palm), Q, forces, pose)
    tracked, _ = contacts(ContactModel(), Q, forces, pose, palm_in_tracker=hand_receiver @ receiver_palm)
    for a, b in zip(static, tracked, strict=True):
        np.testing.assert_allclose(a.position, b.position, atol=1e-12)
        np.testing.assert_allclose(a.force, b.force, atol=1e-12)


def test_a_reused_model_follows_the_pose_and_the_palm() -> None:
    """The cached object transform and kinematics must give what a fresh model gives."""
    forces = {"index": [0.2, 0.1, 1.0], "thumb": [0.0, -0.3, 2.0]}
    reused = ContactModel()
    poses = [
        np.array([0.36, -0.05, 0.24, 1.0, 0.0, 0.0, 0.0]),
        np.array([0.30, 0.02, 0.2, 0.9659258, 0.0, 0.258819, 0.0]),
    ]
    palm = pose_matrix([0.1, 0.0, 0.0], [1, 0, 0, 0])
    steps = [(poses[0], None, Q), (poses[1], None, Q), (poses[1], palm, Q), (poses[1], palm, Q * 0.9)]
    for pose, placed, q in steps:
        got, _ = contacts(reused, q, forces, pose, placed)
        want, _ = contacts(ContactModel(), q, forces, pose, placed)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a.position, b.position)
            np.testing.assert_array_equal(a.force, b.force)
    first, _ = contacts(reused, Q, forces, poses[0])
    moved, _ = contacts(reused, Q, forces, poses[1])
    assert not np.allclose(first[0].position, moved[0].position)


@pytest.mark.parametrize(
    ("settings", "field"),
    [
        ({"mu": -0.1}, "mu"),
        ({"edges": 2}, "edges"),
        ({"smoothing": "kalman"}, "smoothing"),
        ({"history": 0}, "history"),
        ({"queue": 0}, "queue"),
        ({"queue": 2.5}, "queue"),
        ({"contact": {"hand": "middle"}}, "contact.hand"),
        ({"contact": {"palm_in_tracker": {"orientation": [1, 1, 0, 0]}}}, "contact.palm_in_tracker.orientation"),
        ({"contact": {"mounts": {"pinky": {}}}}, "mounts.pinky"),
        ({"reference": [0, 0]}, "reference"),
        ({"measures": ["volume", "beauty"]}, "measures"),
        ({"measures": ["volume"]}, "measures"),  # seconds a set: not at the default 100 Hz
        ({"measures": ["volume"], "edges": 64, "max_rate": 0.1}, "measures"),  # every set would fail
        ({"max_future": -1}, "max_future"),
        ({"max_past": "long"}, "max_past"),
        ({"max_hold": -0.1}, "max_hold"),
        ({"state_file": 3}, "state_file"),
    ],
)
def test_bad_settings_name_the_field(settings: dict, field: str) -> None:
    with pytest.raises(ValueError) as err:
        build_config(settings, {})
    assert str(err.value).startswith(field)


def test_cli_refuses_bad_flags_with_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        quality_main(["--mu", "-1"])
    assert exc.value.code == 2
    assert "mu: expected a finite number >= 0" in capsys.readouterr().err


def test_params_update_and_history_parameters() -> None:
    params = QualityParams().updated({"mu": 0.3, "measures": "volume,isotropy"})
    assert params.mu == 0.3 and params.measures == ("volume", "isotropy") and params.edges == 6
    with pytest.raises(ValueError, match=r"^params: unknown field 'friction'"):
        params.updated({"friction": 1})
    assert parse_history_parameters("n=5;since=12.5", cap=100) == (5, 12.5)
    assert parse_history_parameters("n=500", cap=100) == (100, None)
    for bad, field in (("n=0", "n"), ("since=x", "since"), ("foo=1", "foo")):
        with pytest.raises(ValueError, match=f"^{field}:"):
            parse_history_parameters(bad, cap=100)
    ring = MetricsRing(3)
    for k in range(5):
        ring.add({"stamp": float(k), "seq": k})
    assert [m["seq"] for m in ring.history(10)] == [2, 3, 4]
    assert [m["seq"] for m in ring.history(10, since=2.5)] == [3, 4]


def test_median_smoothing_rejects_a_spike() -> None:
    from common.service import Service
    from services.quality.service import QualityConfig, QualityPipeline

    config = QualityConfig(smoothing="median", smoothing_window=5)
    pipeline = QualityPipeline(Service("quality", config), config)
    values = [1.0, 1.1, 9.0, 0.9, 1.0]  # one spike
    for k, z in enumerate(values):
        pipeline._recent.append(Forces(float(k), k, {"index": [0.0, 0.0, z]}))
    newest = pipeline._recent[-1]
    assert pipeline.smoothed(newest)["index"][2] == pytest.approx(1.0)
    config.smoothing = "none"
    assert pipeline.smoothed(newest)["index"][2] == 1.0


def test_waiting_samples_are_scored_in_order_at_the_full_rate_and_newest_below_it() -> None:
    def queue() -> deque[Forces]:
        return deque(Forces(1.0 + 0.001 * k, k, {"index": [0.0, 0.0, 1.0]}) for k in range(5))

    full = queue()
    taken = [next_sample(full, 0.001) for _ in range(6)]
    assert [f.seq if f else None for f, _ in taken] == [0, 1, 2, 3, 4, None]
    assert all(n == 0 for _, n in taken)
    slow = queue()
    newest, coalesced = next_sample(slow, 0.01)  # max_rate 100 Hz, forces at 1 kHz
    assert newest is not None and newest.seq == 4 and coalesced == 4 and not slow


def run_worker(
    arrivals: list[float], stamps: list[float], interval: float, queue: int, compute: list[float]
) -> list[float | None]:
    """Simulate the worker on arrival times and stamps with the service's own rules (a queue of
    ``queue``, next_sample, next_slot) and per-sample compute times: each sample's
    wait from arrival to being scored, None when it was not scored."""
    waits: list[float | None] = [None] * len(arrivals)
    pending: deque[Forces] = deque(maxlen=queue)
    next_time, now, k = 0.0, 0.0, 0
    while k < len(arrivals) or pending:
        while k < len(arrivals) and arrivals[k] <= now:
            pending.append(Forces(stamps[k], k, {}))
            k += 1
        if not pending:
            now = arrivals[k]
            continue
        delay = next_time - now
        if delay > 0.0:
            now = min(now + delay, arrivals[k]) if k < len(arrivals) else now + delay
            continue
        sample, _ = next_sample(pending, interval)
        assert sample is not None
        waits[sample.seq] = now - arrivals[sample.seq]
        next_time = next_slot(next_time, now, interval, queue)
        now += compute[sample.seq]
    return waits


def test_the_rate_drains_a_backlog_and_holds_no_sample_back_at_the_full_rate() -> None:
    interval = 0.001
    stamps = [k * interval for k in range(400)]
    arrivals = [s + 0.0003 for s in stamps]
    compute = [0.0004] * 400
    compute[100] = 0.0035  # one slow set: the worker falls 3 samples behind, with no idle time after
    waits = run_worker(arrivals, stamps, interval, queue=4, compute=compute)
    assert all(w is not None for w in waits)  # every sample is scored
    assert max(w for w in waits[120:] if w is not None) < 1e-9  # and the backlog is gone
    assert max(w for w in waits if w is not None) < 0.004


def test_the_rate_keeps_its_maximum_below_the_force_rate() -> None:
    interval = 0.01  # max_rate 100 Hz, forces at 1 kHz
    stamps = [k * 0.001 for k in range(5000)]
    waits = run_worker([s + 0.0003 for s in stamps], stamps, interval, queue=4, compute=[0.0004] * 5000)
    taken = [k for k, w in enumerate(waits) if w is not None]
    assert 495 <= len(taken) <= 505
    # after the first few (credit for the idle start: up to a queue of sets at once), one per interval
    assert min(np.diff([stamps[k] for k in taken[6:]])) >= interval * 0.999


@pytest.mark.parametrize("side", ["right", "left"])
def test_compiled_sensor_frames_equal_the_kinematics_module(side: str) -> None:
    """The contact model's one-vector FK gives HandModel.sensor_frames, also with measured mounts."""
    from common.kinematics import HandModel, SensorMount, default_mounts

    hand = HandModel.for_side(side)
    mounts = {"index": SensorMount((0.001, -0.002, 0.025), (0.1, -0.05, 0.2)), "thumb": SensorMount((0.0, 0.0, 0.04))}
    model = ContactModel(hand=hand, mounts={**default_mounts(), **mounts})
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.uniform(hand.lower - 0.2, hand.upper + 0.2)
        frames = hand.sensor_frames(q, mounts)
        np.testing.assert_allclose(model.sensor_frames(q), frames, rtol=0, atol=1e-14)
        base = pose_matrix(rng.normal(size=3), rng.normal(size=4))
        np.testing.assert_allclose(model.sensor_frames(q, base), base @ frames, rtol=0, atol=1e-14)


def test_stamps_are_bounded_by_the_receivers_clock() -> None:
    bounds = StampBounds(max_future=0.5, max_past=30.0)
    now = 1000.0
    assert bounds.check(now + 0.4, now) is None and bounds.check(now - 29.0, now) is None
    assert bounds.check(now + 3600.0, now) == "future" and bounds.check(now - 3600.0, now) == "past"


def test_a_run_of_late_samples_means_a_clock_step() -> None:
    run = LateRun()
    assert not any(run.late() for _ in range(STEP_RUN - 1))
    run.ok()  # one newer sample: the late ones were reordering, not a step
    assert not any(run.late() for _ in range(STEP_RUN - 1))
    assert run.late()  # the tenth in a row
    buf = StreamBuffer("joints")
    buf.add(10.0, 1, np.array([1.0]))
    buf.clear()
    assert len(buf) == 0 and buf.newest_stamp() is None and buf.sample(10.0, 1.0) is None


def test_queries_and_puts_are_decoded_within_bounds() -> None:
    assert decode_payload(b'{"mu": 0.3}', "application/json", 100) == ({"mu": 0.3}, True)
    assert decode_payload(pack({"mu": 0.3}), "application/msgpack", 100) == ({"mu": 0.3}, False)
    deep = b"[" * (MAX_DEPTH + 2) + b"]" * (MAX_DEPTH + 2)
    cases = [
        (b"[" * 20_000 + b"]" * 20_000, "application/json", "nested"),  # past Python's recursion limit
        (deep, "application/json", "nested"),
        (pack({"a": 1}).replace(b"\xa1a", b"\xc4\x01a"), "application/msgpack", "keys must be text"),  # a bytes key
        (b"\x81\x91\x01\x02", "application/msgpack", "not msgpack"),  # a list as a map key
        (b"x" * 101, "application/json", "limit"),
    ]
    for raw, encoding, reason in cases:
        with pytest.raises(ValueError, match=reason):
            decode_payload(raw, encoding, 50_000 if reason != "limit" else 100)


def test_params_that_cannot_be_served_are_refused_naming_the_field() -> None:
    QualityParams(measures=("volume",)).check_servable(0.2)
    QualityParams(measures=("sigma_min", "isotropy"), edges=64).check_servable(1000.0)
    with pytest.raises(Unservable, match=r"^measures: volume with 64 edges .* every such set would fail"):
        QualityParams(edges=64, measures=("volume",)).check_servable(0.1)
    with pytest.raises(Unservable, match=r"^measures: volume takes seconds a set.*100 Hz"):
        QualityParams(measures=("volume",)).check_servable(100.0)


def test_the_state_file_is_written_whole_and_read_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "deep" / "quality.json"
    assert load_params(path) is None
    save_params(path, {"mu": 0.3})
    save_params(path, {"mu": 0.25, "edges": 8})
    assert load_params(path) == {"mu": 0.25, "edges": 8}
    assert [p.name for p in path.parent.iterdir()] == ["quality.json"]
    for text in ("{", "[1]", '{"v": 2, "params": {}}'):
        path.write_text(text)
        with pytest.raises(ValueError, match=str(path)):
            load_params(path)
    monkeypatch.setenv("GRASPQ_STATE_DIR", str(tmp_path / "state"))
    assert default_state_file("lab") == tmp_path / "state" / "quality-lab.json"
    assert build_config({}, {"rig": "lab"}).state_file == tmp_path / "state" / "quality-lab.json"
    assert build_config({"state_file": ""}, {}).state_file is None
    monkeypatch.delenv("GRASPQ_STATE_DIR")
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    assert default_state_file("lab") == tmp_path / "xdg" / "graspq" / "quality-lab.json"


def metrics_map(**changes: object) -> dict:
    unit = {"q_lrw": 0.01, "q_lrw_sum": 0.004, "force_closure": True, "force_closure_sum": True}
    out = {
        "v": 1,
        "stamp": 12.5,
        "seq": 3,
        "unit": unit,
        "measured": dict(unit, volume=1e-9),
        "contacts": [{"finger": "index", "position": [0.0, 0.0, 0.01], "force": [0.0, 0.0, 1.0], "angle": 0.1}],
        "fingers": {"index": "contact", "middle": "no_contact", "ring": "no_data", "thumb": "outside_valid_region"},
        "overload": {},
        "params": {"mu": 0.5, "edges": 6, "rho": 1.0, "measures": []},
        "age": {"joints": 0.002, "pose": 0.004, "set": 0.001},
        "held": [],
        "compute_time": 0.0005,
        "isotropy": 0.2,
        "added_later": {"anything": [1, 2]},  # fields of a later version pass as they are
    }
    out.update(changes)
    return out


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"unit": "lol"}, "unit"),
        ({"unit": {"q_lrw": 0.1, "q_lrw_sum": 0.1}}, "unit.force_closure"),
        ({"unit": {"q_lrw": "big", "q_lrw_sum": 0.1, "force_closure": True}}, "unit.q_lrw"),
        ({"unit": {"q_lrw": 0.1, "q_lrw_sum": 0.1, "force_closure": "yes"}}, "unit.force_closure"),
        ({"unit": {"q_lrw": 0.1, "q_lrw_sum": 0.1, "force_closure": True, "volume": "x"}}, "unit.volume"),
        ({"measured": [1, 2]}, "measured"),
        ({"measured": {"q_lrw": float("nan"), "q_lrw_sum": 0.1, "force_closure": True}}, "measured.q_lrw"),
        ({"contacts": "none"}, "contacts"),
        ({"contacts": [{"finger": "pinky", "position": [0, 0, 0], "force": [0, 0, 1]}]}, "contacts[0].finger"),
        ({"contacts": [{"finger": "index", "position": [0, 0], "force": [0, 0, 1]}]}, "contacts[0].position"),
        ({"fingers": {"index": "squeezing"}}, "fingers.index"),
        ({"age": {"joints": "old"}}, "age.joints"),
        ({"params": 5}, "params"),
        ({"held": "joints"}, "held"),
        ({"compute_time": True}, "compute_time"),
    ],
)
def test_metrics_decode_names_the_bad_field(changes: dict, field: str) -> None:
    assert Metrics.decode(pack(metrics_map())).to_map() == metrics_map()
    assert Metrics.decode(pack(metrics_map(measured=None))).data["measured"] is None
    with pytest.raises(MessageError) as err:
        Metrics.decode(pack(metrics_map(**changes)))
    assert str(err.value).startswith(field), str(err.value)


class Wire:
    """One link's samples in the order they were sent, each arriving at its time on the wire's
    clock; every poll of a channel costs ``POLL`` of it, and one poll, ``pause_at``, stands for the
    worker thread being descheduled for ``PAUSE`` (a busy host)."""

    POLL, PAUSE = 20e-6, 0.2

    def __init__(self, sent: list[tuple[float, str, bytes]], pause_at: int) -> None:
        self.sent = deque(sent)
        self.clock, self.polls, self.pause_at = 0.0, 0, pause_at
        self.waiting: dict[str, deque[bytes]] = {name: deque(maxlen=1024) for name in ("joints", "pose", "forces")}

    def poll(self, name: str) -> SimpleNamespace | None:
        self.polls += 1
        self.clock += self.POLL + (self.PAUSE if self.polls == self.pause_at else 0.0)
        while self.sent and self.sent[0][0] <= self.clock:
            _, stream, payload = self.sent.popleft()
            self.waiting[stream].append(payload)
        waiting = self.waiting[name]
        return SimpleNamespace(payload=zenoh.ZBytes(waiting.popleft())) if waiting else None

    def channel(self, name: str) -> SimpleNamespace:
        return SimpleNamespace(try_recv=lambda: self.poll(name))


@pytest.mark.parametrize("pause_at", range(20, 32))
def test_a_force_sample_is_taken_with_the_samples_sent_before_it(pause_at: int) -> None:
    """Joints, pose and forces at 1 kHz on one link, the worker descheduled for 0.2 s at any one
    poll of its channels: every force sample it takes finds the joints and pose sent before it
    (none is skipped as stale while they wait in their channels)."""
    from common.messages import Joints, Pose
    from common.service import Service
    from services.quality.service import QualityConfig, QualityPipeline

    config = QualityConfig(params=QualityParams().updated({"mu": 0.4}), max_rate=1000)
    pipeline = QualityPipeline(Service("quality", config), config)
    t0 = pipeline.clock() - 1.0
    sent: list[tuple[float, str, bytes]] = []
    for k in range(400):
        t = 0.001 * k
        sent.append((t, "joints", Joints(t0 + t, k, list(Q)).encode()))
        sent.append((t, "pose", Pose(t0 + t, k, [0.36, -0.05, 0.24], [1.0, 0.0, 0.0, 0.0]).encode()))
        sent.append((t, "forces", Forces(t0 + t + 0.0002, k, {"index": [0.5, 0.1, 2.0]}).encode()))
    wire = Wire(sent, pause_at)
    pipeline.clock = lambda: t0 + wire.clock
    streams = [(wire.channel("joints"), pipeline.on_joints), (wire.channel("pose"), pipeline.on_pose)]
    pipeline.attach(streams, wire.channel("forces"))
    scored = 0
    for _ in range(2000):  # a set costs the worker 0.5 ms: it keeps up with the forces
        pipeline._drain(forces=True)
        forces, _ = next_sample(pipeline._pending, 1.0 / config.max_rate)
        if forces is not None:
            scored += pipeline.process(forces) is not None
            wire.clock += 0.0005
        elif not wire.sent:
            break
        else:
            wire.clock = max(wire.clock, wire.sent[0][0])  # the worker waits for the next sample
    counters = pipeline.svc.counters.snapshot()
    assert not wire.sent and scored > 100, (scored, counters)
    assert "sets_skipped_stale" not in counters, counters
