"""Machines for multi-host tests and benchmarks: network namespaces this process creates, each
joined to a router namespace by its own veth pair (a star), with packet loss from nftables and
delay from tests/netproxy.py; and the whole rig on loopback. Everything made here is removed on
close, also after a failure.

Run as ``python -m tests.netlab collect ...`` inside a namespace it measures the metrics there.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import itertools
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from common.lifecycle import Closeable
from tests.helpers import Proc

#: graspq's router is secure by default where common/security.py exists (issue 16)
HAS_SECURITY = importlib.util.find_spec("common.security") is not None
ROUTER_PORT = 7447
PROXY_PORT = 7448


def missing_tools(loss: bool = False) -> str | None:
    """Why namespaces cannot be made here, or None."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    if loss and shutil.which("nft") is None:
        return "needs nftables (nft) for packet loss"
    return None


def sh(*args: str, ns: str | None = None, stdin: str | None = None) -> str:
    """Run a command (inside namespace ``ns``); CalledProcessError carries its stderr."""
    cmd = ["ip", "netns", "exec", ns, *args] if ns else list(args)
    done = subprocess.run(cmd, input=stdin, capture_output=True, text=True, timeout=20, check=False)
    if done.returncode != 0:
        raise subprocess.CalledProcessError(done.returncode, cmd, done.stdout, done.stderr)
    return done.stdout


class NsProc(Proc):
    """A Python process in a namespace (``ip netns exec`` execs it, so its PID is the process's
    own), its stderr in a temporary file; ended by PID with SIGTERM, then SIGKILL."""

    def __init__(self, ns: str, *args: str, env: dict[str, str] | None = None) -> None:
        super().__init__(*args, env=env, prefix=("ip", "netns", "exec", ns))
        self.ns = ns
        self.args = args

    def alive(self) -> bool:
        return self.popen.poll() is None

    def communicate(self, timeout: float) -> str:
        """Wait for the process to end on its own; its stdout."""
        out, _ = self.popen.communicate(timeout=timeout)
        return out.decode()

    def signal(self, sig: int) -> None:
        if self.alive():
            os.kill(self.pid, sig)

    def stop(self, timeout: float = 10.0) -> int:
        super().stop(timeout)
        if not self._log.closed:
            self._final = self.output()
            self._log.close()
        return int(self.popen.returncode)


@dataclass
class Host:
    """One namespace joined to the router namespace: its address and the router's on that link."""

    name: str
    ns: str
    addr: str
    router_addr: str
    dev: str


