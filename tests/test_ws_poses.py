"""/ws/poses through Starlette's TestClient (the real app and lifespan), and the hub's conflation,
bounds and slow-client handling on their own."""

from __future__ import annotations

import asyncio
import base64
import json
import time

import pytest
from service_doubles import CARTON_EPC, THESIS_EPC, build_test_app, catalogue, service_settings
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.models import Pose
from app.service.hub import CLOSE_TRY_AGAIN_LATER, Hub

pytestmark = pytest.mark.timeout(60)

TOKEN = "another-test-token"


def _receive_until(ws, predicate, limit: int = 200):
    for _ in range(limit):
        msg = json.loads(ws.receive_text())
        if predicate(msg):
            return msg
    raise AssertionError("message not received")


def test_snapshot_then_pose_changes_then_subscribe_filter():
    app, poller, world = build_test_app()
    world.put(catalogue()[THESIS_EPC])
    with TestClient(app) as client:
        with client.websocket_connect("/ws/poses") as ws:
            assert json.loads(ws.receive_text()) == []  # snapshot: nothing yet
            client.portal.call(poller.push, [THESIS_EPC])
            pose = _receive_until(ws, lambda m: isinstance(m, dict) and m.get("status") == "ok")
            assert pose["epc"] == THESIS_EPC and pose["P"] is not None
            rest = client.get(f"/pose/{THESIS_EPC}").json()
            assert pose == rest  # the websocket delivers the same pose as REST

            ws.send_text(json.dumps({"subscribe": [CARTON_EPC.lower()]}))
            assert _receive_until(ws, lambda m: isinstance(m, list)) == []  # nothing of the carton yet
            ws.send_text(json.dumps({"subscribe": None}))
            snap = _receive_until(ws, lambda m: isinstance(m, list))
            assert [p["epc"] for p in snap] == [THESIS_EPC]

        with client.websocket_connect("/ws/poses") as ws2:
            snap = json.loads(ws2.receive_text())
            assert [p["epc"] for p in snap] == [THESIS_EPC] and snap[0]["status"] == "ok"


def test_bad_client_messages_get_a_problem_and_the_socket_stays():
    app, _, _ = build_test_app()
    with TestClient(app) as client, client.websocket_connect("/ws/poses") as ws:
        assert json.loads(ws.receive_text()) == []
        for bad in ("not json", "[1,2]", '{"subscribe": "x"}', '{"subscribe": ["nothex"]}', '{"other": 1}'):
            ws.send_text(bad)
            msg = json.loads(ws.receive_text())
            assert msg["status"] == 422 and msg["type"] == "urn:rfid-pose:problem:bad-ws-message", bad
        ws.send_text(json.dumps({"subscribe": [THESIS_EPC]}))
        assert json.loads(ws.receive_text()) == []


