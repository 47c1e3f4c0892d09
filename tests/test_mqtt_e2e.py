"""SPEC §14 across real processes and a real broker: a private Mosquitto (Debian's, on a free loopback
port, no persistence), two stations (`rfid-pose reader-sim` on a pty + `rfid-pose serve` with the
synthetic camera rendering that station's box), `rfid-pose fleet`, and plain MQTT clients (aiomqtt)
as late subscribers. In order, on one set of processes: retained poses and `online` reach a
subscriber that comes late; the fleet view answers for both stations' boxes over REST and the
websocket; a departure is published as the last pose with `present: false`; a broker restart (which
loses every retained message) is repaired by the stations' republish; a clean stop says `offline`;
SIGKILL leaves it to the will."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiomqtt
import httpx
import pytest
import websockets
from mosquitto_broker import MOSQUITTO, Mosquitto
from service_doubles import CARTON_EPC, PML_STORE, THESIS_EPC
from test_e2e_service import Proc

from app.pose.dims import Dims
from app.sim.world import WorldBox, save_scene

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.slow,
    pytest.mark.skipif(
        not Path(MOSQUITTO).exists(), reason="Debian's mosquitto is not installed (.ci/run does)"
    ),
]

PREFIX = "rfid-pose"
BOXES = {
    "shelf-a": WorldBox(
        THESIS_EPC, Dims.sorted(254.0, 127.0, 50.8), side_up=1, phi_deg=20.0, x=200.0, y=150.0
    ),
    "shelf-b": WorldBox(
        CARTON_EPC, Dims.sorted(152.0, 102.0, 76.0), side_up=1, phi_deg=30.0, x=203.0, y=152.0
    ),
}


class Station:
    def __init__(self, name: str, box: WorldBox, broker: Mosquitto, store_url: str, tmp: Path) -> None:
        self.name = name
        self.epc = box.epc
        scene = tmp / f"{name}.json"
        save_scene(scene, [box])
        self.sim = Proc(
            "reader-sim", "--protocol", "r2000", "--pty", "--seed", "1", "--tag", f"{box.epc}:1", stdin=True
        )
        pty = self.sim.first_line()
        self.service = Proc(
            "serve",
            "--port",
            "0",
            env={
                "RFID_POSE_READER__URL": pty,
                "RFID_POSE_READER__POLL_INTERVAL_S": "0.05",
                "RFID_POSE_PML__URL_TEMPLATE": store_url + "/{epc}.xml",
                "RFID_POSE_CAMERA__SOURCE": f"synthetic:{scene}",
                "RFID_POSE_POSE__REPOSE_INTERVAL_S": "0",
                "RFID_POSE_MQTT__URL": broker.url,
                "RFID_POSE_MQTT__KEEPALIVE_S": "5",
                "RFID_POSE_STATION": name,
            },
        )
        self.url = self.service.first_line()


async def retained(broker: Mosquitto, topic_filter: str, *, settle_s: float = 1.5) -> dict[str, Any]:
    """The retained messages under `topic_filter` a new subscriber gets: topic -> decoded JSON."""
    got: dict[str, Any] = {}
    async with aiomqtt.Client("127.0.0.1", broker.port, identifier=f"late-{os.getpid()}") as client:
        await client.subscribe(topic_filter, qos=1)
        try:
            async with asyncio.timeout(settle_s):
                async for msg in client.messages:
                    if not msg.retain:
                        continue  # published live while we listen: not what the broker kept
                    got[str(msg.topic)] = json.loads(bytes(msg.payload)) if msg.payload else None  # type: ignore[arg-type]
        except TimeoutError:
            pass
    return got


async def until(predicate: Any, timeout_s: float = 60.0, what: str = "condition") -> Any:
    """Poll `predicate` (async) until truthy: a safety net against hangs, not a speed check."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    last: Any = None
    while loop.time() < deadline:
        try:
            last = await predicate()
        except (httpx.TransportError, aiomqtt.MqttError) as exc:
            last = exc
        if last and not isinstance(last, Exception):
            return last
        await asyncio.sleep(0.2)
    raise AssertionError(f"{what} not met within {timeout_s} s (last: {last!r})")