@dataclass
class Lab(Closeable):
    """A router namespace and one namespace per host, each host on its own /30 to the router.

    ``delay_ms`` puts a netproxy on each link (hosts connect to it and it forwards to the router
    with that delay each way); ``loss_pct`` drops that share of the packets each namespace
    receives on its veth (nftables numgen), so each direction of each link loses it."""

    hosts: Sequence[str]
    delay_ms: float = 0.0
    loss_pct: float = 0.0
    tag: str = field(default_factory=lambda: f"{os.getpid() % 100000}")
    #: Zenoh link protocol between the hosts and the router: "tcp", "udp" (Zenoh's unicast UDP
    #: link: what is lost stays lost, nothing waits for a retransmission), or "tcp+udp" (graspq's
    #: ``--streams udp``: the streams best effort on a UDP link beside each TCP one)
    transport: str = "tcp"
    #: environment of every process (e.g. GRASPQ_STATE_DIR, so run-time state stays out of $HOME)
    env: dict[str, str] = field(default_factory=dict)
    router_ns: str = ""
    by_name: dict[str, Host] = field(default_factory=dict)
    procs: list[NsProc] = field(default_factory=list)
    _made: list[str] = field(default_factory=list)

    def __enter__(self) -> Lab:
        if self.transport == "tcp+udp":
            self.env = {**self.env, "GRASPQ_STREAMS": "udp"}
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def _ns(self, name: str) -> str:
        sh("ip", "netns", "add", name)
        self._made.append(name)
        sh("ip", "link", "set", "lo", "up", ns=name)
        return name

    def _build(self) -> None:
        self.router_ns = self._ns(f"gq-router-{self.tag}")
        for i, name in enumerate(self.hosts):
            ns = self._ns(f"gq-{name}-{self.tag}")
            # 10.231.<tag-derived>.<4i> /30 per link: inside this lab's namespaces only
            net = 4 * (i + 1)
            third = int(self.tag) % 250
            router_addr, addr = f"10.231.{third}.{net + 1}", f"10.231.{third}.{net + 2}"
            rdev, hdev = f"gqr{i}-{self.tag}"[:15], f"gqh{i}-{self.tag}"[:15]
            sh("ip", "link", "add", rdev, "type", "veth", "peer", "name", hdev)
            try:
                sh("ip", "link", "set", rdev, "netns", self.router_ns)
                sh("ip", "link", "set", hdev, "netns", ns)
            except subprocess.CalledProcessError:
                subprocess.run(["ip", "link", "del", rdev], capture_output=True, check=False, timeout=10)
                raise
            for where, dev, a in ((self.router_ns, rdev, router_addr), (ns, hdev, addr)):
                sh("ip", "addr", "add", f"{a}/30", "dev", dev, ns=where)
                sh("ip", "link", "set", dev, "up", ns=where)
            self.by_name[name] = Host(name, ns, addr, router_addr, hdev)
        if self.loss_pct > 0:
            for ns in [self.router_ns, *(h.ns for h in self.by_name.values())]:
                self._drop(ns, self.loss_pct)

    @staticmethod
    def _drop(ns: str, pct: float) -> None:
        """Drop ``pct`` % of the packets ``ns`` receives on anything but loopback, at random.
        Dropped on input, where a real link loses them (a drop on output reports an error to
        the sending socket instead of losing the packet)."""
        per_mille = round(pct * 10)
        rules = (
            "table inet gqloss {\n"
            " chain input { type filter hook input priority 0; policy accept;\n"
            f'  iifname != "lo" numgen random mod 1000 < {per_mille} counter drop\n'
            " }\n"
            "}\n"
        )
        sh("nft", "-f", "-", ns=ns, stdin=rules)

    def dropped(self) -> int:
        """Packets the loss rules dropped so far, over every namespace."""
        total = 0
        for ns in [self.router_ns, *(h.ns for h in self.by_name.values())]:
            try:
                out = sh("nft", "-j", "list", "table", "inet", "gqloss", ns=ns)
            except (subprocess.CalledProcessError, FileNotFoundError):
                continue
            for item in json.loads(out).get("nftables", []):
                for expr in item.get("rule", {}).get("expr", []):
                    if "counter" in expr:
                        total += int(expr["counter"]["packets"])
        return total

    # processes -------------------------------------------------------------------------
    def run(self, where: str, *args: str, env: dict[str, str] | None = None) -> NsProc:
        """Start ``python args...`` on host ``where`` (or ``router``); stopped on close."""
        ns = self.router_ns if where == "router" else self.by_name[where].ns
        proc = NsProc(ns, *args, env={**self.env, **(env or {})})
        self.procs.append(proc)
        return proc

    def start_router(self, *extra: str) -> NsProc:
        """``graspq router`` listening on loopback (for the proxies) and on every link; open
        (``--no-auth``) unless ``extra`` names credentials (``--secrets DIR --rig RIG``)."""
        if "--secrets" not in extra and HAS_SECURITY:
            extra = ("--no-auth", *extra)
        t = self.transport.partition("+")[0]  # tcp+udp: GRASPQ_STREAMS adds the UDP listeners
        listen = [f"{t}/127.0.0.1:{ROUTER_PORT}"]
        listen += [f"{t}/{h.router_addr}:{ROUTER_PORT}" for h in self.by_name.values()]
        args = ["-m", "common.router"]
        for endpoint in listen:
            args += ["--listen", endpoint]
        router = self.run("router", *args, *extra)
        self.wait_port("router", "127.0.0.1", ROUTER_PORT, router)
        if self.delay_ms > 0:  # one proxy process for every link, per protocol
            for udp in {"tcp": (False,), "udp": (True,), "tcp+udp": (False, True)}[self.transport]:
                args = ["-m", "tests.netproxy", "--delay-ms", str(self.delay_ms)]
                args += ["--udp"] if udp else []
                for h in self.by_name.values():
                    args += ["--listen", f"{h.router_addr}:{PROXY_PORT}", "--to", f"127.0.0.1:{ROUTER_PORT}"]
                proxy = self.run("router", *args)
                for h in self.by_name.values():
                    self.wait_port("router", h.router_addr, PROXY_PORT, proxy, udp=udp)
        return router

    def endpoint(self, host: str) -> str:
        """The router's endpoint as seen from ``host`` (through the proxy when there is delay)."""
        h = self.by_name[host]
        protocol = self.transport.partition("+")[0]
        return f"{protocol}/{h.router_addr}:{PROXY_PORT if self.delay_ms > 0 else ROUTER_PORT}"

    def wait_port(
        self, where: str, addr: str, port: int, proc: NsProc, timeout: float = 20.0, udp: bool | None = None
    ) -> None:
        ns = self.router_ns if where == "router" else self.by_name[where].ns
        udp = self.transport == "udp" if udp is None else udp
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not proc.alive():
                raise RuntimeError(f"{' '.join(proc.args)} exited: {proc.output()[-2000:]}")
            if udp:  # nothing to connect to: ask the kernel (iproute2's ss)
                if sh("ss", "-Hlun", f"src {addr}:{port}", ns=ns).strip():
                    return
            elif _connects(ns, addr, port):
                return
            time.sleep(0.1)
        raise TimeoutError(f"nothing listens on {addr}:{port} in {ns} after {timeout} s")

    def close(self) -> None:
        procs, self.procs = self.procs, []
        for proc in reversed(procs):
            with contextlib.suppress(OSError, subprocess.SubprocessError):
                proc.stop()
        made, self._made = self._made, []
        for ns in reversed(made):  # deleting a namespace removes its veth ends too
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False, timeout=20)


