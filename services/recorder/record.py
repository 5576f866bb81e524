"""``graspq record``: every sample under ``graspq/<rig>/**`` (or the keys given) into an MCAP file.

The Zenoh callback only stamps the sample and appends it to a buffer bounded in bytes; a writer
thread converts msgpack to JSON and writes MCAP chunks (zstd), finishing a chunk at least every
``--flush`` s so that a killed recorder loses at most that much. docs/recording.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import mcap
import zenoh
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from common.keys import PREFIX
from common.messages import VERSION
from common.service import Counters, Service, ServiceConfig, add_common_args, common_config, parse_or_exit
from services.recorder import schemas
from services.recorder.mcapio import NotRecordable, to_json

log = logging.getLogger("graspq.recorder")

#: bytes a sample costs in the buffer beyond its payload (the tuple, the key string, the stamp)
ITEM_OVERHEAD = 200
#: the largest sample recorded; the largest graspq message (metrics with 16 contacts) is a few KiB
MAX_SAMPLE = 256 * 1024
#: samples the recorder's subscriber holds while its thread is busy (Service.subscribe): some seconds of streams
RECORD_INBOX = 65536
#: the longest jump in a key's seq counted as samples lost before the recorder; a longer one is a
#: restarted publisher (its seq starts again)
MAX_SEQ_GAP = 100_000


@dataclass
class RecordConfig(ServiceConfig):
    output: str = ""
    keys: list[str] = field(default_factory=list)
    overwrite: bool = False
    duration: float | None = None  # s; None: until SIGINT/SIGTERM
    buffer_bytes: int = 64 * 1024 * 1024
    chunk_size: int = 1024 * 1024
    flush: float = 1.0  # s between forced chunk ends
    progress: float = 1.0  # s between progress lines
    attach: list[str] = field(default_factory=list)  # files stored in the recording, by their name


class Buffer:
    """Samples between the Zenoh callback and the writer, bounded in bytes; a full buffer drops
    the new sample (counted ``buffer_full``) rather than growing or stalling the session."""

    def __init__(self, max_bytes: int, counters: Counters) -> None:
        self.max_bytes = max_bytes
        self.counters = counters
        self._items: collections.deque[tuple[int, str, bytes]] = collections.deque()
        self._bytes = 0
        self.peak_bytes = 0
        self._lock = threading.Lock()
        self._ready = threading.Event()

    def put(self, log_time: int, key: str, payload: bytes) -> None:
        size = len(payload) + ITEM_OVERHEAD
        with self._lock:
            full = self._bytes + size > self.max_bytes
            if not full:
                self._items.append((log_time, key, payload))
                self._bytes += size
                self.peak_bytes = max(self.peak_bytes, self._bytes)
        self.counters.inc("received")
        if full:
            self.counters.drop("buffer_full", f"{key}: the writer is {self._bytes} bytes behind", log)
        else:
            self._ready.set()

    def wake(self) -> None:
        """End a waiting :meth:`take` now."""
        self._ready.set()

    def take(self, timeout: float) -> list[tuple[int, str, bytes]]:
        """Everything buffered, waiting up to ``timeout`` s for something."""
        self._ready.wait(timeout)
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
            self._ready.clear()
        return items


class McapSink:
    """The MCAP file: one channel per key, one schema per schema file, JSON messages."""

    def __init__(self, stream: IO[bytes], config: RecordConfig, counters: Counters) -> None:
        self.stream = stream
        self.counters = counters
        self.writer = Writer(stream, chunk_size=config.chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=f"graspq recorder (mcap {mcap.__version__})")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.per_key: collections.Counter[str] = collections.Counter()
        self._last_seq: dict[str, int] = {}
        self._lock = threading.Lock()
        for path in config.attach:  # first, so that a recording cut short still has them
            now = time.time_ns()
            self.writer.add_attachment(now, now, Path(path).name, attachment_type(path), Path(path).read_bytes())
        self.writer.add_metadata(
            "graspq",
            {
                "rig": config.rig,
                "keys": json.dumps(config.keys),
                "protocol_version": str(VERSION),
                "started": datetime.now(UTC).isoformat(timespec="milliseconds"),
                "host": socket.gethostname(),
                "payloads": "msgpack maps stored as JSON; publish_time = stamp, sequence = seq",
            },
        )

    def channel(self, key: str) -> int:
        found = self._channels.get(key)
        if found is not None:
            return found
        name = schemas.schema_name(schemas.key_path(key))
        schema_id = self._schemas.get(name)
        if schema_id is None:
            title, data = schemas.load(name)
            schema_id = self.writer.register_schema(title, SchemaEncoding.JSONSchema, data)
            self._schemas[name] = schema_id
        meta = {"key": schemas.key_path(key), "schema_file": f"docs/schemas/{name}.json", "wire": "application/msgpack"}
        channel_id = self.writer.register_channel(key, MessageEncoding.JSON, schema_id, meta)
        self._channels[key] = channel_id
        return channel_id

    def write(self, log_time: int, key: str, payload: bytes) -> None:
        try:
            converted = to_json(payload)
        except NotRecordable as exc:
            self.counters.drop(exc.reason, f"{key}: {exc}", log)
            return
        publish = converted.publish_time if converted.publish_time is not None else log_time
        self._count_gap(key, converted.sequence)
        self.write_json(log_time, key, converted.data, publish, converted.sequence)

    def _count_gap(self, key: str, seq: int) -> None:
        """Samples a publisher sent that never reached the recorder (a router drops for a slow
        subscriber under load): the jump in the key's seq, counted ``missing``."""
        last = self._last_seq.get(key)
        self._last_seq[key] = seq
        if last is not None and 1 < seq - last <= MAX_SEQ_GAP:
            self.counters.drop("missing", f"{key}: seq {last} then {seq}", log, seq - last - 1)

    def write_json(self, log_time: int, key: str, data: bytes, publish_time: int, sequence: int) -> None:
        """A message already in JSON (``graspq rescore`` copying a recording's)."""
        self.writer.add_message(self.channel(key), log_time, data, publish_time, sequence)
        with self._lock:
            self.messages += 1
            self.per_key[key] += 1

    def counts(self) -> dict[str, Any]:
        """Messages written, in all and per key (for the status reply, from another thread)."""
        with self._lock:
            return {"messages": self.messages, "keys": dict(self.per_key)}

    def flush(self) -> None:
        self.writer.flush()

    def finish(self, summary: dict[str, str]) -> None:
        self.writer.add_metadata("graspq.recording", summary)
        self.writer.finish()
        self.stream.flush()


