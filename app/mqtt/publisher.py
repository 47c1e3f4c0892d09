"""A station's poses and status on an MQTT broker (SPEC §14), fed by pose-store changes like the hub.

`offer(stored)` is called from the pose store's change callback and never waits: it renders the pose
(with `station`) into the bounded outbox (newest per topic wins) and wakes the sender task. The
sender owns the one broker connection: it connects (with the `offline` will, retained), publishes
`online` and then every pose the store holds, retained — so a broker that restarted without
persistence is made true again — and then sends what the outbox gets, in order. When the broker
is down, slow or restarts, only the sender waits; it reconnects with exponential back-off (0.5 s
doubling to 30 s, with jitter) while posing, REST and websockets go on. A clean stop sends what is
still waiting, then `offline`, then DISCONNECT (which the broker does not answer with the will).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
from collections.abc import Callable, Iterable, Iterator
from datetime import UTC, datetime
from typing import Any

import aiomqtt

from app.mqtt.broker import BrokerConfig, broker_from_settings
from app.mqtt.outbox import Outbox
from app.mqtt.topics import offline_payload, online_payload, pose_topic, status_topic
from app.service.metrics import counter, gauge
from app.service.pose_store import StoredPose

log = logging.getLogger(__name__)


class MqttPublisher:
    def __init__(
        self,
        broker: BrokerConfig,
        *,
        station: str,
        prefix: str,
        qos: int,
        snapshot: Callable[[], Iterable[StoredPose]],
        outbox_max: int = 10_000,
        backoff_s: tuple[float, float] = (0.5, 30.0),
        stop_timeout_s: float = 5.0,
    ) -> None:
        self.broker = broker
        self.station = station
        self.prefix = prefix
        self.qos = qos
        self.snapshot = snapshot
        self.outbox = Outbox(outbox_max)
        self.backoff_s = backoff_s
        self.stop_timeout_s = stop_timeout_s
        self.status_topic = status_topic(prefix, station)
        self.connected = False
        self.connects = 0
        self.connect_failures = 0
        self.published = 0
        self.last_error: str | None = None
        self._wake = asyncio.Event()
        self._stopping = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    # -- fed by the pose store --------------------------------------------------------------------

    def render(self, stored: StoredPose) -> tuple[str, bytes]:
        epc = stored.pose.epc
        assert epc is not None
        body = stored.pose.model_copy(update={"station": self.station}).model_dump_json().encode()
        return pose_topic(self.prefix, self.station, epc), body

    def offer(self, stored: StoredPose) -> None:
        """Queue a changed pose for the broker; never blocks (the outbox is bounded)."""
        if stored.pose.epc is None:
            return
        topic, body = self.render(stored)
        self.outbox.put(topic, body)
        self._wake.set()

    # -- lifecycle --------------------------------------------------------------------------------

    async def start(self) -> None:
        if self._task is None:
            self._stopping.clear()
            self._task = asyncio.create_task(self._run(), name=f"mqtt publisher {self.broker.where}")
            log.info(
                "MQTT: publishing as station %r to %s under %s/ (QoS %d)",
                self.station,
                self.broker.where,
                self.prefix,
                self.qos,
            )

    async def stop(self) -> None:
        """Flush, say `offline`, disconnect; bounded by `stop_timeout_s` (then the will says it)."""
        task, self._task = self._task, None
        if task is None:
            return
        self._stopping.set()
        self._wake.set()
        try:
            async with asyncio.timeout(self.stop_timeout_s):
                await asyncio.shield(task)
        except TimeoutError:
            log.warning("MQTT: no clean goodbye to %s within %.0f s", self.broker.where, self.stop_timeout_s)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self.connected = False

    # -- the sender -------------------------------------------------------------------------------

    async def _run(self) -> None:
        delay = self.backoff_s[0]
        while not self._stopping.is_set():
            will = aiomqtt.Will(self.status_topic, offline_payload(), qos=self.qos, retain=True)
            try:
                async with self.broker.client(f"rfid-pose-{self.station}", will=will) as client:
                    self.connected = True
                    self.connects += 1
                    delay = self.backoff_s[0]
                    log.info("MQTT: connected to %s (connection %d)", self.broker.where, self.connects)
                    await self._sync(client)
                    await _until_disconnected(client, self._drain(client))
                    await client.publish(
                        self.status_topic, offline_payload(datetime.now(UTC)), qos=self.qos, retain=True
                    )
                    self.published += 1
                    log.info("MQTT: station %r offline (clean shutdown)", self.station)
                    return
            except aiomqtt.MqttError as exc:
                self.connected = False
                self.connect_failures += 1
                self.last_error = str(exc) or type(exc).__name__
                log.warning(
                    "MQTT: %s: %s; retrying in %.1f s (%d poses waiting)",
                    self.broker.where,
                    self.last_error,
                    delay,
                    len(self.outbox),
                )
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(delay * random.uniform(0.8, 1.2)):
                    await self._stopping.wait()
            delay = min(delay * 2, self.backoff_s[1])

    async def _sync(self, client: aiomqtt.Client) -> None:
        """`online`, then every pose held, retained: the broker's state is ours again."""
        self.outbox.clear()  # what waited is older than (or equal to) the snapshot below
        held = list(self.snapshot())
        await client.publish(self.status_topic, online_payload(datetime.now(UTC)), qos=self.qos, retain=True)
        self.published += 1
        for stored in held:
            if stored.pose.epc is None:
                continue
            topic, body = self.render(stored)
            await client.publish(topic, body, qos=self.qos, retain=True)
            self.published += 1
        log.info("MQTT: station %r online, %d poses republished", self.station, len(held))

    async def _drain(self, client: aiomqtt.Client) -> None:
        """Send the outbox as it fills, until a stop is asked for (then send what is left)."""
        while True:
            item = self.outbox.take()
            if item is None:
                if self._stopping.is_set():
                    return
                self._wake.clear()
                await self._wake.wait()
                continue
            topic, body = item
            await client.publish(topic, body, qos=self.qos, retain=True)
            self.published += 1

    # -- /metrics ---------------------------------------------------------------------------------

    def collect(self) -> Iterator[Any]:
        yield gauge("mqtt_connected", "1 while connected to the MQTT broker", int(self.connected))
        yield counter("mqtt_connects", "successful connections to the MQTT broker", self.connects)
        yield counter(
            "mqtt_connect_failures", "connections to the broker that failed or broke", self.connect_failures
        )
        yield counter("mqtt_messages_published", "messages handed to the broker", self.published)
        yield gauge("mqtt_outbox", "messages waiting for the broker", len(self.outbox))
        yield gauge(
            "mqtt_outbox_max", "bound of the outbox (RFID_POSE_MQTT__OUTBOX_MAX)", self.outbox.max_entries
        )
        yield counter(
            "mqtt_outbox_conflated", "waiting poses replaced by a newer one", self.outbox.stats.conflated
        )
        yield counter(
            "mqtt_outbox_dropped",
            "waiting messages dropped because the outbox was full",
            self.outbox.stats.dropped,
        )


async def _until_disconnected(client: aiomqtt.Client, work: Any) -> None:
    """Run `work`; raise MqttError as soon as the connection drops, even while `work` idles (an idle
    publisher would otherwise notice a restarted broker only at its next pose change)."""

    async def watch() -> None:
        async for _ in client.messages:  # nothing is subscribed; it raises MqttError on disconnect
            pass

    worker = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(watch())
    try:
        await asyncio.wait((worker, watcher), return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (worker, watcher):
            task.cancel()
        for task in (worker, watcher):
            with contextlib.suppress(asyncio.CancelledError):
                await task  # re-raises MqttError (or whatever stopped it)


def publisher_from_settings(
    settings: Any, snapshot: Callable[[], Iterable[StoredPose]]
) -> MqttPublisher | None:
    """The station's publisher, or None when `RFID_POSE_MQTT__URL` is unset (MQTT off)."""
    m = settings.mqtt
    if m.url is None:
        return None
    return MqttPublisher(
        broker_from_settings(m),
        station=settings.station,
        prefix=m.topic_prefix,
        qos=m.qos,
        snapshot=snapshot,
        outbox_max=m.outbox_max,
    )
