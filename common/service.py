"""The service runner: logging, signals, the Zenoh session, status queryable and liveliness token."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from common.keys import Keys
from common.lifecycle import STOP_SIGNALS, Closeable, Drops, Signals
from common.messages import ENCODING, VERSION, Message, pack
from common.session import ZenohOptions, add_zenoh_args, has_udp_link, open_session, zenoh_options
from common.settings import rig_name

log = logging.getLogger(__name__)

#: bytes accepted on a subscriber or queryable unless it says otherwise (the largest graspq
#: message, a metrics map with 16 contacts, is a few KiB)
DEFAULT_MAX_BYTES = 64 * 1024
#: inputs a subscriber or queryable holds while its thread is busy (``Service.serve``); beyond
#: that the oldest is dropped (a dropped query ends at once without a reply)
INBOX = 256


@dataclass
class ServiceConfig:
    """Fields every service shares; each service's config extends this."""

    rig: str = "default"
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    log_level: str = "INFO"
    # Set by tests (or an embedding program) to stop a service run in a thread.
    stop: threading.Event | None = field(default=None, repr=False, compare=False)


class Counters:
    """Thread-safe counters: ``received``, ``published`` and ``dropped`` by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._drops = Drops(log)

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def drop(self, reason: str, detail: str = "", logger: logging.Logger | None = None, n: int = 1) -> None:
        """Count ``n`` dropped inputs; log at most once a second per reason (one line per burst)."""
        self._drops.drop(reason, detail, n, logger)

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts[name]

    def dropped(self, reason: str | None = None) -> int:
        return self._drops.total() if reason is None else self._drops[reason]

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = dict(self._counts)
        out.setdefault("received", 0)
        out.setdefault("published", 0)
        out["dropped"] = self._drops.snapshot()
        return out


class Service(Closeable):
    """One running graspq service: a context manager owning its Zenoh session.

    On enter it opens the session (retrying until the router answers), declares the liveliness
    token ``graspq/<rig>/@alive/<name>`` and the queryable ``graspq/<rig>/<name>/status``.
    On exit it undeclares them and closes the session; closing is idempotent.
    """

    def __init__(self, name: str, config: ServiceConfig) -> None:
        self.name = name
        self.config = config
        self.keys = Keys(config.rig)
        self.stop = config.stop if config.stop is not None else threading.Event()
        self.counters = Counters()
        self.log = logging.getLogger(f"graspq.{name}")
        self._state = "starting"
        self._detail = ""
        self._detail_logged = -1e9  # monotonic time the state was last logged
        self._device: dict[str, Any] = {}
        self._extra: dict[str, Callable[[], Any]] = {}
        self._started = time.monotonic()
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._session: zenoh.Session | None = None
        self._signals: Signals | None = None

    # lifecycle -------------------------------------------------------------------------
    def __enter__(self) -> Service:
        self._install_signal_handlers()
        try:
            self._session = open_session(self.config.zenoh, stop=self.stop, retry=True)
        except BaseException:  # no ``with`` exit follows a failed enter: put the handlers back here
            self._restore_signal_handlers()
            raise
        session = self._session
        self._declared.append(session.liveliness().declare_token(self.keys.alive(self.name)))
        self.serve(
            session.declare_queryable(self.keys.status(self.name), zenoh.handlers.RingChannel(INBOX)),
            "status",
            self._answer_status,
        )
        self.log.info(
            "%s up on rig %r (zenoh %s, %s)",
            self.name,
            self.config.rig,
            self.config.zenoh.mode,
            ", ".join(self.config.zenoh.endpoints()) or "no endpoints",
        )
        return self

    def close(self) -> None:
        self.stop.set()
        declared, self._declared = self._declared, []
        for entity in reversed(declared):
            # RuntimeError ("Already borrowed"): a callback still running on a Zenoh thread is
            # using this publisher; closing the session below undeclares it all the same
            with contextlib.suppress(zenoh.ZError, RuntimeError):
                entity.undeclare()
        session, self._session = self._session, None
        if session is not None:
            session.close()
            self.log.info("%s stopped", self.name)
        self._restore_signal_handlers()

    def _install_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def stopping(signum: int) -> None:
            self.log.info("%s: %s, stopping", self.name, signal.Signals(signum).name)
            self.stop.set()

        self._signals = Signals(STOP_SIGNALS, stopping)

    def _restore_signal_handlers(self) -> None:
        signals, self._signals = self._signals, None
        if signals is not None:
            signals.close()

    # zenoh ----------------------------------------------------------------------------
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError(f"{self.name}: the service is not open")
        return self._session

    def declare(self, entity: Any) -> Any:
        """Keep a declared subscriber/queryable alive until close."""
        self._declared.append(entity)
        return entity

    def serve(self, entity: Any, name: str, handle: Callable[[Any], None]) -> Any:
        """Declare ``entity`` (a subscriber or queryable with a ``RingChannel`` handler) and run
        ``handle`` on each of its inputs, in order, on a thread of its own until it is undeclared.

        Not a Python callback: zenoh-python runs one on a thread of its own behind a bounded FIFO,
        and when the callback falls behind, the full FIFO blocks Zenoh's receive task and with it
        every key of the session (a flood of evaluate queries stopped the quality service's
        metrics; docs/performance.md). A ring never blocks the receive task: when ``handle``
        falls behind by ``INBOX`` inputs, the oldest is dropped."""
        inputs = entity.handler

        def run() -> None:
            while True:
                try:
                    item = inputs.recv()  # the GIL is released while it waits
                except zenoh.ZError:  # undeclared, or the session closed
                    return
                handle(item)
                del item  # a query is answered for good when its last reference goes

        threading.Thread(target=run, name=f"{self.name}-{name}", daemon=True).start()
        return self.declare(entity)

    def publisher(self, key: str, *, drop: bool = False, stream: bool | None = None) -> zenoh.Publisher:
        """A msgpack publisher; ``drop`` lets a congested stream lose its oldest samples. Express:
        each sample is sent at once rather than batched (the streams are small and latency-bound;
        docs/performance.md). ``stream`` (default: ``drop``) marks a high-rate stream, sent best
        effort, so on the UDP link, with ``--streams udp``."""
        congestion = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
        best_effort = (drop if stream is None else stream) and self.config.zenoh.streams == "udp"
        reliability = zenoh.Reliability.BEST_EFFORT if best_effort else zenoh.Reliability.RELIABLE
        encoding = zenoh.Encoding(ENCODING)
        pub = self.session.declare_publisher(
            key, encoding=encoding, congestion_control=congestion, express=True, reliability=reliability
        )
        return self.declare(pub)

    def subscribe(
        self,
        key: str,
        handler: Callable[[zenoh.Sample], None],
        *,
        name: str,
        max_bytes: int = DEFAULT_MAX_BYTES,
        inbox: int = INBOX,
    ) -> zenoh.Subscriber:
        """A subscriber whose handler can neither be flooded with a huge payload nor raise, nor
        stall the session when it falls behind (``serve``; ``inbox``: the samples it may hold).

        A payload over ``max_bytes`` is dropped as ``oversized_<name>`` before ``handler`` sees
        it; any exception from ``handler`` is counted as ``callback_error_<name>`` and logged
        (at most once a second), so nothing a client sends ends or silences the service.
        """

        def guarded(sample: zenoh.Sample) -> None:
            try:
                size = len(sample.payload)
                if size > max_bytes:
                    self.counters.drop(f"oversized_{name}", f"{size} bytes on {key} (limit {max_bytes})", self.log)
                    return
                handler(sample)
            except Exception as exc:  # a callback that raises is a bad input, never a dead service
                self.counters.drop(f"callback_error_{name}", f"{type(exc).__name__}: {exc}"[:200], self.log)

        return self.serve(self.session.declare_subscriber(key, zenoh.handlers.RingChannel(inbox)), name, guarded)

    def queryable(
        self,
        key: str,
        handler: Callable[[zenoh.Query], None],
        *,
        name: str,
        max_bytes: int = DEFAULT_MAX_BYTES,
    ) -> zenoh.Queryable:
        """A queryable that always answers: an oversized payload or an exception in ``handler``
        gets an error reply (counted as ``oversized_<name>`` / ``callback_error_<name>``); a
        handler that falls behind delays only its own queries (``serve``)."""

        def guarded(query: zenoh.Query) -> None:
            try:
                size = len(query.payload) if query.payload is not None else 0
                if size > max_bytes:
                    self.counters.drop(f"oversized_{name}", f"{size} bytes on {key} (limit {max_bytes})", self.log)
                    query.reply_err(f"payload: {size} bytes is over the {max_bytes}-byte limit of {key}")
                    return
                handler(query)
            except Exception as exc:  # the asker gets a reason, the service keeps running
                self.counters.drop(f"callback_error_{name}", f"{type(exc).__name__}: {exc}"[:200], self.log)
                with contextlib.suppress(Exception):
                    query.reply_err(f"{key}: internal error ({type(exc).__name__}); see the service log")

        return self.serve(self.session.declare_queryable(key, zenoh.handlers.RingChannel(INBOX)), name, guarded)

    def publish(self, pub: zenoh.Publisher, msg: Message | dict[str, Any]) -> None:
        pub.put(msg.encode() if isinstance(msg, Message) else pack(msg))
        self.counters.inc("published")

    def connected(self) -> bool:
        """True while a client sees a router (peers and routers are always connected)."""
        if self.config.zenoh.mode != "client":
            return True
        try:
            return bool(list(self.session.info.routers_zid()))
        except (zenoh.ZError, RuntimeError):
            return False

    def wait(self, timeout: float) -> bool:
        """Sleep up to ``timeout`` s; True when a stop was requested."""
        return self.stop.wait(timeout)

    # status ---------------------------------------------------------------------------
    def set_state(self, state: str, detail: str = "") -> None:
        """Set the state reported by status; logged when it changes, and when only its detail
        changes at most once a second (a stale stream's age changes with every sample)."""
        now = time.monotonic()
        with self._lock:
            changed = state != self._state or (detail != self._detail and now - self._detail_logged >= 1.0)
            self._state, self._detail = state, detail
            if changed:
                self._detail_logged = now
        if changed:
            level = logging.WARNING if state in ("degraded", "error") else logging.INFO
            self.log.log(level, "state %s%s", state, f": {detail}" if detail else "")

    @property
    def state(self) -> str:
        return self._state

    def set_device(self, **info: Any) -> None:
        with self._lock:
            self._device.update(info)

    def add_status(self, name: str, provider: Callable[[], Any]) -> None:
        """Add a field computed at query time to the status reply."""
        with self._lock:  # a status query may be iterating the fields on another thread
            self._extra[name] = provider

    def status(self) -> dict[str, Any]:
        with self._lock:  # a field may be added on another thread while this reads them
            providers = list(self._extra.items())
        # the service's own fields before the state: a field shown only in a state (the tactile
        # sign check, while degraded) then never comes with the state before it
        extra = {name: provider() for name, provider in providers}
        with self._lock:
            out: dict[str, Any] = {
                "v": VERSION,
                "service": self.name,
                "rig": self.config.rig,
                "state": self._state,
                "detail": self._detail,
                "uptime": time.monotonic() - self._started,
                "pid": os.getpid(),
                "stamp": time.time(),
                "device": dict(self._device),
            }
        out["counters"] = self.counters.snapshot()
        if self.config.zenoh.streams == "udp" and self._session is not None:
            # where the streams travel now: "udp", or "tcp" when the UDP link did not open (or was lost)
            out["stream_link"] = "udp" if has_udp_link(self._session) else "tcp"
        out.update(extra)
        return out

    def _answer_status(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.status(self.name), pack(self.status()), encoding=zenoh.Encoding(ENCODING))
        except Exception as exc:  # a status reply must never take the service down
            self.log.warning("status query failed: %s", exc)


# command-line plumbing ------------------------------------------------------------------
def add_common_args(parser: argparse.ArgumentParser) -> None:
    """``--rig``, ``--log-level`` and the Zenoh flags."""
    parser.add_argument("--rig", help="rig name (GRASPQ_RIG; default default)")
    parser.add_argument("--log-level", default=os.environ.get("GRASPQ_LOG_LEVEL", "INFO"))
    add_zenoh_args(parser)


def common_config(args: argparse.Namespace) -> dict[str, Any]:
    """ServiceConfig fields from parsed flags; ValueError names the bad field."""
    level = str(args.log_level).upper()
    if level not in ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"):
        raise ValueError(f"--log-level: {args.log_level!r} is not a logging level")
    return {"rig": rig_name(args.rig), "zenoh": zenoh_options(args), "log_level": level}


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


C = TypeVar("C", bound=ServiceConfig)


def run(main: Callable[[C], int], config: C) -> int:
    """Run a service's ``main(config)`` as a process: logging, and an exit code for any failure."""
    setup_logging(config.log_level)
    # The services' numpy work is on tiny arrays, where a multi-threaded BLAS only adds latency
    # (the quality core runs about twice as fast on one thread on these 2-core machines).
    from threadpoolctl import threadpool_limits

    try:
        with threadpool_limits(limits=1, user_api="blas"):
            return main(config)
    except KeyboardInterrupt:
        return 0
    except Exception:
        logging.getLogger("graspq").exception("service failed")
        return 1


def parse_or_exit(
    parser: argparse.ArgumentParser,
    build: Callable[[argparse.Namespace], C],
    argv: list[str] | None,
) -> C:
    """Parse flags and build a config; a ValueError becomes one sentence and exit code 2."""
    args = parser.parse_args(argv)
    try:
        return build(args)
    except ValueError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")


def exact_key(query: zenoh.Query, key: str) -> bool:
    """True when ``query`` names ``key`` itself; a wildcard query gets an error reply instead.

    For queries that act on a device (tare, boresight): ``graspq query 'graspq/rig/**'`` must
    not zero the sensors as a side effect.
    """
    if str(query.key_expr) == key:
        return True
    query.reply_err(f"{key} acts on the device: query it by its exact key, not {query.key_expr}")
    return False
