"""`rfid-pose pml-store`: serve a directory of PML files over HTTP (the ONS stand-in of thesis ch. 6).

The first line on stdout is the base URL (`http://HOST:PORT`, no trailing slash), flushed at once,
so that a parent process started with `--port 0` can read which port was picked; the PML URL
template for the service is that URL + `/{epc}.xml`. Ctrl-C (SIGINT) or SIGTERM stops it cleanly.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

log = logging.getLogger("app.pml.store")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dir", type=Path, default=Path("pml_store"), help="directory of <EPC>.xml files")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8081, help="port (default 8081; 0 picks a free one)")
    parser.add_argument("--access-log", action="store_true", help="log every request")


def _url(host: str, port: int) -> str:
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}"


def run(args: argparse.Namespace) -> int:
    from app.cli import CliError
    from app.commands.serve import bind

    directory: Path = args.dir
    if not directory.is_dir():
        raise CliError(f"PML directory {directory} does not exist or is not a directory")
    if not 0 <= args.port <= 65535:
        raise CliError(f"--port must be 0-65535, got {args.port}")

    # Imported here so that `--help` and argument errors stay fast.
    import uvicorn

    from app.pml.store_server import create_store_app

    app = create_store_app(directory)
    sock = bind(args.host, args.port)
    # Listening before the URL is printed: whoever reads the line can connect at once, and the
    # kernel queues the connection until uvicorn starts accepting.
    sock.listen(2048)
    port = sock.getsockname()[1]
    url = _url(args.host, port)
    print(url, flush=True)
    count = sum(1 for _ in directory.glob("*.xml"))
    log.info("serving %d PML documents from %s at %s/{epc}.xml", count, directory.resolve(), url)

    config = uvicorn.Config(
        app,
        log_level="info" if args.access_log else "warning",
        access_log=bool(args.access_log),
        lifespan="off",
        # uvicorn's own logging setup would replace the CLI's handlers.
        log_config=None,
    )
    server = uvicorn.Server(config)
    # uvicorn shuts down gracefully on SIGINT/SIGTERM, restores the previous handlers and re-raises
    # the signal. A no-op SIGTERM handler makes that re-raise return, so SIGTERM exits 0 as SIGINT
    # does (caught below) instead of killing the process after the clean shutdown.
    previous_term = signal.signal(signal.SIGTERM, lambda signum, frame: None)
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous_term)
        sock.close()
    log.info("PML store stopped")
    sys.stdout.flush()
    return 0
