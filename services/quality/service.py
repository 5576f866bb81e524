"""The quality service: synchronise joints, forces and pose; contacts; both hulls; publish and answer."""

from __future__ import annotations

import gc
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common.messages import ENCODING, FINGERS, Forces, Joints, MessageError, Pose, decode_payload, pack
from common.service import Service, ServiceConfig
from common.sync import LateRun, PoseBuffer, StampBounds, StreamBuffer
from services.quality.band import BandProcess
from services.quality.core.contacts import Contact, ContactModel, contacts, refusals, slipping
from services.quality.core.uncertainty import Decimated, Grasp, with_lower_bounds
from services.quality.history import MetricsRing, parse_history_parameters
from services.quality.pace import Pace
from services.quality.params import QualityParams, Unservable
from services.quality.score import axes_of, score
from services.quality.state import load_params, save_params
from services.quality.warm_up import warm_up

STREAMS = ("joints", "forces", "pose")
CHANNEL = 1024  # samples each input channel holds for the worker (a second of forces at 1 kHz)
#: the longest gap in the forces' seq counted as samples missing; a longer one is a restarted
#: publisher (its seq starts again), not a loss
MAX_SEQ_GAP = 100_000
WATCH_PERIOD = 0.1  # s between checks for silent streams
#: grasps one batch evaluate query may hold: they are scored on a Zenoh thread, sharing the GIL
#: with the metrics worker, so a batch is kept to about a tenth of a second of work
MAX_BATCH = 256
#: sets failing in a row (or for a second) that make the state ``error``: one odd set is a bad
#: sample, a run of them is the params or the rig
FAIL_RUN = 10


@dataclass
class QualityConfig(ServiceConfig):
    """Everything the quality service reads; see config/quality.yaml for the documented defaults."""

    params: QualityParams = field(default_factory=QualityParams)
    contact: ContactModel = field(default_factory=ContactModel)
    max_age: float = 0.05  # s: joints and pose this close to the force stamp are fresh
    max_hold: float = 0.15  # s: a late stream's newest sample is held this long (metrics list it in `held`)
    max_future: float = 0.5  # s a stamp may be ahead of this machine's clock
    max_past: float = 30.0  # s a stamp may be behind it
    state_file: Path | None = None  # run-time params kept across restarts (None: not kept)
    max_rate: float = 100.0  # Hz: metrics published at most this often
    queue: int = 4  # force samples that may wait for the worker (it catches up after a stall)
    history: int = 1000  # metrics kept for history queries
    smoothing: str = "none"  # none | mean | median over the last `smoothing_window` force samples
    smoothing_window: int = 5
    reference: tuple[float, float, float] = (0.0, 0.0, 0.0)  # torque reference, object frame
    hand_pose_key: str | None = None  # tracker key of a receiver on the hand, if one is used
    palm_in_hand_receiver: np.ndarray = field(default_factory=lambda: np.eye(4))
    max_request: int = 65536  # bytes accepted by the evaluate query
    max_sample: int = 8192  # bytes accepted of a joints, forces or pose sample
    max_params: int = 4096  # bytes accepted of a params put or query


def decode_request(query: zenoh.Query, cap: int) -> tuple[Any, bool]:
    """A query's payload as an object, and whether it came as JSON; ValueError gives the reason."""
    if query.payload is None:
        raise ValueError("payload: missing (send a grasp description)")
    encoding = str(query.encoding) if query.encoding is not None else ""
    return decode_payload(query.payload.to_bytes(), encoding, cap)


def next_sample(pending: deque[Forces], interval: float) -> tuple[Forces | None, int]:
    """Pop the force sample to score next from ``pending`` (oldest first); also how many waiting
    samples were coalesced on the way.

    A waiting sample is coalesced when the next one is less than half a rate interval newer (the
    rate would not give both a slot); of the rest the oldest is taken. So below the force rate the
    newest sample is scored, and at the full rate every sample, in order, the worker catching up
    after a stall.
    """
    coalesced = 0
    while len(pending) > 1 and pending[1].stamp - pending[0].stamp < 0.5 * interval:
        pending.popleft()
        coalesced += 1
    return (pending.popleft() if pending else None), coalesced


def next_slot(next_time: float, now: float, interval: float, queue: int) -> float:
    """The slot after one taken at ``now``: one per interval, with credit for up to ``queue`` sets
    to catch up after a stall."""
    return max(next_time, now - queue * interval) + interval