def _connects(ns: str, addr: str, port: int) -> bool:
    code = f"import socket; socket.create_connection(({addr!r}, {port}), 0.5).close()"
    return subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", code], capture_output=True).returncode == 0


def state_env(directory: str) -> dict[str, str]:
    """Environment that keeps the services' run-time state files (quality params, tactile
    offsets) in ``directory`` instead of the user's ~/.local/state."""
    return {"GRASPQ_STATE_DIR": directory, "XDG_STATE_HOME": directory}


# the whole rig on loopback --------------------------------------------------------------
DEVICES = ("hand", "tactile", "tracker")
#: an ``evaluate`` request with a known answer: three contacts on a unit circle, pushing inwards
GRASP = {
    "mu": 0.5,
    "edges": 6,
    "contacts": [
        {"position": [1, 0, 0], "normal": [-1, 0, 0]},
        {"position": [-0.5, 0.866, 0], "normal": [0.5, -0.866, 0]},
        {"position": [-0.5, -0.866, 0], "normal": [0.5, 0.866, 0]},
    ],
}


def raised(name: str) -> tuple[str, ...]:
    """The priority ``graspq up`` gives a service (services/world/rig.py), as a prefix for
    ``Proc``: a starved simulated hand trips its own watchdog and stops its joints while it
    reopens (needs root; without it the service runs at normal priority)."""
    from services.world.rig import NICE

    return ("nice", "-n", str(NICE[name])) if NICE.get(name) and os.geteuid() == 0 else ()


class LoopbackRig:
    """A router and the four services (the devices ``--sim``) on loopback, as a lab runs them
    on one PC; run-time state (quality params, tare offsets) in ``state_dir``, not the user's."""

    def __init__(
        self, rig: str, state_dir: str, quality_args: Sequence[str] = (), hand_args: Sequence[str] = ()
    ) -> None:
        from tests.helpers import Proc, start_router

        self.rig = rig
        self.env = state_env(state_dir)
        self.router, self.endpoint = start_router()
        self.port = int(self.endpoint.rsplit(":", 1)[1])
        self.procs: dict[str, Proc] = {}
        try:
            common = ("--connect", self.endpoint, "--rig", rig)
            for name in DEVICES:
                extra = hand_args if name == "hand" else ()
                self.procs[name] = Proc(
                    "-m", f"services.{name}", "--sim", *common, *extra, env=self.env, prefix=raised(name)
                )
            self.procs["quality"] = Proc("-m", "services.quality", *common, *quality_args, env=self.env)
        except BaseException:
            self.close()
            raise

    def restart_router(self) -> None:
        """A new router on the same port (the old one must be gone)."""
        from tests.helpers import start_router

        self.router, _ = start_router(self.port)

    def close(self) -> None:
        for proc in reversed(list(self.procs.values())):
            proc.__exit__(None, None, None)
        self.router.__exit__(None, None, None)

    def logs(self) -> str:
        """The tail of every service's log, for a failure message."""
        return "\n".join(f"--- {name}:\n{proc.output()[-1500:]}" for name, proc in self.procs.items())


def answers(session: Any, rig: str, name: str) -> bool:
    """True when service ``name`` is up now (``tests.helpers.status_when_up``)."""
    from tests.helpers import status_when_up

    return status_when_up(session, rig, name, timeout=2.0) is not None


