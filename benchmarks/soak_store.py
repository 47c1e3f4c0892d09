"""A PML store that fails on demand, for benchmarks/soak.py: the project's store app (ETags,
304s) behind a fault switch, run as its own process on 127.0.0.1.

    python benchmarks/soak_store.py --dir DIR [--port 0]

prints its URL first. ``POST /_fault?mode=5xx&seconds=S`` answers every PML request with 503 for S
seconds, ``mode=stall`` holds each one for S seconds (longer than the service's read timeout, so
the client gives up), ``mode=ok`` ends a fault. ``GET /_fault`` says the counts of requests served,
failed and stalled.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import uvicorn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.net import tcp_listener
from app.pml.store_server import create_store_app


class FaultSwitch:
    """ASGI middleware: the inner store, unless a fault is on."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.mode = "ok"
        self.until = 0.0
        self.counts: Counter[str] = Counter()

    async def _reply(self, send: Any, status: int, body: bytes, kind: bytes = b"application/json") -> None:
        await send({"type": "http.response.start", "status": status, "headers": [(b"content-type", kind)]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.inner(scope, receive, send)
        if scope["path"] == "/_fault":
            if scope["method"] == "POST":
                q = parse_qs(scope["query_string"].decode())
                self.mode = q.get("mode", ["ok"])[0]
                self.until = time.monotonic() + float(q.get("seconds", ["0"])[0])
            body = {"mode": self.mode, "left_s": max(0.0, self.until - time.monotonic()), **self.counts}
            return await self._reply(send, 200, json.dumps(body).encode())
        left = self.until - time.monotonic()
        if self.mode == "5xx" and left > 0:
            self.counts["failed"] += 1
            return await self._reply(send, 503, b"injected fault", b"text/plain")
        if self.mode == "stall" and left > 0:
            self.counts["stalled"] += 1
            await asyncio.sleep(left)
        self.counts["served"] += 1
        return await self.inner(scope, receive, send)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dir", type=Path, required=True)
    parser.add_argument("--port", type=int, default=0)
    args = parser.parse_args()
    sock = tcp_listener("127.0.0.1", args.port)
    print(f"http://127.0.0.1:{sock.getsockname()[1]}", flush=True)
    app = FaultSwitch(create_store_app(args.dir))
    config = uvicorn.Config(app, lifespan="off", log_level="warning", access_log=False)
    uvicorn.Server(config).run(sockets=[sock])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
