"""The delay/loss proxy of the network benchmark (tests/netproxy.py) on loopback: bytes arrive whole
and in order, no sooner than the delay each way; UDP loses what it is told to."""

from __future__ import annotations

import socket
import socketserver
import threading
import time
from collections.abc import Iterator

import pytest

from tests.helpers import Proc, free_port, port_open, wait_for

pytestmark = pytest.mark.timeout(60)
DELAY_MS = 50.0


class Echo(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        while data := self.request.recv(65536):
            self.request.sendall(data)


@pytest.fixture
def echo() -> Iterator[int]:
    server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), Echo)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield int(server.server_address[1])
    finally:
        server.shutdown()
        server.server_close()


def proxy(*args: str) -> Proc:
    proc = Proc("-m", "tests.netproxy", *args)
    assert proc.readline(timeout=20) == "ready", proc.output()
    return proc


def test_tcp_arrives_whole_in_order_and_no_sooner_than_the_delay_each_way(echo: int) -> None:
    port = free_port()
    with proxy("--listen", f"127.0.0.1:{port}", "--to", f"127.0.0.1:{echo}", "--delay-ms", str(DELAY_MS)):
        wait_for(lambda: port_open(port), timeout=10)
        data = bytes(range(256)) * 4096  # 1 MiB, many chunks
        with socket.create_connection(("127.0.0.1", port), timeout=20) as sock:
            started = time.monotonic()
            sock.sendall(b"x")
            assert sock.recv(1) == b"x"
            round_trip = time.monotonic() - started
            sender = threading.Thread(target=sock.sendall, args=(data,))
            sender.start()
            got = bytearray()
            while len(got) < len(data):
                chunk = sock.recv(65536)
                assert chunk, "the proxy closed the connection"
                got += chunk
            sender.join(20)
    assert bytes(got) == data
    assert round_trip >= 2 * DELAY_MS / 1000 * 0.95  # a lower bound only: a busy host adds, never takes


def test_udp_loses_the_given_share() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as target:
        target.bind(("127.0.0.1", 0))
        target.settimeout(0.5)
        to = target.getsockname()[1]
        for loss, expect_all in (("0", True), ("100", False)):
            port = free_port()
            with (
                proxy("--udp", "--listen", f"127.0.0.1:{port}", "--to", f"127.0.0.1:{to}", "--loss", loss),
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender,
            ):
                for i in range(20):
                    sender.sendto(str(i).encode(), ("127.0.0.1", port))
                received: list[bytes] = []
                try:
                    while len(received) < 20:
                        received.append(target.recv(100))
                except TimeoutError:
                    pass
            assert (len(received) == 20) if expect_all else not received, (loss, received)


def test_bad_flags_exit_2() -> None:
    with Proc("-m", "tests.netproxy", "--listen", "nohost", "--to", "127.0.0.1:1") as bad:
        assert bad.popen.wait(20) == 2
        assert "HOST:PORT" in bad.output()
    with Proc("-m", "tests.netproxy", "--listen", "127.0.0.1:1", "--to", "127.0.0.1:2", "--loss", "5") as tcp:
        assert tcp.popen.wait(20) == 2
        assert "--udp" in tcp.output()