class Recorder:
    """The writer thread: buffered samples into the sink, a chunk ended every ``flush`` s."""

    def __init__(self, sink: McapSink, buffer: Buffer, config: RecordConfig) -> None:
        self.sink = sink
        self.buffer = buffer
        self.config = config
        self.error: BaseException | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        last_flush = time.monotonic()
        try:
            while True:
                done = self._done.is_set()  # read before taking: what arrived before the stop is kept
                for log_time, key, payload in self.buffer.take(0.1):
                    self.sink.write(log_time, key, payload)
                if done:
                    return
                if time.monotonic() - last_flush >= self.config.flush:
                    self.sink.flush()
                    last_flush = time.monotonic()
        except Exception as exc:  # a full disk or a closed file: the recording stops, the process says why
            self.error = exc
            log.error("recording stopped: %s: %s", type(exc).__name__, exc)

    def stop(self) -> None:
        self._done.set()
        self.buffer.wake()
        self._thread.join()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()


def attachment_type(path: str) -> str:
    suffix = Path(path).suffix.lower()
    return {".yaml": "application/yaml", ".yml": "application/yaml", ".json": "application/json"}.get(
        suffix, "application/octet-stream"
    )


def progress_line(path: str, seconds: float, messages: int, size: int, drops: int) -> str:
    return f"record {path}: {seconds:.1f} s, {messages:,} messages, {size / 1e6:.1f} MB, {drops:,} drops"


def subscriptions(rig: str, keys: list[str]) -> list[str]:
    """Key expressions to subscribe: ``graspq/<rig>/**`` unless keys are given; a key that does not
    start with ``graspq/`` is taken under the rig (``tactile/forces``)."""
    if not keys:
        return [f"{PREFIX}/{rig}/**"]
    out = []
    for key in keys:
        full = key if key.startswith(f"{PREFIX}/") else f"{PREFIX}/{rig}/{key.strip('/')}"
        try:
            zenoh.KeyExpr(full)
        except zenoh.ZError:
            raise ValueError(f"KEY: {key!r} is not a zenoh key expression") from None
        out.append(full)
    return out


