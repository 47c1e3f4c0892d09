"""`create_fleet_app(settings)`: the fleet view as a FastAPI app; its lifespan owns the broker
subscription. The pose store, hub, middleware (token, metrics, the fast `GET /pose/<hex>` path) and
the websocket route are the station's own, so a client cannot tell a fleet answer from a station's
but by `station`."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from app import __version__
from app.fleet.routes import router as fleet_router
from app.fleet.subscriber import FleetSubscriber
from app.fleet.view import FleetView
from app.mqtt.broker import broker_from_settings
from app.service import memory
from app.service.hub import Hub
from app.service.metrics import ServiceMetrics, counter, gauge, labelled_counter
from app.service.middleware import ServiceMiddleware
from app.service.pose_store import StoredPose
from app.service.problems import install_problem_handlers
from app.service.routes import metrics, ws
from app.service.service import Service
from app.settings import Settings, SettingsError

log = logging.getLogger(__name__)


@dataclass
class Fleet:
    view: FleetView
    subscriber: FleetSubscriber
    started: float = field(default_factory=time.monotonic)


def _collect(fleet: Fleet, hub: Hub) -> Iterator[Any]:
    view, sub = fleet.view, fleet.subscriber
    yield gauge("mqtt_connected", "1 while connected to the MQTT broker", int(sub.connected))
    yield counter("mqtt_connects", "connections to the MQTT broker", sub.connects)
    yield counter("fleet_messages_received", "MQTT messages received", view.received)
    yield counter("fleet_messages_unchanged", "messages repeating what the view holds", view.unchanged)
    yield counter("fleet_messages_superseded", "poses older than another station's", view.superseded)
    yield counter(
        "fleet_messages_reserialised",
        "poses only pydantic's lenient JSON mode accepted, or naming another station: stored re-serialised",
        view.reserialised,
    )
    yield labelled_counter("fleet_messages_rejected", "bad messages by kind", "kind", dict(view.rejected))
    yield gauge("fleet_stations", "stations seen", len(view.stations))
    yield gauge(
        "fleet_stations_online", "stations online", sum(s.state == "online" for s in view.stations.values())
    )
    yield gauge("poses_stored", "EPCs in the pose store", len(view.store))
    st = hub.stats
    yield gauge("ws_clients", "websocket clients connected", st.clients)
    yield counter("ws_messages_delivered", "pose messages written to websockets", st.delivered)
    yield counter("ws_messages_conflated", "undelivered poses replaced by a newer one", st.conflated)
    yield counter("ws_closed_slow", "websocket clients closed for lagging (1013)", st.closed_slow)


def create_fleet_app(settings: Settings, *, subscribe_qos: int = 0, max_epcs: int = 250_000) -> FastAPI:
    """A new fleet view over the broker of `settings.mqtt.url` (SettingsError when it is unset).

    `subscribe_qos` 0 by default: while connected, TCP delivers every message in order anyway, and
    after a broken connection the retained messages replayed on resubscribing are the stations' final
    state; QoS 1 would add one PUBACK (a send() system call) per received message, about half of
    the fleet view's CPU per message in benchmarks/bench_fleet.py. `max_epcs` bounds the pose store
    (about 2 KB per EPC; past it the longest-departed EPCs are forgotten first)."""
    if settings.mqtt.url is None:
        raise SettingsError(
            "the fleet view needs a broker: give --mqtt mqtt://host:1883 (or RFID_POSE_MQTT__URL)"
        )
    metrics_ = ServiceMetrics()
    hub = Hub(max_lag_s=settings.ws.max_lag_s, max_pending=settings.ws.max_pending)

    def on_change(stored: StoredPose) -> None:
        assert stored.pose.epc is not None
        hub.publish(stored.pose.epc, stored.json.decode())

    view = FleetView(settings.mqtt.topic_prefix, max_epcs=max_epcs, on_change=on_change)
    subscriber = FleetSubscriber(broker_from_settings(settings.mqtt), view, qos=subscribe_qos)
    fleet = Fleet(view, subscriber)
    svc = Service(settings=settings, store=view.store, hub=hub, metrics=metrics_)
    metrics_.add_collector(lambda: _collect(fleet, hub))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub.start()
        await subscriber.start()
        # The fleet is one event loop taking every station's messages: a loop that falls behind shows
        # here first (rfid_pose_event_loop_lag_seconds), as on a station.
        lag = asyncio.create_task(metrics_.watch_loop_lag(), name="loop lag")
        log.info("fleet view: stations under %s/ on %s", settings.mqtt.topic_prefix, subscriber.broker.where)
        memory.freeze_startup_objects()  # as a station does: full collections skip what start-up made
        try:
            yield
        finally:
            lag.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await lag
            await subscriber.stop()
            await hub.close()
            log.info("fleet view stopped")

    app = FastAPI(
        title="rfid-pose fleet",
        version=__version__,
        description=(
            "Every station's poses, read from an MQTT broker (SPEC §14): the newest pose of each EPC from "
            "any station, with `station`. Same Pose JSON and RFC 9457 problem bodies as a station."
        ),
        lifespan=lifespan,
    )
    app.state.service = svc
    app.state.fleet = fleet
    install_problem_handlers(app)
    app.include_router(fleet_router)
    for module in (metrics, ws):
        app.include_router(module.router)
    from app.service.app import STATIC_DIR

    if STATIC_DIR.is_dir():
        from fastapi.staticfiles import StaticFiles

        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    token = settings.api_token.get_secret_value() if settings.api_token is not None else None
    app.add_middleware(
        ServiceMiddleware,
        token=token,
        max_body_bytes=64_000,
        metrics=metrics_,
        lookup=lambda epc: found.json if (found := view.store.get(epc)) is not None else None,
    )
    if settings.http.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.http.cors_origins,
            allow_methods=["GET"],
            allow_headers=["Authorization", "Content-Type"],
        )
    return app
