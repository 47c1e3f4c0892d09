"""The HTTP servers' listening sockets (app/net.py): every accepted connection has Nagle's algorithm
off, on asyncio's own loop too (uvloop sets it by itself)."""

from __future__ import annotations

import asyncio
import socket

import pytest

from app.net import tcp_listener

pytestmark = pytest.mark.timeout(30)


async def _accepted_nodelay(listener: socket.socket) -> int:
    got: asyncio.Future[int] = asyncio.get_running_loop().create_future()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        got.set_result(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
        writer.close()

    listener.listen(8)
    server = await asyncio.start_server(handle, sock=listener)
    async with server:
        _, writer = await asyncio.open_connection(*listener.getsockname()[:2])
        value = await asyncio.wait_for(got, 10)
        writer.close()
    return value


async def test_connections_accepted_on_a_listener_have_nagle_off():
    assert isinstance(asyncio.get_running_loop(), asyncio.BaseEventLoop)  # asyncio's loop, not uvloop
    assert await _accepted_nodelay(tcp_listener("127.0.0.1", 0)) != 0


async def test_a_plain_socket_listener_leaves_nagle_on_which_is_why_the_helper_exists():
    # socket.socket() says proto 0, and asyncio only sets TCP_NODELAY for IPPROTO_TCP sockets: a
    # keep-alive client then waits 40 ms for each response's second segment.
    plain = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    plain.bind(("127.0.0.1", 0))
    assert await _accepted_nodelay(plain) == 0


def test_a_port_in_use_raises():
    # SO_REUSEADDR lets a socket bind a port whose listener is gone, never one that still listens.
    first = tcp_listener("127.0.0.1", 0)
    first.listen(1)
    try:
        with pytest.raises(OSError):
            tcp_listener("127.0.0.1", first.getsockname()[1])
    finally:
        first.close()
