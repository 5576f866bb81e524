"""Host-side tare of the fingertip sensors: offsets per finger that survive restarts and replugs.

The DAQ's own zero (config byte 255) is lost at every power cycle and tares at whatever load is on
the sensor, so a service restarted with an object in the hand would zero the grasp away. The
service keeps the DAQ un-zeroed and subtracts these offsets (raw counts) itself; on open it tares
only while every sensor reads less than ``threshold`` newtons against the stored offsets, and
otherwise keeps them. The offsets are written to a small JSON state file.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from common.settings import state_dir

log = logging.getLogger("graspq.tactile")

#: samples averaged for a tare (50 ms at 1 kHz): the 15 Hz DAQ filter settles in about that
TARE_SAMPLES = 50
#: fewest samples a tare may use (slow DAQ speeds give fewer in the window)
TARE_MIN_SAMPLES = 5
#: s; the window a tare averages over, and how long an open waits for samples before deciding
TARE_WINDOW = 0.25
STATE_VERSION = 1

Counts = tuple[float, float, float]
Magnitude = Callable[[str, Sequence[float]], float]  # (finger, counts - offsets) -> newtons


def default_state_file(rig: str) -> Path:
    """``tactile-<rig>.json`` in :func:`common.settings.state_dir`."""
    return state_dir() / f"tactile-{rig}.json"


def load_offsets(path: Path | None) -> dict[str, Counts]:
    """Offsets from a state file; an absent file gives none, a broken one is logged and ignored."""
    if path is None or not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        offsets = data["offsets"]
        out: dict[str, Counts] = {}
        for finger, value in offsets.items():
            a, b, c = (float(v) for v in value)
            if not all(math.isfinite(v) for v in (a, b, c)):
                raise ValueError(f"offsets.{finger}: not finite")
            out[str(finger)] = (a, b, c)
        return out
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        log.warning("tactile state file %s is unreadable (%s): starting without stored offsets", path, exc)
        return {}


def save_offsets(path: Path | None, offsets: Mapping[str, Counts]) -> None:
    """Write the offsets atomically (a crash leaves the old file or the new one, never half)."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"v": STATE_VERSION, "saved": time.time(), "offsets": {k: list(v) for k, v in sorted(offsets.items())}}
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class HostTare:
    """Recent raw counts per finger, the open decision per port, and the tare query.

    ``apply(offsets)`` hands new offsets to the driver; ``magnitude`` turns a finger's tared counts
    into newtons (its scale). Thread-safe: ``on_connect`` comes from the driver's reader threads.
    """

    def __init__(
        self,
        *,
        threshold: float,
        zero_on_open: bool,
        path: Path | None,
        apply: Callable[[Mapping[str, Counts]], None],
        magnitude: Magnitude,
        window: float = TARE_WINDOW,
    ) -> None:
        self.threshold = threshold
        self.window = window
        self.zero_on_open = zero_on_open
        self.path = path
        self._apply = apply
        self._magnitude = magnitude
        self._lock = threading.Lock()
        self.offsets: dict[str, Counts] = load_offsets(path)
        self._apply(self.offsets)
        self.stored = bool(self.offsets)
        self._recent: dict[str, collections.deque[tuple[float, tuple[int, int, int]]]] = {}
        self._pending: dict[int, float] = {}  # port -> time.time() it connected
        self.last: dict[str, Any] = {"state": "stored" if self.stored else "none"}
        if self.stored:
            log.info("tare: %d stored offset(s) from %s", len(self.offsets), path)

    # ---------------------------------------------------------------- events

    def on_connect(self, port: int) -> None:
        """A port (re)opened: decide about taring once its first samples are in."""
        with self._lock:
            self._pending[port] = time.time()

    def add(self, port: int, stamp: float, raw: Mapping[str, tuple[int, int, int]]) -> bool:
        """Keep a sample's raw counts; False while its port's open decision is pending (do not
        publish: its forces may still change by the tare)."""
        with self._lock:
            for finger, counts in raw.items():
                ring = self._recent.setdefault(finger, collections.deque(maxlen=TARE_SAMPLES))
                ring.append((stamp, counts))
            since = self._pending.get(port)
            if since is None:
                return True
            fingers = list(raw)
            ready = all(len(self._window(f, since)) >= TARE_SAMPLES for f in fingers)
            if not ready and stamp - since < self.window:
                return False
            del self._pending[port]
        self._decide(port, since, fingers)
        return True

    def _window(self, finger: str, since: float = 0.0) -> list[tuple[int, int, int]]:
        ring = self._recent.get(finger, ())
        newest = ring[-1][0] if ring else 0.0
        return [c for t, c in ring if t >= since and newest - t <= self.window]

    def _means(self, fingers: Iterable[str], since: float = 0.0) -> dict[str, Counts]:
        out: dict[str, Counts] = {}
        for finger in fingers:
            window = self._window(finger, since)
            if len(window) >= TARE_MIN_SAMPLES:
                n = len(window)
                out[finger] = (
                    sum(c[0] for c in window) / n,
                    sum(c[1] for c in window) / n,
                    sum(c[2] for c in window) / n,
                )
        return out

    def loads(self, means: Mapping[str, Counts]) -> dict[str, float]:
        """|force| (N) each finger reads against the current offsets."""
        out = {}
        for finger, mean in means.items():
            off = self.offsets.get(finger, (0.0, 0.0, 0.0))
            out[finger] = self._magnitude(finger, [m - o for m, o in zip(mean, off, strict=True)])
        return out

    def _decide(self, port: int, since: float, fingers: list[str]) -> None:
        if not self.zero_on_open:
            self.last = {"state": "stored" if self.stored else "none", "port": port, "reason": "zero_on_open is off"}
            return
        with self._lock:
            means = self._means(fingers, since)
        if not means:
            self.last = {"state": "kept", "port": port, "reason": "no samples to tare with"}
            log.warning("port %d: no samples to tare with on open; offsets kept", port)
            return
        loads = self.loads(means)
        loaded = {f: v for f, v in loads.items() if v > self.threshold}
        if loaded:
            worst = max(loaded, key=lambda f: loaded[f])
            kept = "kept the stored offsets" if self.stored else "no stored offsets: forces are untared"
            reason = (
                f"{worst} reads {loaded[worst]:.2f} N on open (over tare_threshold {self.threshold} N);"
                f" not tared, {kept}. Unload the fingers and query tactile/zero to tare."
            )
            log.warning("port %d: %s", port, reason)
            self.last = {"state": "kept" if self.stored else "untared", "port": port, "reason": reason,
                         "loads": {f: round(v, 3) for f, v in loads.items()}}  # fmt: skip
            return
        self._set(means)
        self.last = {"state": "tared", "port": port, "fingers": sorted(means), "stamp": time.time()}
        log.info("port %d: tared on open (%s)", port, ", ".join(sorted(means)))

    # ---------------------------------------------------------------- the zero query

    def zero(self) -> list[str]:
        """Tare every finger that has recent samples; returns their names (empty: nothing to tare)."""
        with self._lock:
            means = self._means(list(self._recent))
        if means:
            self._set(means)
            self.last = {"state": "tared", "fingers": sorted(means), "stamp": time.time(), "reason": "query"}
        return sorted(means)

    def clear(self) -> None:
        """Remove every offset (raw counts from now on) and store that."""
        with self._lock:
            self.offsets = {}
        self._apply({})
        self._save()
        self.last = {"state": "cleared", "stamp": time.time()}

    def _set(self, means: Mapping[str, Counts]) -> None:
        with self._lock:
            self.offsets = {**self.offsets, **means}
            offsets = dict(self.offsets)
        self._apply(offsets)
        self.stored = True
        self._save()

    def _save(self) -> None:
        try:
            save_offsets(self.path, self.offsets)
        except OSError as exc:  # a read-only home must not stop the forces
            log.warning("cannot write the tactile state file %s (%s): offsets kept in memory only", self.path, exc)

    def status(self) -> dict[str, Any]:
        return {
            **self.last,
            "threshold": self.threshold,
            "state_file": str(self.path) if self.path else None,
            "offsets": {f: [round(v, 1) for v in c] for f, c in sorted(self.offsets.items())},
        }
