"""The operator: the paper's procedure over Zenoh, grasp by grasp (object, mu, target, settle, hold)."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from common import band
from common.client import get
from common.keys import Keys
from common.messages import Event, MessageError, Metrics, unpack_map
from services.world.health import Monitor, Problem, judge
from services.world.scenario import Grasp, Scenario, SceneObject

log = logging.getLogger("graspq.operator")
#: a wait of t s of the world's clock gives up when that clock has not advanced t s after
#: STALL_FACTOR * t + STALL_SLACK s of wall time (the simulator stalled or the host is swamped)
STALL_FACTOR = 10.0
STALL_SLACK = 5.0
#: s after a hold window closed in which a set stamped inside it still joins it (a busy host
#: delivers the window's last sets late; the recording has them, so the report counts them)
LATE_SETS_S = 1.0
CASES = ("unit", "measured")
VALUES = ("q_lrw", "q_lrw_sum")


@dataclass
class GraspRecord:
    """What was measured over one grasp's hold window."""

    grasp: Grasp
    mu: float
    metrics: list[dict[str, Any]] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)
    complete: bool = False
    run: bool = True  # False: the experiment stopped before this grasp
    opened: float | None = None  # monotonic s: the hold window's start and end
    closed: float | None = None
    # wall-clock s of the same ends: the hold marks' stamps; the metrics kept are those whose
    # stamp (their force sample's capture) lies between them, as graspq report counts them
    opened_at: float | None = None
    closed_at: float | None = None
    truth_times: list[float] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)  # seen by the Monitor
    stale_details: list[str] = field(default_factory=list)  # the quality service's, in the window


class Collector:
    """Subscribes to metrics and ground truth; keeps them while a window is open."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._lock = threading.Lock()
        self._record: GraspRecord | None = None
        self._closed: GraspRecord | None = None  # the last window closed, for its late sets
        self.latest: dict[str, Any] | None = None
        self.clock: float | None = None  # the world's clock, s, from the newest truth sample
        self.subs = [
            session.declare_subscriber(keys.metrics, self._on_metrics),
            session.declare_subscriber(keys.of("sim", "truth"), self._on_truth),
        ]

    def _on_metrics(self, sample: zenoh.Sample) -> None:
        try:
            metrics = Metrics.decode(sample.payload.to_bytes()).to_map()
        except MessageError:
            return
        stamp = float(metrics["stamp"])
        with self._lock:
            self.latest = metrics
            for record in (self._record, self._late()):
                if record is not None and _inside(stamp, record.opened_at, record.closed_at):
                    record.metrics.append(metrics)

    def _late(self) -> GraspRecord | None:
        """The window closed less than ``LATE_SETS_S`` ago, if any."""
        last = self._closed
        if last is None or last.closed is None or time.monotonic() - last.closed > LATE_SETS_S:
            return None
        return last

    def _on_truth(self, sample: zenoh.Sample) -> None:
        try:
            truth = unpack_map(sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            clock = truth.get("clock")
            if isinstance(clock, (int, float)) and not isinstance(clock, bool):
                self.clock = float(clock)
            if self._record is not None:
                self._record.truth.append(truth)
                self._record.truth_times.append(time.monotonic())

    def open(self, record: GraspRecord | None) -> None:
        """Collect into ``record`` from now on (None: stop); the window's ends are its times."""
        with self._lock:
            if self._record is not None and self._record.closed is None:
                self._record.closed, self._record.closed_at = time.monotonic(), time.time()
                self._closed = self._record
            self._record = record
            if record is not None:
                record.opened, record.opened_at = time.monotonic(), time.time()

    def close(self) -> None:
        self.open(None)
        for sub in self.subs:
            sub.undeclare()


def _inside(stamp: float, opened: float | None, closed: float | None) -> bool:
    """Inside a window that opened at ``opened`` (None: not yet) and closed at ``closed`` (None: open)."""
    return opened is not None and opened <= stamp and (closed is None or stamp <= closed)


