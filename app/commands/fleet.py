"""`rfid-pose fleet --mqtt URL`: the warehouse controller's view of every station on a broker.

It subscribes `{prefix}/+/pose/+` and `{prefix}/+/status` and serves `GET /pose/{epc}` (the newest
pose of that EPC from any station, with `station`), `GET /poses`, `GET /stations`, `/ws/poses`
(fleet-wide), `/healthz`, `/readyz` (broker connected), `/metrics` and the fleet dashboard at `/`.
Settings as for `serve` (`RFID_POSE_MQTT__*`, `RFID_POSE_HTTP__*`, `RFID_POSE_WS__*`,
`RFID_POSE_API_TOKEN`); `--mqtt` overrides `RFID_POSE_MQTT__URL`; `--qos` is the subscriptions'
QoS (default 0: see app.fleet.app). The first line on stdout is the
base URL bound (`--port 0` picks a free port).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from app.cli import CliError

log = logging.getLogger("app.fleet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mqtt", metavar="URL", help="broker, mqtt://host:1883 or mqtts://host:8883")
    parser.add_argument(
        "--qos",
        type=int,
        choices=(0, 1, 2),
        default=0,
        help="QoS of the subscriptions (default 0: the retained replay after a reconnect is the state)",
    )
    parser.add_argument(
        "--max-epcs",
        type=int,
        default=250_000,
        metavar="N",
        help="EPCs kept at most (about 2 KB each; the longest-departed go first; default %(default)s)",
    )
    parser.add_argument("--config", type=Path, metavar="FILE", help="TOML settings (env vars override it)")
    parser.add_argument("--host", help="address to listen on (default: RFID_POSE_HTTP__HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port (default: RFID_POSE_HTTP__PORT or 8000; 0 = any free)")
    parser.add_argument(
        "--insecure", action="store_true", help="listen on a non-loopback --host without RFID_POSE_API_TOKEN"
    )


def load(args: argparse.Namespace) -> Any:
    from app.commands.serve import http_overrides
    from app.settings import SettingsError, load_settings

    overrides = http_overrides(args)
    try:
        settings = load_settings(args.config, **overrides)
        if args.mqtt is not None:  # merged over the env / file's other MQTT keys, and validated like them
            mqtt = {**settings.mqtt.model_dump(exclude_unset=True), "url": args.mqtt}
            if settings.mqtt.password is not None:
                mqtt["password"] = settings.mqtt.password.get_secret_value()
            settings = load_settings(args.config, **overrides, mqtt=mqtt)
        if settings.mqtt.url is None:
            raise SettingsError(
                "the fleet view needs a broker: give --mqtt mqtt://host:1883 (or RFID_POSE_MQTT__URL)"
            )
    except SettingsError as exc:
        raise CliError(str(exc)) from None
    return settings


def run(args: argparse.Namespace) -> int:
    from app.commands.serve import base_url, bind, make_server, refuse_open_bind
    from app.fleet.app import create_fleet_app

    if args.max_epcs < 1:
        raise CliError("--max-epcs must be at least 1")
    settings = load(args)
    refuse_open_bind(settings)  # the same safe default as `serve`: no open port beyond loopback unasked
    logging.getLogger().setLevel(settings.log_level.upper())
    logging.getLogger("gmqtt").setLevel(logging.WARNING)  # it logs every CONNACK and SUBACK at INFO
    sock = bind(settings.http.host, settings.http.port)
    print(base_url(sock), flush=True)
    log.info(
        "rfid-pose fleet on %s (docs at %s/docs), broker %s",
        base_url(sock),
        base_url(sock),
        settings.mqtt.url,
    )
    server = make_server(create_fleet_app(settings, subscribe_qos=args.qos, max_epcs=args.max_epcs), settings)
    server.run(sockets=[sock])
    if not server.started:
        raise CliError("the fleet view did not start; see the log above")
    return 0