class MetricsLog(Closeable):
    """Receipt times of ``quality/metrics`` on one client session, until ``close()``."""

    def __init__(self, session: object, rig: str) -> None:
        self.lock = threading.Lock()
        self.times: list[float] = []
        self.last: dict[str, Any] | None = None
        self._sub = session.declare_subscriber(f"graspq/{rig}/quality/metrics", self._on)  # type: ignore[attr-defined]

    def close(self) -> None:
        self._sub.undeclare()

    def _on(self, sample: object) -> None:
        from common.messages import unpack_map

        with self.lock:
            self.times.append(time.monotonic())
            try:
                self.last = unpack_map(sample.payload.to_bytes())  # type: ignore[attr-defined]
            except ValueError:
                self.last = None

    def count(self) -> int:
        with self.lock:
            return len(self.times)

    def rate(self, seconds: float) -> float:
        """Metrics per second over the next ``seconds``."""
        before = self.count()
        time.sleep(seconds)
        return (self.count() - before) / seconds


# the measuring client -----------------------------------------------------------------
def collect(
    endpoint: str, rig: str, seconds: float, warmup: float, wait: float, config: str | None = None
) -> dict[str, object]:
    """Wait for the first metrics (at most ``wait`` s), let ``warmup`` s pass, then record the
    metrics for ``seconds``: receipt time here, the stamp they were formed at and their
    ``age.set``; then the quality service's status."""
    import zenoh

    from common.messages import unpack_map
    from common.session import open_session, resolve

    lock = threading.Lock()
    rows: list[tuple[float, float, float]] = []
    first = threading.Event()

    def on_metrics(sample: zenoh.Sample) -> None:
        now = time.time()
        try:
            m = unpack_map(sample.payload.to_bytes())
            stamp, published = float(m["stamp"]), float(m["age"]["set"])
        except (ValueError, KeyError, TypeError):
            return
        first.set()
        with lock:
            rows.append((now, stamp, published))

    options = resolve(mode="client", connect=[endpoint], config_file=config)  # and GRASPQ_STREAMS
    with open_session(options, retry=True) as session:
        session.declare_subscriber(f"graspq/{rig}/quality/metrics", on_metrics)
        started = time.monotonic()
        if not first.wait(wait):
            return {"error": f"no metrics within {wait} s", "count": 0}
        first_after = time.monotonic() - started
        time.sleep(warmup)
        with lock:
            rows.clear()
        t0 = time.time()
        time.sleep(seconds)
        t1 = time.time()
        with lock:
            window = [r for r in rows if r[0] <= t1]
        status = _status(session, rig)
    recv = [r[0] for r in window]
    ages = sorted((r[0] - r[1]) * 1e3 for r in window)
    published = sorted(r[2] * 1e3 for r in window)
    edges = [t0, *recv, t1]
    stall = max(b - a for a, b in itertools.pairwise(edges)) * 1e3
    return {
        "count": len(window),
        "seconds": t1 - t0,
        "rate": len(window) / (t1 - t0),
        "p50_age_ms": _pct(ages, 50),
        "p99_age_ms": _pct(ages, 99),
        "p99_set_ms": _pct(published, 99),
        "stall_ms": stall,
        "first_after_s": first_after,
        "quality": status,
    }


def _status(session: object, rig: str) -> dict[str, object]:
    """The quality service's state and dropped counters (empty when it does not answer)."""
    from common.messages import unpack_map

    for reply in session.get(f"graspq/{rig}/quality/status", timeout=5.0):  # type: ignore[attr-defined]
        if reply.ok is not None:
            status = unpack_map(reply.ok.payload.to_bytes())
            dropped = status.get("counters", {}).get("dropped", {})
            return {"state": status.get("state"), "detail": status.get("detail"), "dropped": dropped}
    return {}


def _pct(sorted_values: list[float], q: float) -> float | None:
    if not sorted_values:
        return None
    k = min(len(sorted_values) - 1, max(0, round(q / 100 * (len(sorted_values) - 1))))
    return sorted_values[k]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.netlab")
    sub = parser.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="measure quality/metrics here; prints one JSON line")
    c.add_argument("--connect", required=True)
    c.add_argument("--rig", required=True)
    c.add_argument("--seconds", type=float, default=10.0)
    c.add_argument("--warmup", type=float, default=2.0)
    c.add_argument("--wait", type=float, default=60.0)
    c.add_argument("--zenoh-config", help="client config (credentials) to log in with")
    args = parser.parse_args(argv)
    result = collect(args.connect, args.rig, args.seconds, args.warmup, args.wait, args.zenoh_config)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
