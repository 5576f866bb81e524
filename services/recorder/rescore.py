"""``graspq rescore``: run a recording's joints, forces and poses through the quality pipeline again,
offline and as fast as the CPU allows, with other mu, edges or rho; new metrics into a new MCAP.

The pipeline is the live service's own (``QualityPipeline``), fed the recorded payloads with the
recording's receive time as its clock. By default it scores the sets the live service scored:
each recorded metrics message names, in ``inputs``, the newest sample of every stream the live
service had received, and the set is formed once exactly those samples are in (unchanged
parameters give the recorded metrics again). ``--rate HZ`` instead scores the force samples at that
rate, for a recording without the quality service's metrics. docs/recording.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap.exceptions import McapError
from mcap.records import Attachment, Chunk, Message
from mcap.stream_reader import StreamReader

from common.keys import PREFIX, check_rig
from common.messages import pack
from common.service import Counters, Service
from services.quality.config import build_config
from services.quality.params import QualityParams
from services.quality.service import QualityConfig, QualityPipeline
from services.recorder.mcapio import SEQUENCE_MASK, Reading, Recorded, from_json
from services.recorder.record import McapSink, RecordConfig
from services.recorder.schemas import key_path

#: the name of the quality config attached to a recording (``graspq record --attach``)
CONFIG_ATTACHMENT = "quality.yaml"
#: s of receive time a recorded set waits for its inputs to appear in the file: the recorder may
#: have received a joints sample after the metrics formed with it (they take other routes)
LOOKAHEAD = 2.0
#: recorded samples of a stream kept waiting for a set that needs them; beyond it the oldest are
#: fed at once (memory stays bounded when the metrics stop partway through a recording)
MAX_WAITING = 100_000
#: the stream a key path feeds, besides the hand receiver of the config
STREAM_OF = {"hand/joints": "joints", "tactile/forces": "forces", "tracker/pose": "pose"}


@dataclass
class RescoreConfig:
    source: str
    output: str
    quality: QualityConfig
    config_text: str  # the quality config used, attached to the output
    overrides: dict[str, Any] = field(default_factory=dict)  # mu, edges, rho given on the command line
    rate: float | None = None  # Hz: score force samples at this rate instead of the recorded sets
    rig: str | None = None


@dataclass
class Tally:
    recorded: int = 0  # recorded metrics messages met
    scored: int = 0  # new metrics written
    stale: int = 0  # sets the pipeline could not form (a stream stale, as live)
    missing: int = 0  # recorded sets whose inputs are not all in the recording
    failed: int = 0  # sets that raised (quality_error, as live)
    differ: int = 0  # recorded sets re-formed from other samples than the live service had
    malformed: int = 0  # recorded metrics without a stamp (not written by a graspq quality service)
    copied: int = 0  # other messages copied through
    complete: bool = True
    error: str = ""
    refused: dict[str, int] = field(default_factory=dict)  # the pipeline's drop counters

    def line(self) -> str:
        parts = [f"{self.scored:,} sets scored"]
        if self.recorded:
            parts.append(f"of {self.recorded:,} recorded")
        for name in ("stale", "missing", "failed", "malformed"):
            if getattr(self, name):
                parts.append(f"{getattr(self, name):,} {name}")
        if self.differ:
            parts.append(f"{self.differ:,} formed from other samples than live (the recording lacks some)")
        return ", ".join(parts)


def differing(new: dict[str, Any], live: dict[str, Any]) -> list[str]:
    """The streams whose data came from other samples than the live set's: the two samples each
    interpolated between (``used``), or, in metrics recorded before ``used``, their ``age``."""
    if isinstance(live.get("used"), dict):
        return sorted(s for s in set(new["used"]) | set(live["used"]) if new["used"].get(s) != live["used"].get(s))
    live_age = live.get("age") or {}
    return [s for s, age in new["age"].items() if s != "set" and not same(age, live_age.get(s))]


def same(a: Any, b: Any) -> bool:
    """Two recorded ages (s, or None) agree: the set was formed from the same samples."""
    if a is None or b is None:
        return a is b
    return abs(float(a) - float(b)) <= 1e-9


def attachments_at_start(path: str) -> dict[str, bytes]:
    """The attachments written before the first message (``graspq record --attach`` writes them
    first, so a recording cut short still has them)."""
    found: dict[str, bytes] = {}
    with open(path, "rb") as stream:
        try:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, Attachment):
                    found[record.name] = bytes(record.data)
                elif isinstance(record, Chunk | Message):
                    break
        except (McapError, EOFError, ValueError):
            pass  # a cut or bad file: Reading says so when the messages are read
    return found


class Rescorer:
    """The recorded messages in file order: inputs into the pipeline, new metrics and everything
    else into the sink."""

    def __init__(self, config: RescoreConfig, sink: McapSink) -> None:
        self.config = config
        self.sink = sink
        self.tally = Tally()
        quality = config.quality
        self.pipeline = QualityPipeline(Service("rescore", quality), quality)
        self.now = 0.0  # s: the receive time of the sample being fed
        self.pipeline.clock = lambda: self.now
        self.feeders = {
            "joints": self.pipeline.joints_in,
            "pose": self.pipeline.pose_in,
            "hand_pose": self.pipeline.hand_pose_in,
            "forces": self.pipeline.forces_in,
        }
        self.hand_pose_path = key_path(quality.hand_pose_key) if quality.hand_pose_key else None
        self.waiting: dict[str, collections.deque[Recorded]] = collections.defaultdict(collections.deque)
        self.sets: collections.deque[Recorded] = collections.deque()  # recorded metrics not yet scored
        self.rig: str | None = config.rig
        self._params: dict[str, QualityParams] = {}
        self._last_stamp = -1e300
        self._head: dict[str, Any] | None = None  # the first waiting set, parsed

    def stream_of(self, path: str) -> str | None:
        if path == self.hand_pose_path:
            return "hand_pose"
        return STREAM_OF.get(path)

    def run(self, messages: Iterator[Recorded]) -> None:
        for rec in messages:
            parts = rec.topic.split("/", 2)
            if len(parts) < 3 or parts[0] != PREFIX:
                self.copy(rec)
                continue
            if self.rig is None:
                self.rig = parts[1]
            if parts[1] != self.rig:
                self.copy(rec)
                continue
            path = parts[2]
            stream = self.stream_of(path)
            if path == "quality/metrics":
                self.tally.recorded += 1
                if self.config.rate is None:
                    self.sets.append(rec)
            elif stream is None:
                self.copy(rec)
            elif self.config.rate is None:
                waiting = self.waiting[stream]
                waiting.append(rec)
                if len(waiting) > MAX_WAITING:
                    self.feed(stream, waiting.popleft())
                self.copy(rec)
            else:
                self.copy(rec)
                self.feed(stream, rec)
                if stream == "forces":
                    self.score_at_rate(rec)
            self.score_ready(rec.log_time, final=False)
        self.score_ready(0, final=True)

    def copy(self, rec: Recorded) -> None:
        self.sink.write_json(rec.log_time, rec.topic, rec.data, rec.publish_time, rec.sequence)
        self.tally.copied += 1

    def feed(self, stream: str, rec: Recorded) -> None:
        self.now = rec.log_time / 1e9
        self.feeders[stream](from_json(rec.data))

    # the recorded sets ------------------------------------------------------------------
    def score_ready(self, log_time: int, final: bool) -> None:
        """Score the recorded sets whose inputs are all in; a set still missing one after
        LOOKAHEAD s of the file (or at its end) is counted ``missing`` and not scored."""
        while self.sets:
            rec = self.sets[0]
            metrics = self._head if self._head is not None else json.loads(rec.data)
            self._head = metrics  # parsed once while it waits for its inputs
            inputs = metrics.get("inputs")
            stamp = metrics.get("stamp")
            if not isinstance(stamp, int | float) or isinstance(stamp, bool):
                self.sets.popleft()
                self._head = None
                self.tally.malformed += 1  # not a metrics message graspq wrote: skipped, counted
                continue
            if not isinstance(inputs, dict):
                raise ValueError(
                    f"{self.config.source}: quality/metrics carry no inputs (recorded before graspq "
                    "recorded them); pass --rate HZ to score the force samples at a rate"
                )
            if not all(self.present(s, seq) for s, seq in inputs.items() if s in self.feeders):
                if not final and log_time - rec.log_time < LOOKAHEAD * 1e9:
                    return
                self.sets.popleft()
                self._head = None
                self.tally.missing += 1
                continue
            self.sets.popleft()
            self._head = None
            for stream, seq in inputs.items():
                if stream in self.feeders:
                    self.feed_until(stream, seq)
            self.score(metrics["stamp"], rec.log_time, metrics)

    def present(self, stream: str, seq: int) -> bool:
        if self.pipeline.inputs.get(stream) == seq:
            return True
        wanted = seq & SEQUENCE_MASK if isinstance(seq, int) else -1
        return any(r.sequence == wanted for r in self.waiting[stream])

    def feed_until(self, stream: str, seq: int) -> None:
        waiting = self.waiting[stream]
        while waiting and self.pipeline.inputs.get(stream) != seq:
            self.feed(stream, waiting.popleft())

    # sets at a rate ----------------------------------------------------------------------
    def score_at_rate(self, rec: Recorded) -> None:
        assert self.config.rate is not None
        pending = self.pipeline._pending
        if not pending:
            return
        stamp = pending[-1].stamp
        if stamp - self._last_stamp >= 1.0 / self.config.rate:
            self._last_stamp = stamp
            self.score(stamp, rec.log_time, {})

    # one set --------------------------------------------------------------------------------
    def params_of(self, recorded: Any) -> QualityParams:
        base = recorded if isinstance(recorded, dict) else self.config.quality.params.to_map()
        name = json.dumps([base, self.config.overrides], sort_keys=True)
        found = self._params.get(name)
        if found is None:
            found = QualityParams().updated({**base, **self.config.overrides})
            self._params[name] = found
        return found

    def score(self, stamp: float, log_time: int, recorded: dict[str, Any]) -> None:
        """Score the force sample at ``stamp``; ``recorded`` is the live set's metrics (empty at a
        rate). A set whose joints or pose came from other samples than the live one's (the
        recorder missed one the service had: their ``age`` differs) says so in ``rescored``."""
        pending = self.pipeline._pending
        forces = next((f for f in pending if f.stamp == stamp), None)
        if forces is None:
            self.tally.missing += 1
            return
        while pending and pending[0].stamp <= stamp:  # it and the older ones are taken, as live
            pending.popleft()
        self.pipeline.params = self.params_of(recorded.get("params"))
        started = time.perf_counter()
        try:
            metrics = self.pipeline.process(forces)
        except (ValueError, ArithmeticError) as exc:
            self.pipeline.svc.counters.drop("quality_error", str(exc), self.pipeline.svc.log)
            self.tally.failed += 1
            return
        if metrics is None:
            self.tally.stale += 1
            return
        metrics["compute_time"] = time.perf_counter() - started
        if recorded:
            differ = differing(metrics, recorded)
            metrics["rescored"] = {"seq": recorded.get("seq"), "inputs_differ": differ}
            if differ:
                self.tally.differ += 1
        key = f"{PREFIX}/{self.rig}/quality/metrics"
        self.sink.write(log_time, key, pack(metrics))
        self.tally.scored += 1


def rescore(config: RescoreConfig, progress: bool = True) -> Tally:
    """Re-score ``config.source`` into ``config.output``; the tally says what was done."""
    # the pipeline counts what it refuses, as live; the tally and the summary give the counts
    logging.getLogger("graspq.rescore").setLevel(logging.ERROR)
    record_config = RecordConfig(rig=config.rig or "default", output=config.output, keys=[])
    with open(config.source, "rb") as source, open(config.output, "wb") as out:
        sink = McapSink(out, record_config, Counters())
        created = time.time_ns()
        sink.writer.add_attachment(created, created, CONFIG_ATTACHMENT, "application/yaml", config.config_text.encode())
        rescorer = Rescorer(config, sink)
        reading = Reading(source)
        started = time.monotonic()
        rescorer.run(iter(reading))
        tally = rescorer.tally
        tally.complete, tally.error = reading.complete, reading.error
        tally.refused = rescorer.pipeline.svc.counters.snapshot()["dropped"]
        sink.finish(
            {
                "rescored_from": str(Path(config.source).resolve()),
                "rig": rescorer.rig or "",
                "overrides": json.dumps(config.overrides),
                "rate": "" if config.rate is None else f"{config.rate:g}",
                "sets": tally.line(),
                "refused": json.dumps(tally.refused),
                "source_complete": str(tally.complete).lower(),
                "seconds": f"{time.monotonic() - started:.3f}",
            }
        )
    if progress:
        print(f"rescore {config.source} -> {config.output}: {tally.line()} in {time.monotonic() - started:.1f} s")
        if tally.refused:
            counts = ", ".join(f"{name} {n:,}" for name, n in sorted(tally.refused.items()))
            print(f"  inputs refused as the live service refuses them: {counts}")
    return tally


def build(args: argparse.Namespace) -> RescoreConfig:
    source = Path(args.recording)
    if not source.is_file():
        raise ValueError(f"RECORDING: {args.recording} is not a file")
    output = Path(args.output)
    if output.exists() and not args.overwrite:
        raise ValueError(f"-o: {args.output} exists (pass --overwrite to replace it)")
    if output.resolve() == source.resolve():
        raise ValueError("-o: the output must not be the recording itself")
    if args.quality_config:
        try:
            text = Path(args.quality_config).read_text()
        except OSError as exc:
            raise ValueError(f"--quality-config: cannot read {args.quality_config}: {exc.strerror}") from None
    else:
        attached = attachments_at_start(str(source)).get(CONFIG_ATTACHMENT)
        if attached is None:
            raise ValueError(
                "--quality-config: the recording carries no quality config (graspq up --record attaches it); "
                "give the file the live quality service ran with"
            )
        text = attached.decode()
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"--quality-config: not YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError("--quality-config: expected a mapping of settings")
    data["state_file"] = None  # offline: no run-time params from a state file
    rig = check_rig(args.rig) if args.rig else None
    quality = build_config(data, {"rig": rig or "default"})
    overrides = {k: v for k, v in (("mu", args.mu), ("edges", args.edges), ("rho", args.rho)) if v is not None}
    QualityParams().updated(overrides)  # a bad value is named before any work
    if args.rate is not None and not args.rate > 0:
        raise ValueError(f"--rate: {args.rate!r} must be more than 0 Hz")
    return RescoreConfig(str(source), str(output), quality, text, overrides, args.rate, rig)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="graspq rescore",
        description="Re-score a recording offline (no router): the live quality pipeline on the recorded "
        "joints, forces and poses, with other mu, edges or rho; writes a new MCAP with the new metrics "
        "and every other recorded message.",
    )
    p.add_argument("recording", metavar="RECORDING", help="an MCAP file from graspq record or graspq up --record")
    p.add_argument("-o", "--output", required=True, help="the new MCAP file")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.add_argument("--mu", type=float, help="friction coefficient (default: each set's recorded one)")
    p.add_argument("--edges", type=int, help="friction pyramid edges (default: recorded)")
    p.add_argument("--rho", type=float, help="torque scale, 1/m (default: recorded)")
    p.add_argument(
        "--quality-config",
        metavar="FILE",
        help="the quality service's YAML (contact model, max_age, ...; default: the one attached to the recording)",
    )
    p.add_argument(
        "--rate",
        type=float,
        metavar="HZ",
        help="score the force samples at this rate instead of the recorded sets (a recording without metrics)",
    )
    p.add_argument("--rig", help="the rig whose streams are re-scored (default: the first in the file)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        config = build(args)
    except ValueError as exc:
        print(f"graspq rescore: {exc}", file=sys.stderr)
        return 2
    try:
        tally = rescore(config)
    except ValueError as exc:  # a recording that cannot be re-scored this way
        Path(config.output).unlink(missing_ok=True)
        print(f"graspq rescore: {exc}", file=sys.stderr)
        return 2
    if not tally.complete:
        print(f"graspq rescore: the recording ends early ({tally.error}); scored up to its last whole chunk")
    return 0


if __name__ == "__main__":
    sys.exit(main())