@pytest.fixture(scope="module")
def fleet_world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("mqtt")
    broker = Mosquitto(tmp).start()
    procs: list[Proc] = []
    stations: dict[str, Station] = {}
    try:
        store = Proc("pml-store", "--dir", str(PML_STORE), "--port", "0")
        procs.append(store)
        store_url = store.first_line()
        for name, box in BOXES.items():
            st = Station(name, box, broker, store_url, tmp)
            stations[name] = st
            procs += [st.sim, st.service]
        yield {"broker": broker, "stations": stations, "tmp": tmp}
    finally:
        for p in reversed(procs):
            p.stop(
                signal.SIGKILL
                if p.popen.poll() is None and "reader-sim" not in p.popen.args
                else signal.SIGINT
            )
        broker.stop()


async def station_pose_ok(st: Station) -> Any:
    async with httpx.AsyncClient(base_url=st.url, timeout=10) as c:
        r = await c.get(f"/pose/{st.epc}")
        return r.status_code == 200 and r.json()["status"] == "ok" and r.json()


async def test_retained_poses_and_status_reach_a_late_subscriber_and_the_fleet_view_answers(fleet_world):
    broker, stations = fleet_world["broker"], fleet_world["stations"]
    posed = {
        name: await until(lambda st=st: station_pose_ok(st), 120, f"{name} posed")
        for name, st in stations.items()
    }

    # A subscriber that comes after the fact gets each station's pose and status, retained.
    async def all_retained() -> Any:
        got = await retained(broker, f"{PREFIX}/#")
        want = {f"{PREFIX}/{n}/pose/{st.epc}" for n, st in stations.items()} | {
            f"{PREFIX}/{n}/status" for n in stations
        }
        return want <= set(got) and got

    got = await until(all_retained, 60, "retained poses and statuses")
    for name, st in stations.items():
        pose = got[f"{PREFIX}/{name}/pose/{st.epc}"]
        assert pose["station"] == name and pose["epc"] == st.epc and pose["present"] is True
        assert pose["P"] == posed[name]["P"] and pose["R"] == posed[name]["R"]  # the station's own pose
        status = got[f"{PREFIX}/{name}/status"]
        assert status["state"] == "online" and status["since"].endswith("Z")

    # The fleet view, started late too, answers for every station's box: REST and the websocket.
    fleet = Proc("fleet", "--mqtt", broker.url, "--port", "0")
    try:
        url = fleet.first_line()
        async with httpx.AsyncClient(base_url=url, timeout=10) as c:

            async def fleet_has_all() -> Any:
                codes = [(await c.get(f"/pose/{st.epc}")).status_code for st in stations.values()]
                return codes == [200] * len(stations)

            await until(fleet_has_all, 60, "fleet view has every box")
            for name, st in stations.items():
                body = (await c.get(f"/pose/{st.epc}")).json()
                assert body["station"] == name and body["P"] == posed[name]["P"]
            assert (await c.get("/readyz")).status_code == 200
            metrics = (await c.get("/metrics")).text
            assert re.search(r"^rfid_pose_fleet_messages_received_total [1-9]", metrics, re.M)
            assert re.search(r"^rfid_pose_event_loop_lag_seconds_count [1-9]", metrics, re.M)
            views = {s["station"]: s for s in (await c.get("/stations")).json()}
            assert {n: (v["state"], v["poses"], v["present"]) for n, v in views.items()} == {
                n: ("online", 1, 1) for n in stations
            }
            assert sorted(p["station"] for p in (await c.get("/poses")).json()) == sorted(stations)
            assert [p["epc"] for p in (await c.get("/poses", params={"station": "shelf-b"})).json()] == [
                CARTON_EPC
            ]
            # Same problem bodies as a station.
            r = await c.get("/pose/not-an-epc")
            assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json")
            r = await c.get("/pose/000000000000000000000001")
            assert r.status_code == 404 and r.json()["title"] == "Unknown EPC"
            page = await c.get("/")
            assert page.status_code == 200 and "fleet.js" in page.text

            ws_url = url.replace("http", "ws") + "/ws/poses"
            async with websockets.connect(ws_url) as ws:
                snapshot = json.loads(await asyncio.wait_for(ws.recv(), 30))
                assert {(p["epc"], p["station"]) for p in snapshot} == {
                    (st.epc, n) for n, st in stations.items()
                }
                # A departure at shelf-a: its last pose with present false, on the fleet's websocket ...
                a = stations["shelf-a"]
                assert a.sim.send(f"remove {a.epc}").startswith("ok")
                while True:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 60))
                    if isinstance(msg, dict) and msg.get("epc") == a.epc and msg["present"] is False:
                        break
                assert msg["station"] == "shelf-a" and msg["P"] == posed["shelf-a"]["P"]
            # ... and retained on the broker.
            got = await retained(broker, f"{PREFIX}/shelf-a/pose/+")
            assert got[f"{PREFIX}/shelf-a/pose/{a.epc}"]["present"] is False
            assert a.sim.send(f"put {a.epc} 1").startswith("ok")  # back in the field for the next test
            await until(lambda: station_pose_ok(a), 60, "shelf-a posed again")

            # The broker restarts without persistence: every retained message is gone, and the
            # stations (and the fleet) reconnect and make the broker's state true again.
            broker.restart()

            async def republished() -> Any:
                got = await retained(broker, f"{PREFIX}/#", settle_s=1.0)
                return (
                    all(
                        got.get(f"{PREFIX}/{n}/pose/{st.epc}", {}).get("present") is True
                        and got.get(f"{PREFIX}/{n}/status", {}).get("state") == "online"
                        for n, st in stations.items()
                    )
                    and got
                )

            await until(republished, 90, "stations republished after the broker restart")

            async def fleet_reconnected() -> Any:
                r = await c.get("/readyz")
                return r.status_code == 200 and r.json()["components"]["broker"]["info"]["connects"] >= 2

            await until(fleet_reconnected, 90, "fleet view reconnected")
            assert (await c.get(f"/pose/{a.epc}")).json()["present"] is True
    finally:
        code, err = fleet.stop()
    assert code == 0, err[-2000:]