class Operator:
    """Runs the grasps of a scenario against a running rig."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        scenario: Scenario,
        hold: float | None = None,
        monitor: Monitor | None = None,
        shapes: bool = False,
    ):
        """``shapes``: give the quality service each grasp's object shape (``graspq up --shapes``)."""
        self.session = session
        self.shapes = shapes
        self.keys = keys
        self.scenario = scenario
        self.hold = scenario.hold if hold is None else hold
        self.collector = Collector(session, keys)
        self.monitor = monitor
        self.records: list[GraspRecord] = []
        self._events = 0  # seq of experiment/events
        self._trials: dict[str, int] = {}

    def mark(
        self, event: str, grasp: Grasp | None = None, trial: int | None = None, stamp: float | None = None
    ) -> None:
        """An ``experiment/events`` marker (a recorder segments the run by them), stamped ``stamp``
        (default now); sent once, so it waits for room like a command."""
        at = time.time() if stamp is None else stamp
        msg = Event(at, self._events, event, grasp.name if grasp else None, trial)
        self._events += 1
        self.session.put(self.keys.of("experiment", "events"), msg.encode(),
                         congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip

    def _window(self, record: GraspRecord | None) -> None:
        log.debug("hold window %s", "opens" if record is not None else "closes")
        self.collector.open(record)
        if self.monitor is not None:
            self.monitor.open(record)

    def put_json(self, key: str, value: Any) -> None:
        """A command (scene, target, servo): sent once, so it waits for room rather than being
        dropped when a link is congested (Zenoh's default for puts)."""
        block = zenoh.CongestionControl.BLOCK
        self.session.put(key, json.dumps(value), encoding=zenoh.Encoding("application/json"), congestion_control=block)

    def _scene(self, grasp: Grasp | None) -> None:
        key = self.keys.of("sim", "scene")
        if grasp is None:
            self.put_json(key, {"object": None})
            return
        pose = self.scenario.object_in_palm(grasp)
        quat = Rotation.from_matrix(pose[:3, :3]).as_quat(scalar_first=True)
        self.put_json(key, {"object": grasp.object, "position": list(pose[:3, 3]), "orientation": list(quat)})

    def set_params(self, mu: float, shape: dict[str, Any] | None = None) -> dict[str, Any]:
        """The grasp's params and the object's shape (None: the dome estimate, also over a shape a
        state file kept from an earlier run) to the quality service."""
        changes: dict[str, Any] = {"mu": mu, "edges": self.scenario.edges, "rho": self.scenario.rho, "shape": shape}
        replies = get(self.session, self.keys.of("quality", "params"), changes, timeout=5.0)
        if not replies:
            raise RuntimeError("quality/params: no reply (is the quality service up?)")
        return dict(replies[0])

    def wait_world(self, wait: Callable[[float], bool], seconds: float) -> bool:
        """Wait ``seconds`` on the wall clock and on the world's (the hand simulator's, from the
        truth stream); True to abort. A busy host slows the simulated hand down (each position
        set is one stream period of its time), so a wall-clock wait alone would hold a grasp that
        is still closing. Without a truth stream only the wall clock counts. Raises RuntimeError
        when the world's clock stalls (``STALL_FACTOR``)."""
        start = self.collector.clock
        if wait(seconds):
            return True
        if start is None:
            return False
        began = time.monotonic() - seconds
        limit = began + STALL_FACTOR * seconds + STALL_SLACK
        while (advanced := (self.collector.clock or start) - start) < seconds:
            if time.monotonic() > limit:
                raise RuntimeError(
                    f"the simulated hand's clock advanced {advanced:.2f} s in {time.monotonic() - began:.1f} s "
                    f"(waiting for {seconds} s of it): the simulator stalled or the host is too busy"
                )
            if wait(0.05):
                return True
        if time.monotonic() - began > 1.5 * seconds:
            log.info("waited %.2f s for %.2f s of the simulated hand's time", time.monotonic() - began, seconds)
        return False

    def open_hand(self, wait: Callable[[float], bool]) -> bool:
        self.put_json(self.keys.of("hand", "target"), {"pose": self.scenario.open_pose})
        return self.wait_world(wait, self.scenario.open_time)

    def run(
        self,
        wait: Callable[[float], bool],
        on_grasp: Callable[[int, Grasp, str], None] | None = None,
        grasps: list[Grasp] | None = None,
    ) -> list[GraspRecord]:
        """Run the grasps; ``wait(seconds)`` returns True to abort (Ctrl-C, stop)."""
        todo = grasps if grasps is not None else self.scenario.grasps
        self.mark("run_start")
        self.put_json(self.keys.of("hand", "servo"), "on")
        try:
            if self.open_hand(wait):
                return self.records
            for i, grasp in enumerate(todo):
                obj = self.scenario.objects[grasp.object]
                record = GraspRecord(grasp, obj.mu)
                self.records.append(record)
                notify = on_grasp or (lambda *_: None)
                notify(i, grasp, "placing")
                # servo on for every grasp: after a hand fault the hand keeps it off until asked
                self.put_json(self.keys.of("hand", "servo"), "on")
                self._scene(grasp)
                self.set_params(obj.mu, shape_map(obj) if self.shapes else None)
                notify(i, grasp, "closing")
                target = [float(x) for x in grasp.target]
                self.put_json(self.keys.of("hand", "target"), target)
                if self.wait_world(wait, self.scenario.settle):
                    return self.records
                notify(i, grasp, "holding")
                trial = self._trials.get(grasp.name, 0)
                self._trials[grasp.name] = trial + 1
                # the marks carry the window's own ends: on a busy host a put can take a while, and
                # the marked hold must be the window the run judged (graspq report reads it)
                self._window(record)
                self.mark("hold_start", grasp, trial, record.opened_at)
                try:
                    aborted = self.wait_world(wait, self.hold)
                finally:
                    self._window(None)
                    self.mark("hold_end", grasp, trial, record.closed_at)
                if aborted:
                    return self.records
                record.complete = True
                notify(i, grasp, "opening")
                if self.open_hand(wait):
                    return self.records
                self._scene(None)
            return self.records
        finally:
            self._window(None)
            self.put_json(self.keys.of("hand", "target"), {"pose": self.scenario.open_pose})
            self.put_json(self.keys.of("hand", "servo"), "off")
            self.mark("run_end")


def shape_map(obj: SceneObject) -> dict[str, Any]:
    """The object's shape as quality/params takes it: in the object's receiver frame, where the
    shape's own frame has its origin at -receiver (axes shared; services/world/physics.py)."""
    out = obj.shape.to_map()
    out["origin"] = [float(x) for x in np.asarray(obj.shape.origin) - obj.receiver]
    return out


def not_run(grasp: Grasp, mu: float, why: str) -> GraspRecord:
    """The record of a grasp the experiment never reached (shown invalid, with ``why``)."""
    record = GraspRecord(grasp, mu, run=False)
    record.problems.append(Problem("cut", None, f"not run: {why}"))
    return record


def summarise(
    record: GraspRecord,
    evaluate: Callable[[dict[str, Any]], dict[str, Any]],
    edges: int,
    rho: float,
    expected_rate: float = 0.0,
    shapes: bool = False,
) -> dict[str, Any]:
    """Mean and spread of both measures for both cases, for the pipeline and for the truth; and
    whether the grasp is valid (``valid``, ``reason``, ``log``: the service whose log tells more).
    An invalid grasp's measured values are None: they were not measured, whatever they read.
    ``shapes``: the pipeline knew the objects' shapes, so its cones are about the surface normals;
    the truth is then scored the same way (``axis: normal``, on the true contacts and normals)."""
    problems = judge(record, expected_rate) if record.run else list(record.problems)
    out: dict[str, Any] = {
        "grasp": record.grasp.name,
        "object": record.grasp.object,
        "mu": record.mu,
        "samples": len(record.metrics),
        "complete": record.complete,
        "valid": not problems,
        "reason": "; ".join(p.text for p in problems),
        "log": next((p.service for p in problems if p.service), None),
        "logs": list(dict.fromkeys(p.service for p in problems if p.service)),
        "hold_s": record.closed - record.opened if record.opened is not None and record.closed is not None else None,
        "shapes": shapes,
    }
    truth_results: list[dict[str, Any] | None] = []
    for truth in record.truth:
        contacts = truth.get("contacts") or []
        if not contacts:
            truth_results.append(None)
            continue
        grasp: dict[str, Any] = {
            "mu": truth.get("mu") or record.mu,
            "edges": edges,
            "rho": rho,
            "reference": [0.0, 0.0, 0.0],
            "contacts": [{"position": c["position"], "force": c["force"]} for c in contacts],
        }
        if shapes:
            grasp["axis"] = "normal"
            for out_contact, c in zip(grasp["contacts"], contacts, strict=True):
                out_contact["normal"] = c["normal"]
        truth_results.append(evaluate(grasp))
    metrics = record.metrics if not problems else []
    for case in CASES:
        for value in VALUES:
            measured = [m[case][value] for m in metrics if m.get(case)]
            true = [t[case][value] for t in truth_results if t and t.get(case)]
            out[f"{case}.{value}"] = _stats(measured)
            out[f"truth.{case}.{value}"] = _stats(true)
    closure = [bool(m["unit"]["force_closure"]) for m in metrics]
    truth_closure = [bool(t["unit"]["force_closure"]) for t in truth_results if t]
    out["force_closure"] = float(np.mean(closure)) if closure else None
    out["truth.force_closure"] = float(np.mean(truth_closure)) if truth_closure else None
    out["fingers_in_contact"] = sorted({c["finger"] for m in metrics for c in m.get("contacts", [])})
    # with shapes: the share of the hold's contacts whose force lay outside the cone about the normal
    slips = [bool(c["slipping"]) for m in metrics for c in m.get("contacts", []) if c.get("slipping") is not None]
    out["slipping"] = float(np.mean(slips)) if slips else None
    out.update(band_summary(metrics))
    return out


def band_summary(metrics: list[dict[str, Any]]) -> dict[str, Any]:
    """The hold's uncertainty band, per case: the mean guaranteed lower bound of Q_LRW over its
    sets (``<case>.q_lrw_lo``), and over its distinct Monte Carlo blocks the mean q05 and
    mean + 2 std (``band.<case>.q_lrw``) and the mean probability of force closure
    (``p_fc.<case>``). None where the band is off or no block came."""
    blocks = {int(m["mc"]["seq"]): m for m in metrics if isinstance(m.get("mc"), dict) and "seq" in m["mc"]}
    out: dict[str, Any] = {}
    for case in CASES:
        lows = [lo for m in metrics if (lo := band.lower_bound(m, case)) is not None]
        out[f"{case}.q_lrw_lo"] = _stats(lows)
        intervals = [i for m in blocks.values() if (i := band.interval(m, case)) is not None]
        closures = [p[0] for m in blocks.values() if (p := band.closure(m, case)) is not None]
        out[f"band.{case}.q_lrw"] = (
            {"q05": float(np.mean([i[0] for i in intervals])), "upper": float(np.mean([i[1] for i in intervals])),
             "blocks": len(intervals)} if intervals else None
        )  # fmt: skip
        out[f"p_fc.{case}"] = float(np.mean(closures)) if closures else None
    return out


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None}
    arr = np.asarray(values, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std())}
