"""Listening sockets for the HTTP servers (`serve`, `fleet`, `demo`, `pml-store`, the benchmarks' and
tests' servers), bound before uvicorn starts so the URL can be printed first.

Made with `IPPROTO_TCP` and `TCP_NODELAY`. asyncio turns Nagle's algorithm off on the connections it
accepts only when the listening socket says IPPROTO_TCP, and `socket.socket()` says 0: on such a socket
the headers and the body of a response go in two segments, the second held back until the client
acknowledges the first, which a keep-alive client delays by 40 ms. Measured on one keep-alive
connection to uvicorn on asyncio's loop: 22 requests/s without, about 4,400 with (uvloop sets the
option itself; the listening socket's option is inherited by accepted ones on Linux either way).
"""

from __future__ import annotations

import socket


def tcp_listener(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port), not yet listening; raises OSError when it cannot be bound."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock
