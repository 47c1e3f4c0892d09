"""The fleet page (`rfid-pose fleet` serves app/static/fleet.html at `/`), in Debian's headless
Chromium: stations and their boxes from a private Mosquitto, updated live over the websocket. The
fleet view runs in process (uvicorn on loopback), fed by real MQTT messages published with paho."""

from __future__ import annotations

import json
from pathlib import Path

import paho.mqtt.publish as publish
import pytest
from mosquitto_broker import MOSQUITTO, Mosquitto
from service_doubles import CARTON_EPC, THESIS_EPC, ServerThread
from test_dashboard_browser import CHROMIUM, CHROMIUM_ARGS, _browser_or_skip

from app.fleet.app import create_fleet_app
from app.models import Pose
from app.service.schemas import EXAMPLE_POSE
from app.settings import Settings

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(not Path(MOSQUITTO).exists(), reason="Debian's mosquitto is not installed"),
]


def pose(epc: str, station: str, *, present: bool = True) -> bytes:
    return (
        Pose.model_validate({**EXAMPLE_POSE, "epc": epc, "station": station, "present": present})
        .model_dump_json()
        .encode()
    )


def test_the_fleet_page_lists_every_station_with_its_boxes_and_follows_a_departure(tmp_path):
    sync_playwright = _browser_or_skip()
    broker = Mosquitto(tmp_path).start()
    try:
        port = broker.port
        publish.multiple(
            [
                {
                    "topic": "rfid-pose/shelf-a/status",
                    "payload": b'{"state": "online", "since": "2026-01-01T00:00:00Z"}',
                    "qos": 1,
                    "retain": True,
                },
                {
                    "topic": "rfid-pose/shelf-b/status",
                    "payload": b'{"state": "offline"}',
                    "qos": 1,
                    "retain": True,
                },
                {
                    "topic": f"rfid-pose/shelf-a/pose/{THESIS_EPC}",
                    "payload": pose(THESIS_EPC, "shelf-a"),
                    "qos": 1,
                    "retain": True,
                },
                {
                    "topic": f"rfid-pose/shelf-b/pose/{CARTON_EPC}",
                    "payload": pose(CARTON_EPC, "shelf-b"),
                    "qos": 1,
                    "retain": True,
                },
            ],
            hostname="127.0.0.1",
            port=port,
        )
        settings = Settings(mqtt={"url": broker.url})
        with ServerThread(create_fleet_app(settings)) as server, sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page()
                errors: list[str] = []
                page.on("pageerror", lambda exc: errors.append(str(exc)))
                page.goto(server.url + "/")
                a_row = f'.station[data-station="shelf-a"] tr[data-epc="{THESIS_EPC}"]'
                b_row = f'.station[data-station="shelf-b"] tr[data-epc="{CARTON_EPC}"]'
                page.wait_for_selector(a_row, timeout=30_000)
                page.wait_for_selector(b_row, timeout=30_000)
                page.wait_for_selector(
                    '.station[data-station="shelf-b"][data-state="offline"]', timeout=30_000
                )
                assert page.get_attribute('.station[data-station="shelf-a"]', "data-state") == "online"
                assert "yes" in page.inner_text(a_row)
                # The box leaves shelf-a: the page follows over the websocket.
                publish.single(
                    f"rfid-pose/shelf-a/pose/{THESIS_EPC}",
                    pose(THESIS_EPC, "shelf-a", present=False),
                    qos=1,
                    retain=True,
                    hostname="127.0.0.1",
                    port=port,
                )
                page.wait_for_function(
                    "s => { const r = document.querySelector(s); return r && r.innerText.includes('gone'); }",
                    arg=a_row,
                    timeout=30_000,
                )
                assert page.get_attribute("body", "data-ws") == "open"
                assert not errors, errors
                state = json.loads(page.evaluate("JSON.stringify(window.rfidFleet.state.stations)"))
                assert {s["station"]: s["state"] for s in state} == {
                    "shelf-a": "online",
                    "shelf-b": "offline",
                }
            finally:
                browser.close()
    finally:
        broker.stop()
