"""`rfid-pose serve`: the service as configured (environment `RFID_POSE_*`, `--config FILE`, flags).

Before the port is bound, the settings are validated and the parts that can be checked without
touching hardware are built (calibration file, camera source, reader protocol), so a mistake stops
the program with one line naming the setting. The first line on stdout is the base URL actually
bound (`--port 0` picks a free port). SIGINT/SIGTERM stop it cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any

import uvicorn

from app.cli import CliError
from app.net import tcp_listener

log = logging.getLogger("app.serve")

WS_MAX_MESSAGE = 64 * 1024  # client messages are subscribe lists; nothing bigger is needed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE", help="TOML settings (env vars override it)")
    parser.add_argument("--host", help="address to listen on (default: RFID_POSE_HTTP__HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (default: RFID_POSE_HTTP__PORT or 8000; 0 = any free)")
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="listen on a non-loopback address without RFID_POSE_API_TOKEN (RFID_POSE_HTTP__INSECURE=true)",
    )


class QuietServer(uvicorn.Server):
    """uvicorn's Server, minus re-raising the stop signal after a clean shutdown (so exit status is 0);
    `on_exit()` is called as the stop signal arrives, before uvicorn waits for open requests."""

    on_exit: Callable[[], None] | None = None

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self.on_exit is not None:
            try:
                self.on_exit()
            except Exception:  # the shutdown itself must go on
                log.exception("shutdown hook failed")
        super().handle_exit(sig, frame)

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        originals = {sig: signal.signal(sig, self.handle_exit) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in originals.items():
                signal.signal(sig, handler)


def bind(host: str, port: int) -> socket.socket:
    try:
        sock = tcp_listener(host, port)
    except OSError as exc:
        raise CliError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.set_inheritable(True)
    return sock


def base_url(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def is_loopback(host: str) -> bool:
    """True for addresses only this machine can reach (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    if host.strip().lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def refuse_open_bind(settings: Any) -> None:
    """CliError when `serve` would listen beyond this machine with no token and nobody said so."""
    host = settings.http.host
    if settings.api_token is None and not settings.http.insecure and not is_loopback(host):
        raise CliError(
            f"refusing to listen on {host} without RFID_POSE_API_TOKEN: set a token (8+ characters), "
            "listen on 127.0.0.1, or pass --insecure (RFID_POSE_HTTP__INSECURE=true) to serve it open"
        )


def make_server(app: Any, settings: Any) -> QuietServer:
    from app.service import redact

    redact.install()  # no token in uvicorn's access or websocket log lines, whatever clients send
    config = uvicorn.Config(
        app,
        log_config=None,  # keep the CLI's logging setup
        access_log=settings.http.access_log,
        ws_max_size=WS_MAX_MESSAGE,
        lifespan="on",
        # Open requests get this long at shutdown; uvicorn then cancels them, the lifespan abandons
        # running uploads (daemon threads), so SIGTERM always ends the process.
        timeout_graceful_shutdown=settings.http.shutdown_grace_s,
    )
    server = QuietServer(config)
    service = getattr(getattr(app, "state", None), "service", None)
    server.on_exit = getattr(service, "shutting_down", None)
    return server


def http_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The `http` settings that `--host`, `--port` and `--insecure` override (flags beat env and file)."""
    http: dict[str, Any] = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    if getattr(args, "insecure", False):
        http["insecure"] = True
    return {"http": http} if http else {}


def load(args: argparse.Namespace) -> Any:
    from app.service.app import build_parts
    from app.settings import SettingsError, load_settings

    overrides = http_overrides(args)
    try:
        settings = load_settings(args.config, **overrides)
        refuse_open_bind(settings)
        preflight(settings, build_parts)
    except SettingsError as exc:
        raise CliError(str(exc)) from None
    return settings


def preflight(settings: Any, build_parts: Any) -> None:
    """Build the parts once and throw them away: every SettingsError surfaces before the port is bound.
    Nothing here opens a device or a connection (that is the lifespan's job)."""
    parts = build_parts(settings)
    pml = parts.pml
    if pml is not None:
        import asyncio

        asyncio.run(pml.aclose())


def run(args: argparse.Namespace) -> int:
    from app.service.app import create_app

    settings = load(args)
    logging.getLogger().setLevel(settings.log_level.upper())
    logging.getLogger("httpx").setLevel(logging.WARNING)  # it logs every PML request and health check
    sock = bind(settings.http.host, settings.http.port)
    print(base_url(sock), flush=True)
    log.info("rfid-pose serve on %s (docs at %s/docs)", base_url(sock), base_url(sock))
    server = make_server(create_app(settings), settings)
    server.run(sockets=[sock])
    if not server.started:
        raise CliError("the service did not start; see the log above")
    exit_past_abandoned_work()
    return 0


def exit_past_abandoned_work() -> None:
    """Leave at once, status 0, when a pose job abandoned at shutdown is still running.

    An OpenCV call cannot be interrupted, and tearing the C++ runtime down under one aborts the
    process ("terminate called without an active exception", status -6), so the interpreter's own
    finalisation is skipped; the service has already closed every part and said "service stopped".
    """
    from app.service.threads import running_jobs

    if running_jobs():
        log.info("leaving %d abandoned pose job(s) to the exit", running_jobs())
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