class QualityPipeline:
    """Subscriptions feed buffers; one worker thread forms sets, scores them and publishes."""

    def __init__(self, svc: Service, config: QualityConfig) -> None:
        self.svc = svc
        self.config = config
        self.params = config.params
        self._params_map = (self.params, self.params.to_map())  # the map of the last set's params
        self.joints = StreamBuffer("joints")
        self.pose = PoseBuffer("pose")
        self.hand_pose = PoseBuffer("hand_pose")
        self.ring = MetricsRing(config.history)
        self._pending: deque[Forces] = deque(maxlen=config.queue)  # oldest first
        self._recent: deque[Forces] = deque(maxlen=max(1, config.smoothing_window))
        self._inputs: list[tuple[Any, Callable[[zenoh.Sample], None]]] = []  # (channel, decoder)
        self._worker_inputs: list[tuple[Any, Callable[[zenoh.Sample], None]]] = []  # and the forces
        self._forces_sub: zenoh.Subscriber | None = None
        self._drain_lock = threading.Lock()  # the worker, or the watch while forces are silent
        self._worker: threading.Thread | None = None
        self._failure: BaseException | None = None
        self._last_rx: dict[str, float] = {}  # monotonic time of each stream's last sample
        self._last_ok: dict[str, float] = {}  # and of its last sample taken into its buffer
        self._refused: dict[str, str] = {}  # why a stream's newest samples were refused
        self.bounds = StampBounds(config.max_future, config.max_past)
        self._late = {s: LateRun() for s in (*STREAMS, "hand_pose")}
        self._failing_since: float | None = None  # monotonic time of the first of the failing sets
        self._failures = 0
        self._slow = 0.0  # s: a running mean of the recent sets' compute time
        self.pace = Pace(config.max_rate)  # the live metrics against the rate their forces allow
        self.params_source = "config"
        self._params_lock = threading.Lock()  # a put and a query may change the params together
        self._ages: dict[str, float | None] = dict.fromkeys(STREAMS)
        self._seq = 0
        self._next_time = 0.0
        self._metrics_pub: zenoh.Publisher | None = None
        #: the Monte Carlo block: paced by a thread of its own, computed in a process of its own (band.py)
        self.band_process = BandProcess(svc.stop)
        self.band = Decimated(self._band_failed, compute=self.band_process)
        #: the clock that stamps are checked against (a recording's receive time when re-scoring)
        self.clock: Callable[[], float] = time.time
        #: seq of the newest sample received on each stream: a set's ``inputs``, which lets
        #: ``graspq rescore`` give each recorded set exactly the samples the live one had
        self.inputs: dict[str, int] = {}
        #: seq of the two samples of each stream the set's data came from (once twice when held)
        self._used: dict[str, list[int]] = {}

    # inputs: taken from their channels by the worker (``_drain``), so they only decode and store
    def subscribe(self, session: zenoh.Session) -> None:
        """Declare the stream subscribers, each with a channel the worker drains (no callbacks:
        a Python callback per sample on Zenoh's threads took the GIL from the worker 1,500 times
        a second). Ring channels: when a set takes longer than a channel's worth of samples (the
        volume measure of four contacts takes seconds), the oldest samples give way, where a FIFO
        channel would block Zenoh's receive thread and with it every query of the service. Force
        samples lost so show as gaps in their seq (``missing_forces``)."""
        keys = self.svc.keys
        streams = [(keys.joints, self.on_joints), (keys.pose, self.on_pose)]
        if self.config.hand_pose_key:
            streams.append((self.config.hand_pose_key, self.on_hand_pose))
        inputs: list[tuple[Any, Callable[[zenoh.Sample], None]]] = []
        for key, on in streams:
            sub = self.svc.declare(session.declare_subscriber(key, zenoh.handlers.RingChannel(CHANNEL)))
            inputs.append((sub.handler, on))
        forces = session.declare_subscriber(keys.forces, zenoh.handlers.RingChannel(CHANNEL))
        self._forces_sub = self.svc.declare(forces)
        self.attach(inputs, forces.handler)

    def attach(self, inputs: list[tuple[Any, Callable[[zenoh.Sample], None]]], forces: Any) -> None:
        """The channels the worker drains: ``inputs`` (channel, decoder) and the forces' channel.

        The worker takes the forces first: a joints or pose sample sent before a force sample is
        then in its channel by the time the force sample is taken. Taken the other way round, a
        burst that is still arriving leaves its newest forces without their joints, and those sets
        were skipped as stale while the joints waited in the channel."""
        self._inputs = list(inputs)
        self._worker_inputs = [(forces, self.on_forces), *self._inputs]

    def _received(self, stream: str, payload: bytes, cls: type[Any]) -> Any:
        """The decoded message, or None when it is dropped: over ``max_sample`` bytes, malformed,
        or stamped outside the bounds of this machine's clock (never entering a buffer)."""
        counters = self.svc.counters
        counters.inc("received")
        counters.inc(f"received_{stream}")
        size = len(payload)
        if size > self.config.max_sample:
            counters.drop(f"oversized_{stream}", f"{size} bytes (limit {self.config.max_sample})", self.svc.log)
            return None
        try:
            msg = cls.decode(payload)
        except MessageError as exc:
            counters.drop(f"malformed_{stream}", str(exc), self.svc.log)
            return None
        self._last_rx[stream] = time.monotonic()
        self.inputs[stream] = msg.seq
        now = self.clock()
        bound = self.bounds.check(msg.stamp, now)
        if bound is not None:
            offset = msg.stamp - now
            limit = self.bounds.max_future if bound == "future" else self.bounds.max_past
            side = "ahead of" if bound == "future" else "behind"
            why = f"{stream} dropped as {bound}_{stream}: stamps {abs(offset):.3f} s {side} this machine's clock"
            self._refused[stream] = f"{why} (max_{bound} {limit:g} s; are the clocks synchronised?)"
            counters.drop(f"{bound}_{stream}", why, self.svc.log)
            return None
        return msg

    def _accepted(self, stream: str) -> None:
        self._last_ok[stream] = time.monotonic()
        self._refused.pop(stream, None)

    def _clock_step(self, stream: str, newest: float | None, stamp: float) -> None:
        back = f"{newest - stamp:.3f} s " if newest is not None else ""
        self.svc.counters.inc(f"clock_step_{stream}")
        self.svc.log.warning(
            "%s: %d samples in a row older than the newest (%sback): the sender's clock stepped; starting again",
            stream,
            self._late[stream].limit,
            back,
        )

    def _store(self, stream: str, buffer: StreamBuffer, stamp: float, seq: int, value: np.ndarray) -> None:
        newest = buffer.newest_stamp()
        outcome = buffer.add(stamp, seq, value)
        if outcome == "ok":
            self._late[stream].ok()
        elif self._late[stream].late():  # a run of late samples: the sender's clock stepped back
            buffer.clear()
            buffer.add(stamp, seq, value)
            self._clock_step(stream, newest, stamp)
            outcome = "ok"
        if outcome in ("duplicate", "too_old"):
            self.svc.counters.drop(f"{outcome}_{stream}", f"stamp {stamp}", self.svc.log)
            return
        if outcome == "reordered":
            self.svc.counters.inc(f"reordered_{stream}")
        self._accepted(stream)

    def on_joints(self, sample: zenoh.Sample) -> None:
        self.joints_in(sample.payload.to_bytes())

    def on_pose(self, sample: zenoh.Sample) -> None:
        self.pose_in(sample.payload.to_bytes())

    def on_hand_pose(self, sample: zenoh.Sample) -> None:
        self.hand_pose_in(sample.payload.to_bytes())

    def on_forces(self, sample: zenoh.Sample) -> None:
        self.pace.forces(time.monotonic())
        self.forces_in(sample.payload.to_bytes())

    # the payloads themselves: a live sample's or a recorded one's (``graspq rescore``)
    def joints_in(self, payload: bytes) -> None:
        msg = self._received("joints", payload, Joints)
        if msg is not None:
            self._store("joints", self.joints, msg.stamp, msg.seq, np.asarray(msg.position))

    def pose_in(self, payload: bytes) -> None:
        msg = self._received("pose", payload, Pose)
        if msg is not None:
            self._store("pose", self.pose, msg.stamp, msg.seq, np.asarray(msg.position + msg.orientation))

    def hand_pose_in(self, payload: bytes) -> None:
        msg = self._received("hand_pose", payload, Pose)
        if msg is not None:
            value = np.asarray(msg.position + msg.orientation)
            self._store("hand_pose", self.hand_pose, msg.stamp, msg.seq, value)

    def forces_in(self, payload: bytes) -> None:
        """A force sample joins the waiting ones (worker thread only)."""
        msg = self._received("forces", payload, Forces)
        if msg is None:
            return
        if self._recent and msg.stamp <= self._recent[-1].stamp:
            if not self._late["forces"].late():
                reason = "duplicate_forces" if msg.stamp == self._recent[-1].stamp else "late_forces"
                self.svc.counters.drop(reason, f"stamp {msg.stamp}", self.svc.log)
                return
            self._clock_step("forces", self._recent[-1].stamp, msg.stamp)  # and start again from it
            self._recent.clear()
            self._pending.clear()
        else:
            self._late["forces"].ok()
        self._accepted("forces")
        if self._recent and 1 < msg.seq - self._recent[-1].seq <= MAX_SEQ_GAP:
            gap = msg.seq - self._recent[-1].seq - 1  # lost on the way: network, publisher or channel
            self.svc.counters.drop("missing_forces", f"seq {self._recent[-1].seq} then {msg.seq}", self.svc.log, gap)
        self._recent.append(msg)
        if len(self._pending) == self._pending.maxlen:
            self.svc.counters.inc("coalesced_forces")  # the oldest waiting sample gives way
        self._pending.append(msg)

    def _drain(self, forces: bool) -> None:
        """Take every sample waiting, with ``forces`` (the worker only) first in the forces channel
        (:meth:`attach`), then in the joints, pose (and hand pose) channels; each loop is bounded by
        the channel's capacity."""
        inputs = self._worker_inputs if forces else self._inputs
        with self._drain_lock:
            for handler, on in inputs:
                for _ in range(CHANNEL):
                    sample = handler.try_recv()
                    if sample is None:
                        break
                    try:
                        on(sample)
                    except Exception as exc:  # a bad sample must not end the worker
                        name = f"callback_error_{on.__name__.removeprefix('on_')}"
                        self.svc.counters.drop(name, f"{type(exc).__name__}: {exc}"[:200], self.svc.log)

    def on_params(self, sample: zenoh.Sample) -> None:
        try:
            changes, _ = decode_payload(sample.payload.to_bytes(), str(sample.encoding), self.config.max_params)
            self.set_params(changes)
        except Unservable as exc:
            self.svc.counters.drop("refused_params", str(exc), self.svc.log)
        except ValueError as exc:
            self.svc.counters.drop("bad_params", str(exc), self.svc.log)

    def set_params(self, changes: dict[str, Any]) -> QualityParams:
        """Apply ``changes`` and keep them in the state file; ValueError (Unservable for params
        the service cannot serve) names the field and changes nothing."""
        with self._params_lock:
            params = self.params.updated(changes)
            params.check_servable(self.config.max_rate)
            self.params = params
            self.params_source = "run time"
            self.svc.log.info("params now %s", params.to_map())
            self._save(params)
        return params

    def _save(self, params: QualityParams) -> None:
        path = self.config.state_file
        if path is None:
            return
        try:
            save_params(path, params.to_map())
        except OSError as exc:  # the params still apply; only a restart would lose them
            self.svc.counters.inc("state_not_saved")
            self.svc.log.warning("params not saved to %s (%s): a restart goes back to the config's", path, exc)

    def resume(self) -> None:
        """Take the params saved by an earlier run, if any (they were set at run time, after the
        config was written); a state file that cannot be used is named and left as it is."""
        path = self.config.state_file
        if path is None:
            return
        try:
            saved = load_params(path)
            if saved is None:
                self.svc.log.info("no saved params in %s: using the config's", path)
                return
            params = self.config.params.updated(saved)
            params.check_servable(self.config.max_rate)
        except ValueError as exc:
            self.svc.log.warning("saved params not used (%s): using the config's", exc)
            return
        self.params = params
        self.params_source = f"state file {path}"
        self.svc.log.info("resumed the run-time params saved in %s: %s", path, params.to_map())

    # queries ----------------------------------------------------------------------------------
    def _reply(self, query: zenoh.Query, name: str, obj: Any, as_json: bool = False) -> None:
        key = self.svc.keys.of("quality", name)  # the concrete key, also when asked with a wildcard
        if as_json:
            query.reply(key, json.dumps(obj), encoding=zenoh.Encoding("application/json"))
        else:
            query.reply(key, pack(obj), encoding=zenoh.Encoding(ENCODING))

    def on_latest(self, query: zenoh.Query) -> None:
        latest = self.ring.latest()
        if latest is None:
            query.reply_err(f"no metrics yet: {self.waiting_for()}")
        else:
            self._reply(query, "latest", latest)

    def on_history(self, query: zenoh.Query) -> None:
        try:
            n, since = parse_history_parameters(str(query.parameters), self.config.history)
        except ValueError as exc:
            query.reply_err(str(exc))
            return
        self._reply(query, "history", {"v": 1, "metrics": self.ring.history(n, since)})

    def on_evaluate(self, query: zenoh.Query) -> None:
        from services.quality import evaluate

        try:
            request, as_json = decode_request(query, self.config.max_request)
            batch = isinstance(request, dict) and "grasps" in request
            result = self._evaluate_batch(request) if batch else evaluate(request)
        except ValueError as exc:
            self.svc.counters.drop("bad_evaluate_request", str(exc), self.svc.log)
            query.reply_err(str(exc))
            return
        self.svc.counters.inc("evaluate_requests")
        self._reply(query, "evaluate", result, as_json)

    def _evaluate_batch(self, request: dict[str, Any]) -> dict[str, Any]:
        """``{"grasps": [...]}`` -> ``{"results": [...]}``, one ``evaluate`` output per grasp in
        order; a bad grasp gets ``{"error": ...}`` in its place and never fails the others."""
        from services.quality import evaluate

        grasps = request["grasps"]
        if set(request) != {"grasps"}:
            other = sorted(set(request) - {"grasps"})[0]
            raise ValueError(f"batch: unknown field {other!r} (a batch holds grasps only)")
        if not isinstance(grasps, list):
            raise ValueError("grasps: expected a list of grasp descriptions")
        if len(grasps) > MAX_BATCH:
            raise ValueError(f"grasps: {len(grasps)} in one query, at most {MAX_BATCH} (Client.evaluate_batch splits)")
        results: list[dict[str, Any]] = []
        for i, grasp in enumerate(grasps):
            try:
                results.append(evaluate(grasp))
            except ValueError as exc:
                self.svc.counters.drop("bad_evaluate_grasp", f"grasps[{i}]: {exc}", self.svc.log)
                results.append({"error": f"grasps[{i}]: {exc}"})
        self.svc.counters.inc("evaluated_grasps", len(grasps))
        return {"results": results}

    def on_params_query(self, query: zenoh.Query) -> None:
        try:
            if query.payload is not None and query.payload.to_bytes():
                changes, _ = decode_request(query, self.config.max_params)
                self.set_params(changes)
        except ValueError as exc:
            reason = "refused_params" if isinstance(exc, Unservable) else "bad_params"
            self.svc.counters.drop(reason, str(exc), self.svc.log)
            query.reply_err(str(exc))
            return
        self._reply(query, "params", self.params.to_map())

    # the worker -------------------------------------------------------------------------------
    def waiting_for(self) -> str:
        stale = [s for s in STREAMS if self._ages.get(s) is None]
        return "waiting for " + ", ".join(stale) if stale else "no set formed yet"

    def stream_status(self) -> dict[str, Any]:
        now = time.monotonic()
        return {
            s: {
                "last_received_s_ago": (now - self._last_rx[s]) if s in self._last_rx else None,
                "last_accepted_s_ago": (now - self._last_ok[s]) if s in self._last_ok else None,
                "age_at_last_set": self._ages.get(s),
                "refused": self._refused.get(s),
            }
            for s in (*STREAMS, "hand_pose")
            if s != "hand_pose" or self.config.hand_pose_key
        }

    def smoothed(self, newest: Forces) -> dict[str, list[float]]:
        if self.config.smoothing == "none":
            return newest.fingers
        window = list(self._recent)
        out = {}
        for finger, value in newest.fingers.items():
            rows = np.array([m.fingers[finger] for m in window if finger in m.fingers])
            reduce = np.median if self.config.smoothing == "median" else np.mean
            out[finger] = list(reduce(rows, axis=0)) if len(rows) else value
        return out

    def form_set(self, forces: Forces) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict[str, float]] | None:
        """Joints, pose (and the tracked palm) at the force stamp with the ages used, or None (and
        status says which stream is stale).

        Data within ``max_age`` of the force stamp is fresh; a late stream (a TCP retransmission
        holds it while the forces come on another link) has its newest sample held up to
        ``max_hold``, and the set lists it in ``held``, rather than waiting for the retransmission;
        older than that, the stream is stale and no set is formed."""
        t, bound = forces.stamp, max(self.config.max_hold, self.config.max_age)
        q = self.joints.sample(t, bound)
        pose = self.pose.sample(t, bound)
        hand = self.hand_pose.sample(t, bound) if self.config.hand_pose_key else None
        self._ages = {
            "joints": q.age if q else None,
            "forces": 0.0,
            "pose": pose.age if pose else None,
        }
        buffers = {"joints": (q, self.joints), "pose": (pose, self.pose)}
        if self.config.hand_pose_key:
            buffers["hand_pose"] = (hand, self.hand_pose)
        stale = [name for name, (s, _) in buffers.items() if s is None]
        if stale:
            parts = []
            for name in stale:
                last = buffers[name][1].newest_stamp()
                if last is None:
                    part = f"{name} stale (none)"
                elif t >= last:
                    part = f"{name} stale ({t - last:.3f} s old)"
                else:
                    part = f"{name} stale (no sample within {bound:g} s of the force stamp)"
                refused = self._refused.get(name)
                parts.append(f"{part}: {refused}" if refused else part)
            self.svc.set_state("stale", ", ".join(parts))
            self.svc.counters.inc("sets_skipped_stale")
            return None
        assert q is not None and pose is not None
        palm = None
        if hand is not None:
            from common.geometry import pose_matrix

            palm = pose_matrix(hand.value[:3], hand.value[3:]) @ self.config.palm_in_hand_receiver
        ages = {"joints": q.age, "pose": pose.age}
        self._used = {"joints": list(q.seqs), "pose": list(pose.seqs)}
        if hand is not None:
            ages["hand_pose"] = hand.age
            self._used["hand_pose"] = list(hand.seqs)
        return q.value, pose.value, palm, ages

    def process(self, forces: Forces) -> dict[str, Any] | None:
        """Metrics of the set at this force sample, or None when a stream is stale."""
        started = time.perf_counter()
        formed = self.form_set(forces)
        if formed is None:
            return None
        q, pose, palm, ages = formed
        sensed = self.smoothed(forces)
        params = self.params
        found, states = contacts(self.config.contact, q, sensed, pose, palm, params.shape)
        result = score(found, params, self.config.reference)
        self._seq += 1
        block = self._band(found, params, result, forces.stamp, pose, palm)
        metrics: dict[str, Any] = {
            "v": 1,
            "stamp": forces.stamp,
            "seq": self._seq,
            **result,
            "contacts": [contact_map(c, params.mu) for c in found],
            "shape": params.shape.kind if params.shape is not None else None,
            "fingers": states,
            "refused": refusals(self.config.contact, sensed, states),
            "overload": forces.overload or {},
            "params": self._map_of(params),
            "age": {**ages, "set": self.clock() - forces.stamp},
            "held": [name for name, age in ages.items() if age > self.config.max_age],
            "inputs": dict(self.inputs),
            "used": self._used,
            "compute_time": time.perf_counter() - started,
        }
        if block is not None:
            metrics["mc"] = block
        return metrics

    def _band(
        self, found: list[Contact], params: QualityParams, result: dict[str, Any], stamp: float,
        pose: np.ndarray, palm: np.ndarray | None,
    ) -> dict[str, Any] | None:  # fmt: skip
        """Add q_lrw_lo and q_lrw_sum_lo to each case of ``result``, hand this set to the Monte
        Carlo thread and return its newest block (None: none yet, or older than a few blocks)."""
        model = params.uncertainty
        if not model.enabled:
            return None
        grasp = None
        if found:
            forces = np.array([c.force for c in found])
            receivers = None
            if palm is not None:  # a hand receiver's errors move the hand about that receiver too
                from common.geometry import invert
                from services.quality.core.contacts import object_from_palm

                hand = object_from_palm(self.config.contact, pose, palm) @ invert(self.config.palm_in_hand_receiver)
                receivers = np.array([[0.0, 0.0, 0.0], hand[:3, 3]])
            grasp = Grasp(  # the cones' axes as scored: the surface normals with a shape (score.axes_of)
                np.array([c.position for c in found]), axes_of(found), np.linalg.norm(forces, axis=1), params.mu,
                params.edges, params.rho, np.asarray(self.config.reference, dtype=np.float64),
                dome_radius=self.config.contact.dome_radius, receivers=receivers,
                slots=np.array([FINGERS.index(c.finger) for c in found]),
            )  # fmt: skip
            with_lower_bounds(result, grasp, model)
        else:
            for case in ("unit", "measured"):
                if result.get(case) is not None:
                    result[case].update(q_lrw_lo=0.0, q_lrw_sum_lo=0.0)
        self.band.submit(grasp, model, self._seq, stamp)
        max_age = max(1.0, 5.0 / model.rate) if model.rate > 0 else 0.0
        return self.band.latest(self.clock(), max_age)

    def band_status(self) -> dict[str, Any]:
        """The Monte Carlo process: its pid (None: not started, or ended), restarts, blocks given."""
        return {"pid": self.band_process.pid, "restarts": self.band_process.restarts, "blocks": self.band.blocks}

    def _band_failed(self, exc: BaseException) -> None:
        if not self.svc.stop.is_set():  # a block cut short by the stop is no error
            self.svc.counters.drop("band_error", f"{type(exc).__name__}: {exc}"[:200], self.svc.log)

    def _map_of(self, params: QualityParams) -> dict[str, Any]:
        """params.to_map(), made again only when the params change (``asdict`` is costly at 1 kHz;
        docs/performance.md)."""
        if self._params_map[0] is not params:
            self._params_map = (params, params.to_map())
        return self._params_map[1]

    def run(self) -> None:
        """Score sets on a worker thread until the service stops; this thread watches for silent
        streams. One worker: a second one was slower on a 2-core machine that also runs the
        publishers and the router (docs/performance.md)."""
        self._metrics_pub = self.svc.publisher(self.svc.keys.metrics, stream=True)
        self._worker = threading.Thread(target=self._work, name="quality-worker", daemon=True)
        self._worker.start()
        model = self.params.uncertainty
        if model.enabled and model.rate > 0.0:  # else the child starts with the first block asked for
            self.band_process.start()
        self.band.start(self.svc.stop)
        try:
            while not self.svc.wait(WATCH_PERIOD):
                self._watch()
            if self._forces_sub is not None:
                self._forces_sub.undeclare()  # closes the channel, which ends the worker's recv()
            self._worker.join(10.0)
            self.band.join(10.0)
        finally:
            self.band_process.close()
        if self._failure is not None:
            raise self._failure

    def _work(self) -> None:
        try:
            while not self.svc.stop.is_set():
                forces = self._take()
                if forces is not None:
                    self._score(forces)
        except BaseException as exc:  # the service must not run on without its worker
            closed = isinstance(exc, zenoh.ZError) and self.svc.stop.is_set()  # run() closed the channel
            if not closed:
                self._failure = exc
            self.svc.stop.set()

    def _score(self, forces: Forces) -> None:
        try:
            metrics = self.process(forces)
        except (ValueError, np.linalg.LinAlgError) as exc:
            self.svc.counters.drop("quality_error", str(exc), self.svc.log)
            self._failed(str(exc))
            return
        if metrics is not None:
            self.ring.add(metrics)
            assert self._metrics_pub is not None
            self.svc.publish(self._metrics_pub, metrics)
            self._served(metrics)

    def _failed(self, reason: str) -> None:
        """A set raised: after FAIL_RUN in a row, or failures for a second, the state says so."""
        now = time.monotonic()
        if self._failing_since is None:
            self._failing_since, self._failures = now, 0
        self._failures += 1
        failing_for = now - self._failing_since
        if self._failures >= FAIL_RUN or failing_for >= 1.0:
            detail = f"no metrics: every set fails ({self._failures} in {failing_for:.1f} s, quality_error): {reason}"
            self.svc.set_state("error", detail)

    def _served(self, metrics: dict[str, Any]) -> None:
        """State after a published set: running (saying which streams were held), or degraded when
        the sets take so long that ``max_rate`` is far from being kept, or when the metrics fall
        short of the rate their forces allow (:class:`Pace`: late, bursty forces)."""
        self._failing_since = None
        self._slow = 0.8 * self._slow + 0.2 * metrics["compute_time"]
        interval = 1.0 / self.config.max_rate
        now = time.monotonic()
        self.pace.metric(now, metrics["age"]["set"])
        notes = [f"holding {name} {metrics['age'][name]:.3f} s (late stream)" for name in metrics["held"]]
        late = self.pace.lateness(now)
        notes += [late] if late is not None else []
        short = self.pace.short(now)
        if self._slow > max(2.0 * interval, 0.05):
            rate = f"a set takes {self._slow:.2f} s, so metrics come at most {1.0 / self._slow:.2g} Hz"
            self.svc.set_state("degraded", f"{rate} of max_rate {self.config.max_rate:g} Hz")
        elif short is not None:
            self.svc.set_state("degraded", short)
        else:
            self.svc.set_state("running", ", ".join(notes))

    def _take(self) -> Forces | None:
        """The next force sample to score once the rate allows one (:func:`next_sample`), else
        None; blocks in the forces channel while no sample waits."""
        assert self._forces_sub is not None
        if not self._pending:
            self.on_forces(self._forces_sub.handler.recv())  # the GIL is released while it waits
        self._drain(forces=True)
        interval = 1.0 / self.config.max_rate
        now = time.monotonic()
        delay = self._next_time - now
        if delay > 0.0:
            self.svc.wait(delay)
            return None
        forces, coalesced = next_sample(self._pending, interval)
        if coalesced:
            self.svc.counters.inc("coalesced_forces", coalesced)
        if forces is not None:
            self._next_time = next_slot(self._next_time, now, interval, self.config.queue)
        return forces

    def _watch(self) -> None:
        """Every WATCH_PERIOD: while the forces are silent the worker waits in their channel, so
        the other streams are taken from theirs here (their status stays current), and status
        says which streams send nothing."""
        if time.monotonic() - self._last_ok.get("forces", -1e9) > WATCH_PERIOD:
            self._drain(forces=False)
            self._check_silence()

    def _check_silence(self) -> None:
        """Streams with nothing taken for a second: status names them, and says why when their
        samples come but are refused (their stamps out of bounds, ...)."""
        now = time.monotonic()
        silent = [s for s in STREAMS if now - self._last_ok.get(s, -1e9) > max(1.0, 10 * self.config.max_age)]
        if not silent:
            return
        refused = [s for s in silent if s in self._refused and now - self._last_rx.get(s, -1e9) <= 1.0]
        quiet = [s for s in silent if s not in refused]
        parts = (["no data on " + ", ".join(quiet)] if quiet else []) + [self._refused[s] for s in refused]
        self.svc.set_state("stale", "; ".join(parts))


