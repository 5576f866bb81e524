"""A user-space link for tests and benchmarks: forwards TCP or UDP with a one-way delay (and, for
UDP, a loss rate) in each direction, because this kernel has no netem.

TCP loss is not made here: dropping bytes of a stream would break it, where a lost packet on a real
link is retransmitted; the namespaces' nftables rules drop packets instead (tests/netlab.py).

    python -m tests.netproxy --listen 10.231.1.1:7448 --to 127.0.0.1:7447 --delay-ms 20
    python -m tests.netproxy --udp --listen 127.0.0.1:7450 --to 127.0.0.1:7451 --delay-ms 20 --loss 5
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import random
import signal
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass

CHUNK = 65536


@dataclass(frozen=True)
class Link:
    """How the proxy treats traffic in each direction."""

    delay: float = 0.0  # s, one way
    loss: float = 0.0  # fraction of UDP datagrams dropped, one way


def parse_addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"address: {text!r} is not HOST:PORT")
    return host, int(port)


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float) -> None:
    """Copy ``reader`` to ``writer``, each chunk written ``delay`` s after it was read, in order."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

    async def send() -> None:
        while True:
            due, data = await queue.get()
            if not data:
                break
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
        with contextlib.suppress(OSError):
            writer.write_eof()

    sender = asyncio.create_task(send())
    try:
        while data := await reader.read(CHUNK):
            queue.put_nowait((loop.time() + delay, data))
    except OSError:
        pass
    finally:
        queue.put_nowait((loop.time() + delay, b""))
        with contextlib.suppress(OSError, ConnectionError):
            await sender


async def _serve_tcp(listen: tuple[str, int], to: tuple[str, int], link: Link, ready: asyncio.Event) -> None:
    async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        _nodelay(writer)
        try:
            up_reader, up_writer = await asyncio.open_connection(*to)
        except OSError:
            writer.close()
            return
        _nodelay(up_writer)
        try:
            await asyncio.gather(_pipe(reader, up_writer, link.delay), _pipe(up_reader, writer, link.delay))
        finally:
            for w in (writer, up_writer):
                w.close()

    server = await asyncio.start_server(on_client, *listen, reuse_address=True)
    ready.set()
    async with server:
        await server.serve_forever()


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class _Upstream(asyncio.DatagramProtocol):
    """The proxy's socket towards ``to`` for one client address; replies go back through ``down``."""

    def __init__(self, down: asyncio.DatagramTransport, client: tuple[str, int], link: Link) -> None:
        self.down, self.client, self.link = down, client, link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        _later(self.link, lambda: self.down.sendto(data, self.client))


class _Downstream(asyncio.DatagramProtocol):
    def __init__(self, to: tuple[str, int], link: Link) -> None:
        self.to, self.link = to, link
        self.transport: asyncio.DatagramTransport | None = None
        self.upstreams: dict[tuple[str, int], asyncio.DatagramTransport] = {}
        self.pending: dict[tuple[str, int], list[bytes]] = {}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]  # a datagram endpoint's transport

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        up = self.upstreams.get(addr)
        if up is not None:
            _later(self.link, lambda: up.sendto(data))
        elif addr in self.pending:  # its upstream socket is being opened
            self.pending[addr].append(data)
        else:
            self.pending[addr] = [data]
            asyncio.get_running_loop().create_task(self._open(addr))

    async def _open(self, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Upstream(self.transport, addr, self.link),  # type: ignore[arg-type]
            remote_addr=self.to,
        )
        self.upstreams[addr] = transport
        for data in self.pending.pop(addr):
            _later(self.link, functools.partial(transport.sendto, data))


def _later(link: Link, send: Callable[[], None]) -> None:
    """Send a datagram after the link's delay, unless the link loses it."""
    if link.loss and random.random() < link.loss:
        return
    loop = asyncio.get_running_loop()
    if link.delay > 0:
        loop.call_later(link.delay, send)
    else:
        send()


async def _serve_udp(listen: tuple[str, int], to: tuple[str, int], link: Link, ready: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: _Downstream(to, link), local_addr=listen)
    ready.set()
    try:
        await asyncio.Future()
    finally:
        transport.close()


async def serve(pairs: list[tuple[str, str]], link: Link, udp: bool = False) -> None:
    """Forward each ``(listen, to)`` pair until cancelled (SIGTERM/SIGINT when run as a process)."""
    serve_fn = _serve_udp if udp else _serve_tcp
    readies = [asyncio.Event() for _ in pairs]
    tasks = [
        asyncio.create_task(serve_fn(parse_addr(listen), parse_addr(to), link, ready))
        for (listen, to), ready in zip(pairs, readies, strict=True)
    ]
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        for task in tasks:
            loop.add_signal_handler(sig, task.cancel)
    for ready in readies:
        await ready.wait()
    print("ready", flush=True)  # the parent may wait for this line before it connects
    with contextlib.suppress(asyncio.CancelledError):
        await asyncio.gather(*tasks)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.netproxy", description=__doc__)
    parser.add_argument("--listen", required=True, action="append", help="HOST:PORT to accept on, repeatable")
    parser.add_argument("--to", required=True, action="append", help="HOST:PORT to forward to, one per --listen")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay in each direction")
    parser.add_argument("--loss", type=float, default=0.0, help="UDP only: %% of datagrams lost each way")
    parser.add_argument("--udp", action="store_true", help="forward UDP datagrams instead of TCP")
    args = parser.parse_args(argv)
    if args.delay_ms < 0 or not 0 <= args.loss <= 100:
        parser.exit(2, "netproxy: --delay-ms must be >= 0 and --loss within 0-100\n")
    if args.loss and not args.udp:
        parser.exit(2, "netproxy: --loss needs --udp (TCP loss is made with nftables)\n")
    if len(args.listen) != len(args.to):
        parser.exit(2, "netproxy: give one --to for each --listen\n")
    try:
        for addr in (*args.listen, *args.to):
            parse_addr(addr)
    except ValueError as exc:
        parser.exit(2, f"netproxy: {exc}\n")
    link = Link(args.delay_ms / 1000.0, args.loss / 100.0)
    asyncio.run(serve(list(zip(args.listen, args.to, strict=True)), link, args.udp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
