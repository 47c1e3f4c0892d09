"""The fleet benchmark's load publisher (benchmarks/mqtt_load.py) speaks MQTT a real Mosquitto
accepts: every QoS 1 PUBLISH is acknowledged, the messages are retained, and the fleet view's own
subscriber (gmqtt) reads them back as the poses sent."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from app.fleet.subscriber import FleetSubscriber
from app.fleet.view import FleetView
from app.models import Pose
from app.mqtt.broker import BrokerConfig
from app.service.schemas import EXAMPLE_POSE

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mosquitto_broker import MOSQUITTO, Mosquitto
from mqtt_load import connect

pytestmark = [
    pytest.mark.timeout(60),
    pytest.mark.skipif(not Path(MOSQUITTO).exists(), reason="Debian's mosquitto is not installed"),
]

EPCS = ["354A57182C246FFFFFFFFFF0", "354A57182C246FFFFFFFFFF1"]


def pose(epc: str, frame: int) -> bytes:
    return (
        Pose.model_validate({**EXAMPLE_POSE, "epc": epc, "frame": frame, "station": "s1"})
        .model_dump_json()
        .encode()
    )


@pytest.mark.parametrize("qos", [0, 1])
async def test_published_poses_are_acknowledged_retained_and_read_by_the_fleet_subscriber(tmp_path, qos):
    broker = Mosquitto(tmp_path).start()
    try:
        station = await connect("127.0.0.1", broker.port, "load-test", qos)
        topics = [f"rfid-pose/s1/pose/{e}" for e in EPCS]
        station.publish([(topics[0], pose(EPCS[0], 1)), (topics[1], pose(EPCS[1], 1))])
        station.publish([(topics[0], pose(EPCS[0], 2))])  # the newest is what is retained
        await station.disconnect()
        assert station.sent == 3 and station.acked == (3 if qos else 0)

        both = asyncio.Event()
        view = FleetView("rfid-pose", on_change=lambda _: len(view.store) >= 2 and both.set())
        sub = FleetSubscriber(BrokerConfig.from_url(broker.url), view, qos=0)
        await sub.start()
        try:
            async with asyncio.timeout(20):
                await both.wait()
        finally:
            await sub.stop()
        got = {e: view.store.get(e) for e in EPCS}
        assert got[EPCS[0]] is not None and got[EPCS[0]].json == pose(EPCS[0], 2)
        assert got[EPCS[1]] is not None and got[EPCS[1]].json == pose(EPCS[1], 1)
        assert not view.rejected
    finally:
        broker.stop()