def test_websocket_needs_the_token_when_one_is_set():
    app, _, _ = build_test_app(service_settings(api_token=TOKEN))
    with TestClient(app) as client:
        for kwargs in ({}, {"headers": {"Authorization": "Bearer wrong-wrong"}}):
            with (
                pytest.raises(WebSocketDisconnect) as err,
                client.websocket_connect("/ws/poses", **kwargs) as ws,
            ):
                ws.receive_text()
            assert err.value.code == 1008
        with client.websocket_connect("/ws/poses", headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
            assert json.loads(ws.receive_text()) == []
        # Browsers cannot set headers: the token comes as a subprotocol, never in the URL.
        encoded = base64.urlsafe_b64encode(TOKEN.encode()).decode().rstrip("=")
        offered = ["rfid-pose", f"base64url.bearer.{encoded}"]
        with client.websocket_connect("/ws/poses", subprotocols=offered) as ws:
            assert ws.accepted_subprotocol == "rfid-pose"  # the token is not echoed back
            assert json.loads(ws.receive_text()) == []
        with client.websocket_connect("/ws/poses", subprotocols=[f"bearer.{TOKEN}"]) as ws:
            assert ws.accepted_subprotocol == f"bearer.{TOKEN}"  # alone, it must be answered
            assert json.loads(ws.receive_text()) == []
        for bad in (["base64url.bearer.!!!"], ["bearer.wrong-wrong"], ["rfid-pose"]):
            with (
                pytest.raises(WebSocketDisconnect) as err,
                client.websocket_connect("/ws/poses", subprotocols=bad) as ws,
            ):
                ws.receive_text()
            assert err.value.code == 1008
        with (  # the URL is no place for a token: not accepted there
            pytest.raises(WebSocketDisconnect) as err,
            client.websocket_connect(f"/ws/poses?token={TOKEN}") as ws,
        ):
            ws.receive_text()
        assert err.value.code == 1008


def test_websocket_clients_are_capped_with_1013_and_resubscribe_snapshots_are_rate_limited():
    app, _, _ = build_test_app(service_settings(ws={"max_clients": 2, "snapshot_interval_s": 0.3}))
    with TestClient(app) as client:
        with client.websocket_connect("/ws/poses") as a, client.websocket_connect("/ws/poses") as b:
            assert json.loads(a.receive_text()) == [] and json.loads(b.receive_text()) == []
            with (
                pytest.raises(WebSocketDisconnect) as err,
                client.websocket_connect("/ws/poses") as c,
            ):
                c.receive_text()
            assert err.value.code == 1013 and "too many websocket clients (limit 2)" in err.value.reason
            assert app.state.service.hub.stats.refused == 1
            started = time.monotonic()
            for _ in range(3):
                a.send_text(json.dumps({"subscribe": None}))
            for _ in range(3):
                assert json.loads(a.receive_text()) == []
            # Three snapshots, one per 0.3 s at most: the second and third wait (the first may go at
            # once when the connect snapshot is over 0.3 s old, as on a loaded machine).
            assert time.monotonic() - started >= 0.58
        with client.websocket_connect("/ws/poses") as d:  # a place is free again
            assert json.loads(d.receive_text()) == []


def _pending(epc: str) -> Pose:
    none = dict.fromkeys(("P", "R", "side", "theta_deg", "delta_deg", "euler_xyz_deg", "euler_zyz_deg",
                          "quaternion", "image_px", "captured_at", "frame"))
    return Pose(epc=epc, status="pending", units="mm", dims=None, method="pinhole", **none)


def test_snapshots_are_capped_and_the_client_is_told_how_to_page_the_rest():
    app, _, _ = build_test_app(service_settings(ws={"max_snapshot": 3, "snapshot_interval_s": 0}))
    epcs = [f"3034257BF7194E40000030{i:02X}" for i in range(5)]
    with TestClient(app) as client:
        store = app.state.service.store
        for epc in epcs:
            store.put(_pending(epc))
        with client.websocket_connect("/ws/poses") as ws:
            snap = json.loads(ws.receive_text())
            assert [p["epc"] for p in snap] == epcs[-3:]  # the most recently changed, oldest first
            notice = json.loads(ws.receive_text())
            assert notice["type"] == "urn:rfid-pose:problem:snapshot-truncated" and notice["status"] == 413
            assert (notice["sent"], notice["total"]) == (3, 5)
            # The REST paging it points to yields every EPC, in the snapshot's order.
            seen, url = [], notice["rest"]
            while url:
                r = client.get(url)
                assert r.headers["X-Total-Count"] == "5"
                seen += [p["epc"] for p in r.json()]
                link = r.headers.get("Link")
                url = link[1 : link.index(">")] if link else None
            assert seen == epcs
            # A subscription that fits is whole: no notice follows it (the next message is a pose).
            ws.send_text(json.dumps({"subscribe": epcs[:2]}))
            assert [p["epc"] for p in json.loads(ws.receive_text())] == epcs[:2]
            store.put(_pending(epcs[0]).model_copy(update={"present": False}))
            msg = json.loads(ws.receive_text())
            assert msg["epc"] == epcs[0] and msg["present"] is False


# -- the hub on its own ----------------------------------------------------------------------------


async def test_a_mailbox_conflates_per_epc_newest_wins():
    hub = Hub(max_lag_s=60, max_pending=100)
    client = hub.register()
    for i in range(50):
        hub.publish("A", f"a{i}")
        hub.publish("B", f"b{i}")
    hub.publish("A", "a-last")
    assert client.take() == ["b49", "a-last"]  # one per EPC, in order of last change
    assert client.conflated == 99 and hub.stats.conflated == 99
    assert client.take() == []


async def test_subscription_filters_and_drops_unwanted_pending():
    hub = Hub()
    client = hub.register(subscription=["A"])
    hub.publish("A", "a")
    hub.publish("B", "b")
    assert client.take() == ["a"]
    client.subscribe(None)
    hub.publish("B", "b2")
    client.subscribe(["A"])
    assert client.take() == []


async def test_a_stalled_client_is_closed_and_never_slows_the_others():
    hub = Hub(max_lag_s=0.5, max_pending=1000, check_interval_s=0.05)
    stalled, fast = hub.register("stalled"), hub.register("fast")
    hub.start()
    try:
        received: list[str] = []

        async def reader():
            while True:
                await fast.wake.wait()
                received.extend(fast.take())

        task = asyncio.create_task(reader())
        for i in range(200):
            hub.publish(f"E{i % 7}", str(i))
            await asyncio.sleep(0.005)
        await asyncio.wait_for(stalled.close_requested.wait(), 10)
        assert stalled.close_code == CLOSE_TRY_AGAIN_LATER and hub.stats.closed_slow == 1
        assert stalled.pending == {}  # its memory is freed at once
        assert fast.close_code is None and received[-1] == "199"
        task.cancel()
    finally:
        await hub.close()


async def test_too_many_pending_epcs_closes_the_client():
    hub = Hub(max_lag_s=600, max_pending=10)
    client = hub.register()
    for i in range(11):
        hub.publish(f"E{i}", "x")
    assert client.close_code == CLOSE_TRY_AGAIN_LATER and client.pending == {}
    hub.publish("E0", "y")  # a closing client gets nothing more
    assert client.pending == {}
