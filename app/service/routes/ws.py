"""`/ws/poses`: a snapshot of all current poses on connect, then one message per pose change.

Messages (text frames, JSON):
- a JSON **array** of Pose objects: a snapshot (on connect, and after each subscribe);
- a JSON **object** with `epc`: one Pose (SPEC §11 Pose JSON, same as `GET /pose/{epc}`);
- a JSON object with `type`/`title`/`status`: a problem (a bad client message); the socket stays open.
  Right after a snapshot cut at `RFID_POSE_WS__MAX_SNAPSHOT` poses (the most recently changed are
  kept), a problem of type `urn:rfid-pose:problem:snapshot-truncated` (status 413) with `sent`,
  `total` and `rest` (the `GET /poses?limit=&offset=` URL to page all of them).

Client → server: `{"subscribe": ["EPC", ...]}` limits the stream to those EPCs (any accepted EPC
spelling; answered with a snapshot of them), `{"subscribe": null}` restores everything.

Only the sender task writes to the socket; the receiver and the watchdog talk to it through the
client's mailbox (see app.service.hub), so a stalled socket blocks nobody else.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from app.epc import InvalidEpc, normalize_epc
from app.service.auth import chosen_subprotocol, offered_subprotocols
from app.service.hub import CLOSE_TRY_AGAIN_LATER, Client, Hub
from app.service.problems import problem_body
from app.service.routes.common import service_of
from app.service.service import Service

log = logging.getLogger(__name__)

router = APIRouter(tags=["websocket"])

MAX_SUBSCRIBE = 10_000


def _snapshot(svc: Service, client: Client) -> tuple[str, str | None]:
    """The snapshot the client wants, capped at `ws.max_snapshot` poses, and the notice to send
    after it when the cap cut it (None when whole).

    Capped because the store holds up to 100,000 EPCs: one unbounded snapshot per connect or
    re-subscribe was megabytes of JSON joined on the event loop and queued in one mailbox. The
    newest changes are kept (what a dashboard shows); the notice says how many there are in all and
    how to page them over REST, whose order (oldest change first) is the snapshot's."""
    entries = [e for e in svc.store.all() if e.pose.epc is not None and client.wants(e.pose.epc)]
    cap = svc.settings.ws.max_snapshot
    total = len(entries)
    if total > cap:
        entries = entries[-cap:]
    text = "[" + ",".join(e.json.decode() for e in entries) + "]"
    if total <= cap:
        return text, None
    notice = problem_body(
        413,
        "Snapshot truncated",
        f"the snapshot holds the {cap} most recently changed of {total} poses "
        f"(RFID_POSE_WS__MAX_SNAPSHOT); page through all of them with GET /poses?limit={cap}&offset=0 "
        "and the Link header's next page",
        kind="snapshot-truncated",
        sent=cap,
        total=total,
        rest=f"/poses?limit={cap}&offset=0",
    )
    return text, json.dumps(notice)


def _send_snapshot(svc: Service, client: Client, now: float) -> None:
    text, notice = _snapshot(svc, client)
    client.control("snapshot", text, now)
    if notice is None:
        client.drop_control("snapshot-truncated")  # an older snapshot's notice no longer holds
    else:
        client.control("snapshot-truncated", notice, now)  # queued after the snapshot it is about


def _parse_subscribe(text: str) -> list[str] | None:
    """The EPCs of a subscribe message (None = everything); ValueError says what is wrong."""
    try:
        msg: Any = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc.msg}") from None
    if not isinstance(msg, dict) or set(msg) != {"subscribe"}:
        raise ValueError('expected {"subscribe": [EPC, ...]} or {"subscribe": null}')
    epcs = msg["subscribe"]
    if epcs is None:
        return None
    if not isinstance(epcs, list) or not all(isinstance(e, str) for e in epcs):
        raise ValueError("subscribe must be a list of EPC strings or null")
    if len(epcs) > MAX_SUBSCRIBE:
        raise ValueError(f"at most {MAX_SUBSCRIBE} EPCs per subscription")
    try:
        return [normalize_epc(e) for e in epcs]
    except InvalidEpc as exc:
        raise ValueError(str(exc)) from None


async def _sender(ws: WebSocket, hub: Hub, client: Client) -> None:
    while not client.closing:
        await client.wake.wait()
        if client.closing:
            return
        messages = client.take()
        for text in messages:
            await ws.send_text(text)
        hub.delivered(client, len(messages))


async def _receiver(ws: WebSocket, svc: Service, client: Client) -> None:
    interval = svc.settings.ws.snapshot_interval_s
    last_snapshot = time.monotonic()  # the one sent on connect
    while True:
        text = await ws.receive_text()
        try:
            epcs = _parse_subscribe(text)
        except ValueError as exc:
            body = problem_body(422, "Bad websocket message", str(exc), kind="bad-ws-message")
            client.control("error", json.dumps(body), time.monotonic())
            continue
        client.subscribe(epcs)
        # At most one snapshot per interval: a client that re-subscribes in a loop is made to wait
        # (its own messages queue in its own socket), it does not make the service build snapshots.
        wait = last_snapshot + interval - time.monotonic()
        if wait > 0:
            await asyncio.sleep(wait)
        last_snapshot = time.monotonic()
        _send_snapshot(svc, client, last_snapshot)


@router.websocket("/ws/poses")
async def ws_poses(ws: WebSocket) -> None:
    svc = service_of(ws)
    hub = svc.hub
    await ws.accept(subprotocol=chosen_subprotocol(offered_subprotocols(ws.scope.get("headers", []))))
    peer = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
    limit = svc.settings.ws.max_clients
    if len(hub.clients) >= limit:
        hub.stats.refused += 1
        log.warning("websocket %s refused: %d clients already (RFID_POSE_WS__MAX_CLIENTS)", peer, limit)
        await ws.close(CLOSE_TRY_AGAIN_LATER, f"too many websocket clients (limit {limit})")
        return
    client = hub.register(name=peer)
    _send_snapshot(svc, client, time.monotonic())
    tasks = [
        asyncio.create_task(_sender(ws, hub, client), name=f"ws send {peer}"),
        asyncio.create_task(_receiver(ws, svc, client), name=f"ws recv {peer}"),
        asyncio.create_task(client.close_requested.wait(), name=f"ws close {peer}"),
    ]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            exc = task.exception()
            if exc is not None and not isinstance(exc, WebSocketDisconnect | RuntimeError):
                log.warning("websocket %s failed: %r", peer, exc)
    finally:
        hub.unregister(client)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):  # reported above if it mattered
                await task
        if client.close_code is not None and ws.application_state == WebSocketState.CONNECTED:
            # Bounded: a peer that stopped reading may never take the close frame.
            with contextlib.suppress(Exception):
                async with asyncio.timeout(svc.settings.ws.send_timeout_s):
                    await ws.close(client.close_code, client.close_reason)