def contact_map(contact: Contact, mu: float | None = None) -> dict[str, Any]:
    """A contact of the metrics; with the object's shape also its inward ``normal`` and whether
    the force lies outside the friction cone of ``mu`` about it (``slipping``)."""
    out: dict[str, Any] = {
        "finger": contact.finger,
        "position": [float(x) for x in contact.position],
        "force": [float(x) for x in contact.force],
        "angle": contact.angle,
    }
    if contact.normal is not None:
        out["normal"] = [float(x) for x in contact.normal]
        out["slipping"] = bool(slipping(contact, mu)) if mu is not None else None
    return out


def main(config: QualityConfig) -> int:
    """Run the quality service until SIGINT/SIGTERM (or ``config.stop``)."""
    warm_up()
    # numba and LLVM leave a large heap of long-lived objects; keep the cyclic collector from
    # walking it again and again (pauses that would hold up 1 kHz sets)
    gc.freeze()
    with Service("quality", config) as svc:
        pipeline = QualityPipeline(svc, config)
        pipeline.resume()
        # status has every field before any other queryable answers: a script that saw params
        # answer may read status next
        svc.add_status("streams", pipeline.stream_status)
        svc.add_status("params", lambda: pipeline.params.to_map())
        svc.add_status("params_source", lambda: pipeline.params_source)
        svc.add_status("band", pipeline.band_status)
        svc.set_device(
            fingers=list(FINGERS),
            hand=config.contact.hand.side if hasattr(config.contact.hand, "side") else "right",
        )
        keys = svc.keys
        pipeline.subscribe(svc.session)
        small = config.max_params
        svc.subscribe(keys.of("quality", "params"), pipeline.on_params, name="params", max_bytes=small)
        svc.queryable(keys.of("quality", "params"), pipeline.on_params_query, name="params_query", max_bytes=small)
        svc.queryable(keys.of("quality", "latest"), pipeline.on_latest, name="latest", max_bytes=small)
        svc.queryable(keys.of("quality", "history"), pipeline.on_history, name="history", max_bytes=small)
        evaluate_cap = config.max_request
        svc.queryable(keys.of("quality", "evaluate"), pipeline.on_evaluate, name="evaluate", max_bytes=evaluate_cap)
        svc.set_state("waiting", pipeline.waiting_for())
        pipeline.run()
    return 0
