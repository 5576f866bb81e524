"""A small Python client for scripts: latest metrics, history, remote evaluate, live subscription."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import zenoh

from common.errors import LinkError
from common.keys import ALIVE_ANY_RIG, Keys
from common.lifecycle import Closeable
from common.messages import ENCODING, MessageError, Metrics, decode_payload, pack
from common.session import ZenohOptions, open_session, resolve
from common.settings import rig_name


class QueryError(LinkError):
    """A query got an error reply, or no reply in time."""


def decode_reply(payload: zenoh.ZBytes, encoding: zenoh.Encoding | None) -> Any:
    """A reply payload as Python data: msgpack or JSON by its encoding, else msgpack if it is, else text."""
    raw = payload.to_bytes()
    kind = str(encoding) if encoding is not None else ""
    if kind.startswith((ENCODING, "application/json")):
        return decode_payload(raw, kind)[0]
    try:
        return decode_payload(raw, ENCODING)[0]
    except MessageError:
        return raw.decode(errors="replace")


def get(session: zenoh.Session, selector: str, payload: Any = None, timeout: float = 5.0) -> list[Any]:
    """Every reply to a get, decoded; an error reply raises QueryError with its reason."""
    kwargs: dict[str, Any] = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = pack(payload)
        kwargs["encoding"] = zenoh.Encoding(ENCODING)
    out = []
    for reply in session.get(selector, **kwargs):
        if reply.ok is not None:
            out.append(decode_reply(reply.ok.payload, reply.ok.encoding))
        else:
            # an error's payload is whatever the replier sent (text, msgpack, bytes): never a crash here
            reason = decode_reply(reply.err.payload, reply.err.encoding) if reply.err is not None else "error"
            raise QueryError(f"{selector}: {reason}")
    return out


def rigs_alive(session: zenoh.Session, timeout: float = 1.0) -> dict[str, list[str]]:
    """Every rig with a service up on this network: rig -> its services (liveliness tokens)."""
    out: dict[str, list[str]] = {}
    for reply in session.liveliness().get(ALIVE_ANY_RIG, timeout=timeout):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 4:
                out.setdefault(parts[1], []).append(parts[3])
    return {rig: sorted(names) for rig, names in sorted(out.items())}


def rig_hint(session: zenoh.Session, rig: str, timeout: float = 1.0) -> str:
    """A phrase for a "no reply" message: which other rigs are up (the ``default``/``sim`` trap)."""
    try:
        others = [r for r in rigs_alive(session, timeout) if r != rig]
    except zenoh.ZError:
        return ""
    if not others:
        return ""
    return f"; rig {rig!r} has no services up, rigs that do: {', '.join(others)} (give --rig or GRASPQ_RIG)"


class Client(Closeable):
    """``with Client(rig="default", connect=["tcp/host:7447"]) as c: c.latest()``.

    Settings resolve as for every graspq command: an argument, then the environment
    (``GRASPQ_RIG``, ``GRASPQ_CONNECT``, ``GRASPQ_MODE``, ``GRASPQ_ZENOH_CONFIG``), then the Zenoh
    config file, then the defaults (rig ``default``, ``tcp/127.0.0.1:7447``). ``options``, when
    given, are used as they are (already resolved). A bad setting raises ValueError naming it.
    """

    def __init__(
        self,
        rig: str | None = None,
        connect: list[str] | None = None,
        mode: str | None = None,
        zenoh_config: str | None = None,
        *,
        options: ZenohOptions | None = None,
    ) -> None:
        self.keys = Keys(rig_name(rig))
        self.options = options or resolve(mode=mode, connect=connect, config_file=zenoh_config)
        self._session = open_session(self.options)
        self._subscribers: list[zenoh.Subscriber[Any]] = []

    @property
    def session(self) -> zenoh.Session:
        """The client's Zenoh session, for keys the methods below do not cover."""
        return self._session

    def _one(self, selector: str, payload: Any = None, timeout: float = 5.0) -> Any:
        replies = get(self._session, selector, payload, timeout)
        if not replies:
            raise QueryError(f"{selector}: no reply within {timeout} s (is the service up and not flooded?)")
        return replies[0]

    def latest(self, timeout: float = 5.0) -> dict[str, Any]:
        """The newest metrics."""
        return dict(self._one(self.keys.of("quality", "latest"), timeout=timeout))

    def history(self, n: int = 100, since: float | None = None, timeout: float = 5.0) -> list[dict[str, Any]]:
        """Up to ``n`` recent metrics, oldest first, newer than ``since`` (a stamp) if given."""
        params = f"n={n}" + (f";since={since!r}" if since is not None else "")
        return list(self._one(f"{self.keys.of('quality', 'history')}?{params}", timeout=timeout)["metrics"])

    def evaluate(self, grasp: dict[str, Any], timeout: float = 10.0) -> dict[str, Any]:
        """Score a grasp description remotely (the ``evaluate`` contract)."""
        return dict(self._one(self.keys.of("quality", "evaluate"), grasp, timeout))

    def evaluate_batch(self, grasps: list[dict[str, Any]], per_query: int = 100, timeout: float = 30.0) -> list[Any]:
        """Score many grasp descriptions remotely, ``per_query`` to a query (each query must fit the
        service's ``max_request`` bytes, 64 KiB by default: about 200 three-contact grasps). One
        result per grasp in order: the ``evaluate`` output, or ``{"error": ...}`` for a bad one."""
        if not 1 <= per_query <= 256:
            raise ValueError(f"per_query: {per_query} must be 1-256 (the service takes at most 256 a query)")
        out: list[Any] = []
        key = self.keys.of("quality", "evaluate")
        for start in range(0, len(grasps), per_query):
            out += list(self._one(key, {"grasps": grasps[start : start + per_query]}, timeout)["results"])
        return out

    def params(self, timeout: float = 5.0, **changes: Any) -> dict[str, Any]:
        """Read the quality parameters; keyword arguments change them (``mu=0.4``)."""
        return dict(self._one(self.keys.of("quality", "params"), changes or None, timeout))

    def status(self, service: str, timeout: float = 5.0) -> dict[str, Any]:
        return dict(self._one(self.keys.status(service), timeout=timeout))

    def statuses(self, timeout: float = 2.0) -> list[dict[str, Any]]:
        """The status of every service of the rig that answers within ``timeout``.

        Each service with a liveliness token is asked by its exact key: a secured router refuses
        wildcard queries (docs/security.md). Without any token, the wildcard is tried."""
        try:
            names = self.alive(timeout)
        except zenoh.ZError:
            names = []
        keys = [self.keys.status(name) for name in names] or [self.keys.status("*")]
        out: list[dict[str, Any]] = []
        for key in keys:
            with contextlib.suppress(QueryError):
                out += [dict(r) for r in get(self._session, key, timeout=timeout) if isinstance(r, dict)]
        return out

    def alive(self, timeout: float = 2.0) -> list[str]:
        """Names of the services whose liveliness token is up."""
        replies = self._session.liveliness().get(self.keys.alive_all, timeout=timeout)
        return sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None)

    def hint(self, timeout: float = 1.0) -> str:
        """Which other rigs have services up, when this one has none (empty otherwise)."""
        return rig_hint(self._session, self.keys.rig, timeout)

    def subscribe(self, callback: Callable[[dict[str, Any]], None]) -> zenoh.Subscriber[Any]:
        """Call ``callback(metrics)`` for every published metrics message (malformed ones skipped)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = Metrics.decode(sample.payload.to_bytes())
            except MessageError:
                return
            callback(msg.to_map())

        sub = self._session.declare_subscriber(self.keys.metrics, on_sample)
        self._subscribers.append(sub)
        return sub

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
        self._session.close()
