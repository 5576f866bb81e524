"""Stream synchronisation: per-stream buffers sampled at another stream's stamp.

Policy (docs/quality.md): every force sample is evaluated. Joints and pose are interpolated at the
force stamp when the stamp falls between two of their samples, or the newest sample is held when the
force is newer (the usual case: forces arrive at 1 kHz). A set exists only when each stream's sample
is within ``max_age`` of the force stamp. ROS's approximate-time policy would use each pose once and
so emit at most 120 sets a second, dropping most force samples.

Stamps are bounded against the receiver's clock (:class:`StampBounds`), so one sample from a wrong
clock cannot hold a stream; a run of samples older than a stream's newest (:class:`LateRun`) is the
sender's clock stepped back, and the stream starts again from them.
"""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass

import numpy as np

from common.geometry import slerp

#: samples in a row older than their stream's newest that mean the sender's clock stepped back
#: (reordering in the network delays one sample, not ten; ten forces are 10 ms, ten poses 83 ms)
STEP_RUN = 10


@dataclass(frozen=True)
class StampBounds:
    """How far a stamp may be from the receiver's clock: ``max_future`` s ahead (clock offset
    between machines), ``max_past`` s behind (offset plus the network's and the queue's delay)."""

    max_future: float = 0.5
    max_past: float = 30.0

    def check(self, stamp: float, now: float) -> str | None:
        """``"future"``, ``"past"``, or None when ``stamp`` is within bounds of ``now``."""
        if stamp - now > self.max_future:
            return "future"
        if now - stamp > self.max_past:
            return "past"
        return None


class LateRun:
    """Counts samples in a row that were older than their stream's newest; ``late()`` says when
    the run is long enough to mean a clock step (then the caller resets the stream)."""

    def __init__(self, limit: int = STEP_RUN) -> None:
        self.limit = limit
        self.count = 0

    def late(self) -> bool:
        self.count += 1
        if self.count >= self.limit:
            self.count = 0
            return True
        return False

    def ok(self) -> None:
        self.count = 0


@dataclass(frozen=True)
class Sampled:
    """A stream's value at a requested stamp: ``value``, and ``age`` (s) of the data it came from."""

    value: np.ndarray
    age: float
    interpolated: bool
    seqs: tuple[int, int] = (-1, -1)  # the seq of the samples it came from (the same twice when held)


class StreamBuffer:
    """Time-ordered samples of one stream, with duplicates and late arrivals handled.

    ``add`` returns ``"ok"``, ``"reordered"`` (late but inserted in order), ``"duplicate"`` or
    ``"too_old"`` (older than everything kept); the caller counts the last two as drops.
    """

    def __init__(self, name: str, maxlen: int = 512) -> None:
        self.name = name
        self.maxlen = maxlen
        self._stamps: list[float] = []
        self._seqs: list[int] = []
        self._values: list[np.ndarray] = []
        self._lock = threading.Lock()

    def add(self, stamp: float, seq: int, value: np.ndarray) -> str:
        with self._lock:
            stamps = self._stamps
            if not stamps or stamp > stamps[-1]:
                stamps.append(stamp)
                self._seqs.append(seq)
                self._values.append(value)
                outcome = "ok"
            else:
                i = bisect.bisect_left(stamps, stamp)
                if i < len(stamps) and stamps[i] == stamp:
                    return "duplicate"
                if i == 0 and len(stamps) >= self.maxlen:
                    return "too_old"
                stamps.insert(i, stamp)
                self._seqs.insert(i, seq)
                self._values.insert(i, value)
                outcome = "reordered"
            if len(stamps) > self.maxlen:
                del stamps[0], self._seqs[0], self._values[0]
            return outcome

    def clear(self) -> None:
        """Forget every sample (the sender's clock stepped back: the old stamps mean nothing now)."""
        with self._lock:
            self._stamps.clear()
            self._seqs.clear()
            self._values.clear()

    def newest_stamp(self) -> float | None:
        with self._lock:
            return self._stamps[-1] if self._stamps else None

    def __len__(self) -> int:
        return len(self._stamps)

    def _bracket(self, stamp: float) -> tuple[int, int] | None:
        """Indices (i0, i1) around ``stamp``; (n-1, n-1) when newer than all; None when empty/older."""
        stamps = self._stamps
        if not stamps or stamp < stamps[0]:
            return None
        i = bisect.bisect_left(stamps, stamp)
        if i == len(stamps):
            return i - 1, i - 1
        if stamps[i] == stamp:
            return i, i
        return i - 1, i

    def sample(self, stamp: float, max_age: float) -> Sampled | None:
        """The value at ``stamp`` (None when no data within ``max_age`` of it)."""
        with self._lock:
            bracket = self._bracket(stamp)
            if bracket is None:
                return None
            i0, i1 = bracket
            t0, t1 = self._stamps[i0], self._stamps[i1]
            v0, v1 = self._values[i0], self._values[i1]
            seqs = (self._seqs[i0], self._seqs[i1])
        if i0 == i1:
            age = stamp - t0
            return Sampled(v0, age, False, seqs) if age <= max_age else None
        age = max(stamp - t0, t1 - stamp)
        if age > max_age:
            return None
        return Sampled(self.interpolate(v0, v1, (stamp - t0) / (t1 - t0)), age, True, seqs)

    def interpolate(self, v0: np.ndarray, v1: np.ndarray, s: float) -> np.ndarray:
        """Linear interpolation, s in [0, 1]."""
        return v0 + s * (v1 - v0)


class PoseBuffer(StreamBuffer):
    """Poses stored as [x, y, z, qw, qx, qy, qz]; position lerp, orientation slerp."""

    def interpolate(self, v0: np.ndarray, v1: np.ndarray, s: float) -> np.ndarray:
        position = v0[:3] + s * (v1[:3] - v0[:3])
        return np.concatenate([position, slerp(v0[3:], v1[3:], s)])
