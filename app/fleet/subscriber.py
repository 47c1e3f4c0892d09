"""The fleet view's broker connection: subscribes `{prefix}/+/pose/+` and `{prefix}/+/status` and
hands every message to `FleetView.ingest` as it is parsed.

gmqtt, not aiomqtt (which the station publishes with): the fleet view is the one place that takes
every station's messages, and gmqtt's asyncio-protocol client spends about 13 µs of CPU per received
message here against paho-mqtt's (under aiomqtt) 73 µs (benchmarks/bench_fleet.py's broker-only
run). Messages are handled in gmqtt's callback, in the event loop, with no queue in between: memory
does not grow with the message rate. The first connection is retried with back-off until it
succeeds (the view serves what it has, `/readyz` says 503 meanwhile); after that gmqtt reconnects by
itself and each CONNACK subscribes again, so a restarted broker's retained messages come back.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from typing import Any

from gmqtt import Client as GmqttClient
from gmqtt.mqtt.constants import MQTTv311

from app.fleet.view import FleetView
from app.mqtt.broker import BrokerConfig
from app.mqtt.topics import pose_filter, status_filter

log = logging.getLogger(__name__)


class FleetSubscriber:
    def __init__(
        self,
        broker: BrokerConfig,
        view: FleetView,
        *,
        qos: int = 1,
        reconnect_delay_s: float = 2.0,
        backoff_s: tuple[float, float] = (0.5, 30.0),
    ) -> None:
        self.broker = broker
        self.view = view
        self.qos = qos
        self.reconnect_delay_s = reconnect_delay_s
        self.backoff_s = backoff_s
        self.connected = False
        self.connects = 0
        self.disconnects = 0
        self.last_error: str | None = None
        self.since = time.monotonic()  # when `connected` last changed
        self.client_id = f"rfid-pose-fleet-{uuid.uuid4().hex[:12]}"
        self._client: GmqttClient | None = None
        self._task: asyncio.Task[None] | None = None

    def _on_connect(self, client: Any, flags: Any, rc: Any, properties: Any) -> None:
        self.connected = True
        self.connects += 1
        self.since = time.monotonic()
        # Statuses first: the broker sends each subscription's retained messages as it takes it, so
        # every station's online/offline is known before its retained poses are ranked by it (a box
        # carried between stations), and `/stations` never shows a posing station as unknown.
        client.subscribe(status_filter(self.view.prefix), qos=self.qos)
        client.subscribe(pose_filter(self.view.prefix), qos=self.qos)
        log.info(
            "fleet: connected to %s, subscribed to %s and %s (QoS %d)",
            self.broker.where,
            status_filter(self.view.prefix),
            pose_filter(self.view.prefix),
            self.qos,
        )

    def _on_disconnect(self, client: Any, packet: Any, exc: Any = None) -> None:
        if self.connected:
            self.disconnects += 1
            self.since = time.monotonic()
            log.warning(
                "fleet: lost the broker %s; reconnecting every %.0f s",
                self.broker.where,
                self.reconnect_delay_s,
            )
        self.connected = False

    def _on_message(self, client: Any, topic: str, payload: bytes, qos: int, properties: Any) -> int:
        self.view.ingest(topic, payload)
        return 0  # PUBACK reason: success

    async def start(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._connect_loop(), name="fleet mqtt connect")

    async def _connect_loop(self) -> None:
        delay = self.backoff_s[0]
        while True:
            client = GmqttClient(self.client_id, clean_session=True)
            client.on_connect = self._on_connect
            client.on_disconnect = self._on_disconnect
            client.on_message = self._on_message
            client.set_config({"reconnect_retries": -1, "reconnect_delay": self.reconnect_delay_s})
            if self.broker.username:
                client.set_auth_credentials(self.broker.username, self.broker.password)
            try:
                async with asyncio.timeout(self.broker.timeout_s):
                    await client.connect(
                        self.broker.host,
                        self.broker.port,
                        ssl=self.broker.tls_context() or False,
                        keepalive=self.broker.keepalive_s,
                        version=MQTTv311,
                    )
                self._client = client
                return
            except Exception as exc:  # OSError, TimeoutError, gmqtt's MQTTConnectError...: logged, retried
                self.last_error = str(exc) or type(exc).__name__
                log.warning(
                    "fleet: cannot connect to %s: %s; retrying in %.1f s",
                    self.broker.where,
                    self.last_error,
                    delay,
                )
                with contextlib.suppress(Exception):
                    client.stop_reconnect()
                    await client.disconnect()
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.backoff_s[1])

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._client is not None:
            with contextlib.suppress(Exception):  # a broker that is gone cannot be told goodbye
                async with asyncio.timeout(3):
                    await self._client.disconnect()
            self._client = None
        self.connected = False
