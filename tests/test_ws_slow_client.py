"""A websocket client that stops reading, over real TCP (uvicorn on loopback): it is closed with 1013
once an update has waited `ws.max_lag_s`, while a client that reads keeps getting everything."""

from __future__ import annotations

import asyncio
import json

import pytest
import websockets
from service_doubles import ServerThread, build_test_app, service_settings, stalled_websocket

pytestmark = pytest.mark.timeout(90)


async def test_stalled_client_gets_1013_and_the_reader_keeps_up():
    app, _, _ = build_test_app(service_settings(ws={"max_lag_s": 1.0, "send_timeout_s": 1.0}))
    with ServerThread(app, ws_ping_interval=None) as server:
        hub = app.state.service.hub
        stalled = await asyncio.to_thread(stalled_websocket, "127.0.0.1", server.port, "/ws/poses")
        try:
            async with websockets.connect(
                server.url.replace("http", "ws") + "/ws/poses", max_size=None
            ) as reader:
                assert json.loads(await reader.recv()) == []
                big = json.dumps({"epc": "X", "pad": "x" * 50_000})
                received = 0
                for i in range(2000):  # up to 100 MB; stops as soon as the stalled client is dropped
                    server.call(hub.publish, f"E{i % 5}", big)
                    try:
                        while True:  # the reader drains as it goes
                            await asyncio.wait_for(reader.recv(), 0.02)
                            received += 1
                    except TimeoutError:
                        pass
                    if server.call(lambda: hub.stats.closed_slow):
                        break
                assert server.call(lambda: hub.stats.closed_slow) == 1
                for _ in range(600):  # its handler ends: the close handshake is bounded (send_timeout_s)
                    if server.call(lambda: hub.stats.clients) == 1:
                        break
                    await asyncio.sleep(0.05)
                assert server.call(lambda: hub.stats.clients) == 1
                assert received > 0
                server.call(hub.publish, "LAST", json.dumps({"epc": "LAST"}))
                while True:
                    msg = json.loads(await asyncio.wait_for(reader.recv(), 30))
                    if msg.get("epc") == "LAST":
                        break
        finally:
            stalled.close()