def record(config: RecordConfig) -> int:
    """Record until SIGINT/SIGTERM (or ``duration``); the file is finished properly either way."""
    svc = Service("recorder", config)
    counters = svc.counters
    path = config.output
    with open(path, "wb") as stream:
        sink = McapSink(stream, config, counters)
        buffer = Buffer(config.buffer_bytes, counters)
        recorder = Recorder(sink, buffer, config)
        recorder.start()
        started = time.monotonic()
        tty = sys.stderr.isatty()

        def show(final: bool = False) -> None:
            line = progress_line(path, time.monotonic() - started, sink.messages, stream.tell(), counters.dropped())
            end = "\n" if final or not tty else ""
            print(("\r" if tty else "") + line, end=end, file=sys.stderr, flush=True)

        try:
            with svc:
                svc.add_status("recording", lambda: {"file": path, "bytes": stream.tell(), **sink.counts()})

                def on_sample(sample: zenoh.Sample) -> None:
                    if sample.kind == zenoh.SampleKind.PUT:
                        buffer.put(time.time_ns(), str(sample.key_expr), sample.payload.to_bytes())

                for key in config.keys:
                    svc.subscribe(key, on_sample, name="record", max_bytes=MAX_SAMPLE, inbox=RECORD_INBOX)
                svc.set_state("running", f"recording {', '.join(config.keys)} to {path}")
                while not svc.wait(config.progress):
                    show()
                    if not recorder.alive:
                        break
                    if config.duration is not None and time.monotonic() - started >= config.duration:
                        break
        finally:
            recorder.stop()
            duration = time.monotonic() - started
            summary = {
                "messages": str(sink.messages),
                "duration_s": f"{duration:.3f}",
                "dropped": json.dumps(counters.snapshot()["dropped"]),
                "buffer_peak_bytes": str(buffer.peak_bytes),
            }
            if recorder.error is None:
                sink.finish(summary)
            show(final=True)
    return 1 if recorder.error is not None else 0


def build(args: argparse.Namespace) -> RecordConfig:
    base = common_config(args)
    output = args.output or f"graspq-{base['rig']}-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}.mcap"
    if Path(output).exists() and not args.overwrite:
        raise ValueError(f"-o: {output} exists (pass --overwrite to replace it)")
    parent = Path(output).resolve().parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise ValueError(f"-o: cannot write to {parent}")
    for flag, value, low in (
        ("--duration", args.duration, 0.0),
        ("--flush", args.flush, 0.05),
        ("--progress", args.progress, 0.05),
    ):
        if value is not None and not value > low:
            raise ValueError(f"{flag}: {value!r} must be more than {low:g} s")
    for path in args.attach:
        if not Path(path).is_file() or not os.access(path, os.R_OK):
            raise ValueError(f"--attach: cannot read {path}")
    if args.buffer_mb <= 0 or args.chunk_kb <= 0:
        raise ValueError("--buffer-mb and --chunk-kb must be positive")
    return RecordConfig(
        **base,
        output=output,
        keys=subscriptions(base["rig"], args.keys),
        overwrite=args.overwrite,
        duration=args.duration,
        buffer_bytes=int(args.buffer_mb * 1024 * 1024),
        chunk_size=int(args.chunk_kb * 1024),
        flush=args.flush,
        progress=args.progress,
        attach=list(args.attach),
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="graspq record",
        description="Record graspq streams to MCAP: one channel per key, JSON messages with a JSON Schema "
        "(docs/schemas), log_time = receive time, publish_time = stamp, sequence = seq. "
        "SIGINT or SIGTERM finishes the file.",
    )
    p.add_argument(
        "keys",
        nargs="*",
        metavar="KEY",
        help="keys or key expressions (default graspq/<rig>/**); "
        "one without the graspq/ prefix is under the rig, e.g. tactile/forces",
    )
    p.add_argument("-o", "--output", help="the MCAP file (default graspq-<rig>-<UTC time>.mcap)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    p.add_argument(
        "--attach",
        action="append",
        default=[],
        metavar="FILE",
        help="store FILE in the recording (repeatable), e.g. the quality service's YAML that graspq rescore reads",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S s (default: until Ctrl-C)")
    p.add_argument("--buffer-mb", type=float, default=64.0, help="memory for samples not yet written (default 64)")
    p.add_argument("--chunk-kb", type=float, default=1024.0, help="MCAP chunk size before compression (default 1024)")
    p.add_argument(
        "--flush",
        type=float,
        default=1.0,
        metavar="S",
        help="end a chunk at least every S s: what a killed recorder can lose (default 1)",
    )
    p.add_argument("--progress", type=float, default=1.0, metavar="S", help="s between progress lines (default 1)")
    add_common_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    from common.service import run

    config = parse_or_exit(parser(), build, argv)
    return run(record, config)


if __name__ == "__main__":
    sys.exit(main())