async def test_a_clean_stop_says_offline_and_a_killed_station_is_marked_offline_by_its_will(fleet_world):
    broker, stations = fleet_world["broker"], fleet_world["stations"]
    fleet = Proc("fleet", "--mqtt", broker.url, "--port", "0")
    try:
        url = fleet.first_line()
        async with httpx.AsyncClient(base_url=url, timeout=10) as c:

            async def states() -> dict[str, str]:
                return {s["station"]: s["state"] for s in (await c.get("/stations")).json()}

            await until(lambda: _eq(states, {"shelf-a": "online", "shelf-b": "online"}), 60, "both online")

            code, err = stations["shelf-b"].service.stop(signal.SIGINT)
            assert code == 0, err[-2000:]
            assert "offline (clean shutdown)" in err
            await until(lambda: _eq(states, {"shelf-a": "online", "shelf-b": "offline"}), 30, "b offline")
            b = await retained(broker, f"{PREFIX}/shelf-b/#")
            assert b[f"{PREFIX}/shelf-b/status"]["state"] == "offline"
            assert b[f"{PREFIX}/shelf-b/pose/{CARTON_EPC}"]["present"] is True  # its final state stays

            stations["shelf-a"].service.stop(signal.SIGKILL)  # no goodbye: the broker sends the will
            await until(lambda: _eq(states, {"shelf-a": "offline", "shelf-b": "offline"}), 30, "a offline")
            a = await retained(broker, f"{PREFIX}/shelf-a/status")
            assert a[f"{PREFIX}/shelf-a/status"] == {"state": "offline"}  # the will, retained
    finally:
        code, err = fleet.stop()
    assert code == 0, err[-2000:]


async def _eq(get: Any, want: Any) -> bool:
    return bool(await get() == want)
