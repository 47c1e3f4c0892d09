"""The fleet view's broker connection against a real Mosquitto (tests/mosquitto_broker.py): what a
fleet view that starts after the stations learns from their retained messages, and in which order."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import aiomqtt
import pytest
from mosquitto_broker import MOSQUITTO, Mosquitto
from test_mqtt_outbox_and_view import pose_json

from app.fleet.subscriber import FleetSubscriber
from app.fleet.view import FleetView
from app.mqtt.broker import BrokerConfig

pytestmark = [
    pytest.mark.timeout(60),
    pytest.mark.skipif(not Path(MOSQUITTO).exists(), reason="needs mosquitto"),
]

EPCS = [f"3034257BF7{n:014X}" for n in range(12)]


async def test_a_late_fleet_view_knows_each_station_before_its_retained_poses(tmp_path):
    # Each station's retained status was published before its poses; the fleet view subscribes
    # later and gets the broker's retained messages subscription by subscription. A pose ranked while
    # its station is still unknown loses to an older one from an online station (a box carried from
    # one shelf to the next) and `/stations` would show a posing station as unknown.
    broker = Mosquitto(tmp_path).start()
    try:
        async with aiomqtt.Client("127.0.0.1", broker.port, identifier="test-stations") as c:
            for i, epc in enumerate(EPCS):
                station = f"st-{i % 3}"
                if i < 3:
                    status = {"state": "online", "since": "2026-12-16T10:00:00Z"}
                    await c.publish(f"rfid-pose/{station}/status", json.dumps(status), qos=1, retain=True)
                body = json.loads(pose_json(station))
                body["epc"] = epc
                await c.publish(f"rfid-pose/{station}/pose/{epc}", json.dumps(body), qos=1, retain=True)
        seen: list[tuple[str, str]] = []
        all_in = asyncio.Event()
        view: FleetView

        def on_change(stored):  # the station's state as each pose is adopted
            station = stored.pose.station
            seen.append((station, view.stations[station].state))
            if len(seen) == len(EPCS):
                all_in.set()

        view = FleetView("rfid-pose", on_change=on_change)
        sub = FleetSubscriber(BrokerConfig.from_url(broker.url), view, qos=1)
        await sub.start()
        try:
            await asyncio.wait_for(all_in.wait(), 30)
        finally:
            await sub.stop()
        assert sorted(s for s, _ in seen) == sorted(f"st-{i % 3}" for i in range(len(EPCS)))
        assert {state for _, state in seen} == {"online"}, seen
    finally:
        broker.stop()
