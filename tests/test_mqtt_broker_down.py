"""A broker that is down or never answers stalls nothing: the real orchestrator poses a box, REST and
the websocket answer, the outbox stays within its bound (newest wins, drops counted in /metrics), and
once a real broker is there every pose held is published, retained. Bad MQTT settings stop `serve`
and `fleet` with one line before anything starts."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import aiomqtt
import pytest
from mosquitto_broker import MOSQUITTO, Mosquitto, free_port
from service_doubles import REPO, THESIS_EPC, build_test_app, catalogue, running, service_settings, wait_for

from app.models import Pose
from app.service.schemas import EXAMPLE_POSE

pytestmark = pytest.mark.timeout(120)


@contextlib.asynccontextmanager
async def black_hole() -> AsyncIterator[int]:
    """A TCP port that accepts connections and never says a word (a hung broker)."""
    held: list[asyncio.StreamWriter] = []

    async def accept(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        held.append(writer)

    server = await asyncio.start_server(accept, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1]
    finally:
        for w in held:
            w.close()
        server.close()
        await server.wait_closed()


def metric(text: str, name: str) -> float:
    m = re.search(rf"^rfid_pose_{name}(?:_total)? ([0-9.e+-]+)$", text, re.M)
    assert m, f"{name} not in /metrics"
    return float(m.group(1))


def fake_pose(i: int) -> Pose:
    return Pose.model_validate({**EXAMPLE_POSE, "epc": f"{i:024X}", "frame": i})


@pytest.mark.parametrize("broker", ["refused", "silent"])
async def test_a_broker_that_is_down_or_silent_stalls_neither_posing_nor_rest_and_the_outbox_stays_bounded(
    broker,
):
    async with black_hole() as silent_port:
        port = free_port() if broker == "refused" else silent_port
        settings = service_settings(mqtt={"url": f"mqtt://127.0.0.1:{port}", "outbox_max": 3})
        app, poller, world = build_test_app(settings)
        world.put(catalogue()[THESIS_EPC])
        async with running(app) as client:
            poller.push([THESIS_EPC])

            async def posed() -> bool:
                r = await client.get(f"/pose/{THESIS_EPC}")
                return r.status_code == 200 and r.json()["status"] == "ok"

            await wait_for(posed, timeout_s=60)  # the pose core ran although the broker never answered
            store = app.state.service.store
            for i in range(1, 11):
                store.put(fake_pose(i))
            store.put(
                fake_pose(10).model_copy(update={"P": [1.0, 2.0, 3.0]})
            )  # a newer pose of a waiting EPC
            text = (await client.get("/metrics")).text
            assert metric(text, "mqtt_connected") == 0
            assert metric(text, "mqtt_outbox") == 3 and metric(text, "mqtt_outbox_max") == 3
            assert metric(text, "mqtt_outbox_dropped") >= 8  # 12 changes, 3 kept; the outbox is bounded
            waiting = dict(app.state.mqtt.outbox.peek_all())
            assert json.loads(waiting[f"rfid-pose/{settings.station}/pose/{10:024X}"])["P"] == [1.0, 2.0, 3.0]
            r = await client.get(f"/pose/{THESIS_EPC}")
            assert r.status_code == 200 and r.json()["station"] is None  # a station's own API: no station


@pytest.mark.skipif(not Path(MOSQUITTO).exists(), reason="Debian's mosquitto is not installed")
async def test_a_broker_that_comes_up_late_gets_every_pose_held_retained(tmp_path):
    port = free_port()
    settings = service_settings(mqtt={"url": f"mqtt://127.0.0.1:{port}"}, station="late-broker")
    app, _, _ = build_test_app(settings)
    app.state.mqtt.backoff_s = (0.1, 0.5)
    async with running(app):
        store = app.state.service.store
        for i in range(1, 6):
            store.put(fake_pose(i))
        broker = Mosquitto(tmp_path, port=port).start()
        try:
            await wait_for(lambda: app.state.mqtt.published >= 6, timeout_s=30)  # online + 5 poses
            got: dict[str, dict] = {}
            async with aiomqtt.Client("127.0.0.1", port) as sub:
                await sub.subscribe("rfid-pose/late-broker/#", qos=1)
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(2):
                        async for msg in sub.messages:
                            if msg.retain:
                                got[str(msg.topic)] = json.loads(bytes(msg.payload))  # type: ignore[arg-type]
            assert got["rfid-pose/late-broker/status"]["state"] == "online"
            for i in range(1, 6):
                assert got[f"rfid-pose/late-broker/pose/{i:024X}"]["station"] == "late-broker"
        finally:
            broker.stop()


@pytest.mark.parametrize(
    ("command", "env", "says"),
    [
        (["serve", "--port", "0"], {"RFID_POSE_MQTT__URL": "tcp://broker:1883"}, "RFID_POSE_MQTT__URL: "),
        (
            ["serve", "--port", "0"],
            {"RFID_POSE_MQTT__URL": "mqtt://b", "RFID_POSE_MQTT__QOS": "7"},
            "RFID_POSE_MQTT__QOS: ",
        ),
        (["serve", "--port", "0"], {"RFID_POSE_STATION": "shelf 1"}, "RFID_POSE_STATION: "),
        (["fleet", "--port", "0", "--mqtt", "mqtt://broker:port"], {}, "RFID_POSE_MQTT__URL: "),
        (["fleet", "--port", "0"], {}, "needs a broker"),
    ],
)
def test_bad_mqtt_settings_stop_serve_and_fleet_with_one_line(command, env, says):
    clean = {k: v for k, v in os.environ.items() if not k.startswith("RFID_POSE_")}
    proc = subprocess.run(
        [sys.executable, "-m", "app", *command],
        cwd=REPO,
        env={**clean, "RFID_POSE_READER__URL": "/dev/null", **env},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    problems = [line for line in proc.stderr.splitlines() if says in line]
    assert len(problems) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
