"""Record a fake full-rate rig with ``graspq record`` for ``RECORD_S`` s (default 60; 600 for the
issue's ten minutes): 1 kHz forces, 333 Hz joints, 125 Hz pose (bench/fake_streams.py) and
100 Hz metrics with three contacts, through a router on loopback.

Prints messages/s written, drops (in the recorder and lost on the way), file size, and the
recorder's resident memory over the run (peak, and the last quarter against the first, to show
whether it grows).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh
from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.messages import ENCODING, pack
from tests.helpers import Proc, client, query_map, start_router, wait_for

RIG = "benchrec"
RECORD_S = float(os.environ.get("RECORD_S", "60"))
METRICS_HZ = 100.0


def metrics(stamp: float, seq: int) -> dict:
    contact = {"position": [0.01, -0.02, 0.03], "force": [0.5, -1.2, 2.0], "angle": 0.4}
    case = {"q_lrw": 0.0031 + 1e-6 * (seq % 100), "q_lrw_sum": 0.0012, "force_closure": True}
    return {
        "v": 1,
        "stamp": stamp,
        "seq": seq,
        "unit": case,
        "measured": {**case, "q_lrw": 0.0089},
        "contacts": [{"finger": f, **contact} for f in ("index", "middle", "thumb")],
        "fingers": {"index": "contact", "middle": "contact", "ring": "no_contact", "thumb": "contact"},
        "overload": {},
        "params": {"mu": 0.4, "edges": 6, "rho": 1.0, "measures": []},
        "age": {"joints": 0.001, "pose": 0.004, "set": 0.002},
        "held": [],
        "compute_time": 0.0015,
    }


def publish_metrics(endpoint: str, stop: threading.Event, sent: list[int]) -> None:
    with client(endpoint) as session:
        pub = session.declare_publisher(
            f"graspq/{RIG}/quality/metrics",
            encoding=zenoh.Encoding(ENCODING),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        start, seq = time.monotonic(), 0
        while not stop.is_set():
            delay = start + seq / METRICS_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.put(pack(metrics(time.time(), seq)))
            seq += 1
        sent.append(seq)


def rss_mib(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of ``pid`` in MiB."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def main() -> int:
    router, endpoint = start_router()
    with router, tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        rec = Proc("-m", "common.cli", "record", "-o", str(out), "--rig", RIG, "--connect", endpoint, "--progress", "5")
        with rec, client(endpoint) as session:

            def running() -> bool:
                try:
                    return query_map(session, f"graspq/{RIG}/recorder/status", 1.0)[0]["state"] == "running"
                except (RuntimeError, IndexError):
                    return False

            wait_for(running, timeout=30)
            stop, metrics_sent = threading.Event(), list[int]()
            thread = threading.Thread(target=publish_metrics, args=(endpoint, stop, metrics_sent))
            fake = Proc("bench/fake_streams.py", "--connect", endpoint, "--rig", RIG, "--duration", str(RECORD_S))
            samples: list[tuple[float, float]] = []
            with fake:
                thread.start()
                started = time.monotonic()
                while fake.popen.poll() is None and time.monotonic() - started < RECORD_S + 30:
                    samples.append(rss_mib(rec.pid))
                    time.sleep(1.0)
                stop.set()
                thread.join()
            time.sleep(1.0)
            os.kill(rec.pid, signal.SIGINT)
            code = rec.popen.wait(60)
        with open(out, "rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert summary is not None and summary.statistics is not None
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        written = summary.statistics.message_count
        span = (summary.statistics.message_end_time - summary.statistics.message_start_time) / 1e9
        # fake_streams sends forces every 1 ms tick, joints on every 3rd and pose on every 8th
        ticks = counts.get(f"graspq/{RIG}/tactile/forces", 0)
        missing = -(-ticks // 3) - counts.get(f"graspq/{RIG}/hand/joints", 0)
        missing += -(-ticks // 8) - counts.get(f"graspq/{RIG}/tracker/pose", 0)
        dropped = json.loads(meta["graspq.recording"]["dropped"])
        size = out.stat().st_size
    quarter = max(1, len(samples) // 4)
    first = sum(s[0] for s in samples[:quarter]) / quarter
    last = sum(s[0] for s in samples[-quarter:]) / quarter
    print(f"recorded {span:.1f} s of a fake full-rate rig (RECORD_S {RECORD_S:g}; recorder exit code {code})")
    for topic, n in sorted(counts.items()):
        print(f"  {topic}: {n:,} messages ({n / span:.0f}/s)")
    print(f"messages/s written: {written / span:,.0f} ({written:,} in all)")
    print(f"drops in the recorder: {sum(dropped.values())} {dropped or ''}")
    lost = metrics_sent[0] - counts.get(f"graspq/{RIG}/quality/metrics", 0)
    print(f"lost before the recorder: {lost} of {metrics_sent[0]:,} metrics, {missing} joints and pose")
    hourly = size / span * 3600 / 1e9
    print(f"file: {size / 1e6:.1f} MB ({size / written:.0f} bytes a message, {hourly:.2f} GB an hour)")
    marks = [samples[min(len(samples) - 1, round(i * (len(samples) - 1) / 10))][0] for i in range(11)]
    print("recorder RSS (MiB) at 0, 10, ..., 100 % of the run:", " ".join(f"{m:.1f}" for m in marks))
    print(
        f"recorder RSS: peak {max(s[1] for s in samples):.1f} MiB; mean {first:.1f} MiB in the first quarter, "
        f"{last:.1f} MiB in the last; buffer peak {int(meta['graspq.recording']['buffer_peak_bytes']) / 1e3:.0f} kB"
    )
    return 0 if code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
