"""A bounded, thread-safe ring of published metrics, answering ``latest`` and ``history`` queries."""

from __future__ import annotations

import threading
from collections import deque
from typing import Any


class MetricsRing:
    def __init__(self, size: int) -> None:
        self._items: deque[dict[str, Any]] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, metrics: dict[str, Any]) -> None:
        with self._lock:
            self._items.append(metrics)

    def latest(self) -> dict[str, Any] | None:
        with self._lock:
            return self._items[-1] if self._items else None

    def history(self, n: int, since: float | None = None) -> list[dict[str, Any]]:
        """The newest ``n`` metrics (oldest first), only those with ``stamp > since`` if given."""
        with self._lock:
            items = list(self._items)
        if since is not None:
            items = [m for m in items if m["stamp"] > since]
        return items[-n:] if n > 0 else []

    def __len__(self) -> int:
        return len(self._items)


def parse_history_parameters(text: str, cap: int) -> tuple[int, float | None]:
    """``n=..;since=..`` -> (n, since); ValueError names the bad parameter."""
    n, since = min(100, cap), None
    for part in filter(None, text.replace("&", ";").split(";")):
        name, _, value = part.partition("=")
        if name == "n":
            try:
                n = int(value)
            except ValueError:
                raise ValueError(f"n: expected an integer, got {value!r}") from None
            if n < 1:
                raise ValueError(f"n: expected an integer >= 1, got {n}")
            n = min(n, cap)
        elif name == "since":
            try:
                since = float(value)
            except ValueError:
                raise ValueError(f"since: expected a stamp in seconds, got {value!r}") from None
        else:
            raise ValueError(f"{name}: unknown parameter (expected n and since)")
    return n, since
