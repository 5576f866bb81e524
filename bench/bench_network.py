"""The rig across machines through delay and loss (issue 16): four network namespaces this process
makes (router; devices with hand, tactile and tracker ``--sim``; quality; a client), each host on
its own veth link to the router.

Delay: tests/netproxy.py on each link, in the router's namespace (this kernel has no netem), the
given delay each way. Loss: nftables in every namespace drops that share of the packets it
receives on its link (``numgen random``), so each direction of each link loses it and TCP
retransmits as on a real lossy link. Without root, ``ip`` or ``nft`` it says why and skips.

Prints, per {0, 20 ms each way} x {0, 5 % loss}: the metrics rate at the client (Hz, and as % of
the no-fault run made first in the same process), the metrics' age at the client (now minus the
force stamp: four link crossings, device -> router -> quality -> router -> client) p50/p99, the
age at publication (``age.set``: two crossings) p99, and the longest gap between two metrics.
Target: with 20 ms and 5 %, >= 80 % of the rate and p99 age <= 150 ms.
Two last rows run the worst case again (``BENCH_NET_UDP=0`` leaves them out): with graspq's
``--streams udp`` (``tcp+udp``: the streams best effort on a UDP link beside each TCP link, which
keeps the commands and queries), and over Zenoh's UDP links alone (``udp``: a measure of what
best-effort transport gives, not a set-up to use: nothing is retransmitted, queries included).
``BENCH_NET_S`` sets the seconds measured per case (default 20).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.quality.warm_up import warm_up
from tests.netlab import Lab, missing_tools, state_env

RIG = "benchnet"
CASES = ((0.0, 0.0, "tcp"), (0.0, 5.0, "tcp"), (20.0, 0.0, "tcp"), (20.0, 5.0, "tcp"))
#: the worst case again with ``--streams udp``, and over Zenoh's UDP links alone
EXTRA = ((20.0, 5.0, "tcp+udp"), (20.0, 5.0, "udp"))
TARGET_SHARE, TARGET_P99_MS = 0.80, 150.0


def run_case(delay_ms: float, loss_pct: float, transport: str, seconds: float) -> dict[str, Any]:
    """One fresh rig in fresh namespaces with this delay and loss; the client's measurement."""
    hosts = ["devices", "quality", "client"]
    with (
        tempfile.TemporaryDirectory() as state,
        Lab(hosts, delay_ms, loss_pct, transport=transport, env=state_env(state)) as lab,
    ):
        lab.start_router()
        quiet = ("--rig", RIG, "--log-level", "WARNING")
        for device in ("hand", "tactile", "tracker"):
            lab.run("devices", "-m", f"services.{device}", "--sim", "--connect", lab.endpoint("devices"), *quiet)
        lab.run("quality", "-m", "services.quality", "--connect", lab.endpoint("quality"), *quiet)
        collector = lab.run("client", "-m", "tests.netlab", "collect", "--connect", lab.endpoint("client"),
                            "--rig", RIG, "--seconds", str(seconds), "--warmup", "3", "--wait", "90")  # fmt: skip
        try:
            out = collector.communicate(timeout=seconds + 150)
        except subprocess.TimeoutExpired:
            return {"error": "the client did not finish", "count": 0}
        result: dict[str, Any] = json.loads(out.strip().splitlines()[-1]) if out.strip() else {"error": "no output"}
        result["packets_dropped"] = lab.dropped()
        if result.get("error"):  # say what the services said
            for proc in lab.procs:
                tail = proc.output().strip().splitlines()[-3:]
                print(f"network: {' '.join(proc.args[:2])} alive={proc.alive()}: " + " / ".join(tail))
        return result


def fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def main() -> int:
    reason = missing_tools(loss=True)
    if reason:
        print(f"network: skipped ({reason})")
        return 0
    seconds = float(os.environ.get("BENCH_NET_S", "20"))
    warm_up()  # compile the quality core here, not while a case waits for its first metrics
    print(f"network: {seconds:.0f} s per case; delay by a user-space proxy, loss by nftables on each link")
    cases = CASES + (EXTRA if os.environ.get("BENCH_NET_UDP", "1") != "0" else ())
    try:
        rows = [(delay, loss, t, run_case(delay, loss, t, seconds)) for delay, loss, t in cases]
    except subprocess.CalledProcessError as exc:  # e.g. a container without CAP_SYS_ADMIN
        print(f"network: skipped (cannot make namespaces: {(exc.stderr or '').strip()})")
        return 0
    base = rows[0][3].get("rate") or 0.0
    print("network: link | delay each way | loss | rate Hz | % of no-fault | age p50 ms | age p99 ms | age.set p99 ms "
          "| longest stall ms | packets dropped | quality state")  # fmt: skip
    for delay, loss, t, r in rows:
        if r.get("error"):
            print(f"network: {t} | {delay:4.0f} ms | {loss:3.0f} % | {r['error']}")
            continue
        share = r["rate"] / base if base else None
        quality = r.get("quality") or {}
        print(
            f"network: {t} | {delay:4.0f} ms | {loss:3.0f} % | {r['rate']:6.1f} | {fmt(share and share * 100, '5.1f')} "
            f"| {fmt(r['p50_age_ms'], '6.1f')} | {fmt(r['p99_age_ms'], '7.1f')} | {fmt(r['p99_set_ms'], '7.1f')} "
            f"| {r['stall_ms']:7.0f} | {r['packets_dropped']:6d} | {quality.get('state', '?')}"
        )
    for delay, loss, t, r in rows:
        drops = (r.get("quality") or {}).get("dropped")
        if drops:
            print(f"network: {t}, {delay:.0f} ms, {loss:.0f} %: quality dropped {drops}")
    worst = rows[len(CASES) - 1][3]
    if worst.get("error") or not base:
        print("network: target (20 ms, 5 %: >= 80 % of the rate, p99 age <= 150 ms) not measured")
        return 0
    for _, _, t, r in [rows[len(CASES) - 1], *rows[len(CASES) :]]:
        if r.get("error") or t == "udp":
            continue
        share, p99 = r["rate"] / base, r["p99_age_ms"]
        met = share >= TARGET_SHARE and p99 is not None and p99 <= TARGET_P99_MS
        state = (r.get("quality") or {}).get("state", "?")
        said = "" if met else f"; quality's state: {state}"
        print(
            f"network: target at 20 ms and 5 %, {t}: {100 * share:.0f} % of the rate (>= 80 %), "
            f"p99 age {p99:.0f} ms (<= 150 ms): {'met' if met else 'MISSED'}{said}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
