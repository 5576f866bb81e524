"""Quality pipeline under the rig's rates: forces 1 kHz, joints 333 Hz, pose 120 Hz from another process.

Prints the metrics rate, the latency from the force stamp to the metrics' receipt here (so it
includes their delivery through the router) p50/p99, the same to the publication (the metrics'
``age.set``), and the latency of the first and last second (a growing backlog shows as a rising
latency).
Targets (issue 7): metrics at 1 kHz, p50 <= 2 ms, p99 <= 10 ms. ``runs=N`` (default 3) runs it N
times and ends with the spread and how many runs met the targets.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchlib import cpu_seconds

from common.client import Client
from common.messages import Forces
from tests.helpers import Proc, service_status, start_router

DURATION = 10.0
RIG = "bench"


def rss_mib(pid: int) -> float:
    """Resident memory of a process (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    # e.g. queue=1: any top-level setting, to compare; fingers=4: the ring finger in contact too;
    # runs=N: N runs one after the other (default 3: on a shared host one run may sit in a slow mode
    # throughout, with its queue full), then a summary
    overrides = {k: yaml.safe_load(v) for k, v in (a.split("=", 1) for a in sys.argv[1:])}
    runs = overrides.pop("runs", 3)
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        print(f"runs: expected a whole number >= 1, got {runs!r}", file=sys.stderr)
        return 2
    figures = []
    for k in range(runs):
        print(f"== run {k + 1} of {runs}")
        found = run(dict(overrides))
        if found is None:
            return 1
        figures.append(found)
    rates, p50s, p99s = (np.array(column) for column in zip(*figures, strict=True))
    met = int(np.sum((rates >= 990.0) & (p50s <= 2.0) & (p99s <= 10.0)))
    print(
        f"pipeline: {runs} runs: rate {rates.min():.0f}-{rates.max():.0f} Hz (median {np.median(rates):.0f}), "
        f"p50 {p50s.min():.2f}-{p50s.max():.2f} ms (median {np.median(p50s):.2f}), "
        f"p99 {p99s.min():.1f}-{p99s.max():.1f} ms; {met} of {runs} met 1 kHz (>= 990 Hz), p50 <= 2 ms, p99 <= 10 ms"
    )
    return 0


def run(overrides: dict[str, Any]) -> tuple[float, float, float] | None:
    """One run: its figures printed; (metrics rate Hz, latency p50 ms, p99 ms), None without metrics."""
    router, endpoint = start_router()
    with router, tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "quality.yaml"
        settings = {"mu": 0.4, "max_rate": 1000, "contact": {"threshold": 0.2}}
        fingers = str(overrides.pop("fingers", 3))
        settings.update(overrides)
        config.write_text(yaml.safe_dump(settings))
        with Proc(
            "-m",
            "services.quality",
            "--connect",
            endpoint,
            "--rig",
            RIG,
            "--config",
            str(config),
            "--log-level",
            "WARNING",
        ) as quality:
            band_pid = service_status(endpoint, RIG, "quality").get("band", {}).get("pid")
            rss_start = rss_mib(quality.pid)
            cpu_start, wall_start = cpu_seconds(quality.pid), time.monotonic()
            band_start = cpu_seconds(band_pid) if band_pid else 0.0
            samples: list[tuple[float, float, float, float, float]] = []
            lock = threading.Lock()

            blocks: dict[int, float] = {}  # the Monte Carlo blocks seen: seq -> their age when first seen

            def on_metrics(m: dict) -> None:
                with lock:
                    row = (time.time(), m["stamp"], m["compute_time"], m["unit"]["force_closure"], m["age"]["set"])
                    samples.append(row)
                    if "mc" in m:
                        blocks.setdefault(m["mc"]["seq"], m["mc"]["age"])

            raw: list[float] = []

            def on_forces(sample: Any) -> None:
                raw.append(time.time() - Forces.decode(sample.payload.to_bytes()).stamp)

            with Client(RIG, [endpoint]) as client:
                client.subscribe(on_metrics)
                # baseline in the same run: the force samples themselves, straight to this process
                client._session.declare_subscriber(f"graspq/{RIG}/tactile/forces", on_forces)
                stream = ["--connect", endpoint, "--rig", RIG, "--duration", str(DURATION), "--fingers", fingers]
                with Proc("bench/fake_streams.py", *stream) as fake:
                    fake.popen.wait(DURATION + 30)
                time.sleep(0.5)
                status = client.status("quality")
            rss_end = rss_mib(quality.pid)
            cpu_share = (cpu_seconds(quality.pid) - cpu_start) / (time.monotonic() - wall_start)
            band_share, band_rss = 0.0, 0.0
            if band_pid and band_pid == status.get("band", {}).get("pid"):  # the same child throughout
                band_share = (cpu_seconds(band_pid) - band_start) / (time.monotonic() - wall_start)
                band_rss = rss_mib(band_pid)
            quality.stop()
    with lock:
        data = np.array(samples)
    if len(data) == 0:
        print("pipeline: no metrics received")
        return None
    latency = (data[:, 0] - data[:, 1]) * 1e3
    t = data[:, 0] - data[0, 0]
    span = t[-1] - t[0]
    first, last = latency[t < 1.0], latency[t > span - 1.0]
    print(
        f"pipeline: {len(data)} metrics in {span:.1f} s = {len(data) / span:.0f} Hz "
        f"(forces sent at 1000 Hz, {fingers} fingers in contact)"
    )
    print(
        f"pipeline: latency p50 {np.percentile(latency, 50):.2f} ms, p99 {np.percentile(latency, 99):.2f} ms "
        f"(targets 2 / 10 ms); first second p50 {np.median(first):.2f} ms, last second p50 {np.median(last):.2f} ms"
    )
    published = data[:, 4] * 1e3  # the metrics' age.set: force stamp to just before the put
    print(
        f"pipeline: stamp to publish (the metrics' age.set) p50 {np.percentile(published, 50):.2f} ms, "
        f"p99 {np.percentile(published, 99):.2f} ms"
    )
    base = np.asarray(raw) * 1e3
    print(
        f"pipeline: baseline (forces straight to this process) p50 {np.percentile(base, 50):.2f} ms, "
        f"p99 {np.percentile(base, 99):.2f} ms; pipeline / baseline at p50: "
        f"{np.percentile(latency, 50) / np.percentile(base, 50):.1f}x"
    )
    print(
        f"pipeline: compute per set (form set, contacts, both hulls, both cases) "
        f"p50 {np.median(data[:, 2]) * 1e3:.2f} ms; force closure in {100 * data[:, 3].mean():.1f} % of the sets"
    )
    stamps = np.sort(data[:, 1])
    gaps = np.diff(stamps) * 1e3
    missed = np.maximum(np.round(gaps) - 1, 0)  # force samples (1 ms apart) with no metrics
    second = np.minimum((stamps[1:] - stamps[0]).astype(int), int(DURATION) - 1)
    per_second = np.bincount(second, weights=missed, minlength=int(DURATION)).astype(int)
    print(f"pipeline: force samples without metrics, by second of the run: {per_second.tolist()}")
    if blocks:
        ages = np.array(list(blocks.values())) * 1e3
        print(
            f"pipeline: Monte Carlo blocks {len(blocks)} = {len(blocks) / span:.1f} Hz, "
            f"their age when first published p50 {np.median(ages):.0f} ms, max {ages.max():.0f} ms"
        )
    else:
        print("pipeline: no Monte Carlo block (the band is off)")
    print(f"pipeline: quality service memory {rss_start:.0f} MiB at start, {rss_end:.0f} MiB after the run")
    print(f"pipeline: quality service CPU {100 * cpu_share:.0f} % of one core, from the first sample to the end")
    if band_rss:
        print(f"pipeline: its Monte Carlo process CPU {100 * band_share:.0f} % of one core, memory {band_rss:.0f} MiB")
    counters = status["counters"]
    print(
        f"pipeline: forces received {counters.get('received_forces')}, "
        f"coalesced {counters.get('coalesced_forces', 0)}, "
        f"dropped {counters['dropped']}"
    )
    return len(data) / span, float(np.percentile(latency, 50)), float(np.percentile(latency, 99))


if __name__ == "__main__":
    sys.exit(main())
