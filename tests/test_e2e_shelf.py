"""The shelf policy end to end, across real processes: `rfid-pose pml-store` over HTTP, `rfid-pose
reader-sim` on a pseudo-terminal (tags put and removed through its stdin), `rfid-pose serve` with the
synthetic camera rendering a scene file that this test rewrites as boxes arrive, move and leave
(the camera follows the file). Each step waits for the service's answer over REST and checks it
against the scene: which EPC got which pattern, ambiguous with which candidates, not_in_view."""

from __future__ import annotations

import asyncio
import json
import os
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import pytest
from service_doubles import PML_STORE, catalogue
from test_e2e_service import Proc

from app.sim.render import box_pose
from app.sim.world import WorldBox, save_scene

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

A1, A2, A3 = "3034257BF7194E400000303A", "3034257BF7194E400000303B", "3034257BF7194E400000303C"
CARTON = "3034257BF7194E4000003039"
SMALL = "350000001000001000000001"  # stacked on the carton
ZONES = {"1": [[[0, 0], [203, 0], [203, 305], [0, 305]]], "2": [[[203, 0], [406, 0], [406, 305], [203, 305]]]}


class Shelf:
    """The scene file and the simulated field, changed together (box in view before its tag answers,
    tag silent before the box goes)."""

    def __init__(self, path: Path, sim: Proc) -> None:
        self.path = path
        self.sim = sim
        self.boxes: dict[str, WorldBox] = {}

    def _write(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        save_scene(tmp, list(self.boxes.values()))
        os.replace(tmp, self.path)  # atomic: the camera never reads half a file

    def put(self, *boxes: WorldBox) -> None:
        for b in boxes:
            self.boxes[b.epc] = b
        self._write()
        for b in boxes:
            assert self.sim.send(f"put {b.epc} {b.antenna}").startswith("ok")

    def move(self, epc: str, **changes: float) -> WorldBox:
        self.boxes[epc] = replace(self.boxes[epc], **changes)
        self._write()
        return self.boxes[epc]

    async def remove(self, client: httpx.AsyncClient, *epcs: str) -> dict:
        """Boxes carried off: their tags go silent, the service sees them depart while the boxes are
        still in view, then the boxes go. Returns the poses at the departure."""
        for e in epcs:
            assert self.sim.send(f"remove {e}").startswith("ok")
        poses = await _until(client, f"{epcs} departed", lambda p: all(not p[e]["present"] for e in epcs))
        for e in epcs:
            del self.boxes[e]
        self._write()
        return poses

    def truth(self, epc: str) -> np.ndarray:
        return box_pose(self.boxes[epc].placement())[0]


async def _until(client: httpx.AsyncClient, what: str, check, timeout_s: float = 60.0) -> dict:  # type: ignore[no-untyped-def]
    """Poll GET /poses until `check(poses by EPC)` holds; the poses, or an error naming the step."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    poses: dict = {}
    while asyncio.get_running_loop().time() < deadline:
        poses = {p["epc"]: p for p in (await client.get("/poses")).json()}
        if check(poses):
            return poses
        await asyncio.sleep(0.1)
    shown = {e[-4:]: (p["status"], p["present"], p.get("assigned_by"), p["P"]) for e, p in poses.items()}
    raise AssertionError(f"step '{what}' not reached: {shown}")


def _at(pose: dict | None, p_true: np.ndarray, tol: float = 1.0) -> bool:
    return (
        pose is not None
        and pose["status"] == "ok"
        and pose["present"]
        and float(np.linalg.norm(np.array(pose["P"]) - p_true)) < tol
    )


async def test_shelf_sequence_across_real_processes(tmp_path: Path):
    cat = catalogue()

    def box(epc: str, x: float, y: float, phi: float, antenna: int = 3, **kw: float) -> WorldBox:
        return replace(cat[epc], x=x, y=y, phi_deg=phi, antenna=antenna, **kw)

    scene = tmp_path / "scene.json"
    save_scene(scene, [])
    procs: list[Proc] = []
    try:
        store = Proc("pml-store", "--dir", str(PML_STORE), "--port", "0")
        procs.append(store)
        store_url = store.first_line()
        sim = Proc("reader-sim", "--protocol", "r2000", "--pty", "--seed", "1", stdin=True)
        procs.append(sim)
        pty = sim.first_line()
        service = Proc(
            "serve",
            "--port",
            "0",
            env={
                "RFID_POSE_READER__URL": pty,
                "RFID_POSE_READER__ANTENNAS": "1,2,3",
                "RFID_POSE_READER__POLL_INTERVAL_S": "0.05",
                "RFID_POSE_READER__READS_TO_ARRIVE": "1",
                "RFID_POSE_READER__LOST_TIMEOUT_S": "0.8",
                "RFID_POSE_PML__URL_TEMPLATE": store_url + "/{epc}.xml",
                "RFID_POSE_CAMERA__SOURCE": f"synthetic:{scene}",
                "RFID_POSE_POSE__REPOSE_INTERVAL_S": "0.3",
                "RFID_POSE_POSE__ZONES": json.dumps(ZONES),
            },
        )
        procs.append(service)
        url = service.first_line()
        shelf = Shelf(scene, sim)
        async with httpx.AsyncClient(base_url=url, timeout=30) as client:
            for _ in range(600):
                try:
                    if (await client.get("/readyz")).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                await asyncio.sleep(0.1)
            else:
                raise AssertionError("the service never became ready")

            # 1. A arrives: the only box of its size, the only pattern of that size.
            shelf.put(box(A1, 80, 70, 10))
            await _until(client, "A1 posed", lambda p: _at(p.get(A1), shelf.truth(A1)))
            first = (await client.get(f"/pose/{A1}")).json()
            assert first["assigned_by"] in ("dimensions", "continuity")

            # 2. A second box of A's size beside it: A1 keeps its pattern, the new one is posed.
            shelf.put(box(A2, 80, 230, 170))
            poses = await _until(
                client,
                "A2 posed beside A1",
                lambda p: _at(p.get(A2), shelf.truth(A2)) and _at(p.get(A1), shelf.truth(A1)),
            )
            assert poses[A2]["assigned_by"] in ("arrival", "continuity")

            # 3. Another SKU arrives.
            shelf.put(box(CARTON, 320, 90, 90))
            await _until(client, "carton posed", lambda p: _at(p.get(CARTON), shelf.truth(CARTON)))

            # 4. A1 departs (tag and box): it is no longer present, A2 stays A2.
            last_a1 = shelf.truth(A1)
            poses = await shelf.remove(client, A1)
            assert np.linalg.norm(np.array(poses[A1]["P"]) - last_a1) < 1.0  # its last pose is kept
            await asyncio.sleep(1.0)  # rounds with A1's box still in view, then without it
            poses = await _until(client, "A2 stays A2", lambda p: _at(p.get(A2), shelf.truth(A2)))
            assert not poses[A1]["present"]

            # 5. Two boxes of one size arrive together on the door antenna (no zone): both ambiguous,
            #    each with both candidates.
            # (A1 comes back elsewhere: where it was, its departed track could claim it back by
            # continuity if no round ran between its box leaving and its return.)
            shelf.put(box(A1, 80, 130, 10), box(A3, 210, 120, 90))

            def both_ambiguous(p: dict) -> bool:
                return all(
                    e in p and p[e]["status"] == "ambiguous" and len(p[e]["candidates"] or []) == 2
                    for e in (A1, A3)
                )

            poses = await _until(client, "A1 and A3 ambiguous", both_ambiguous)
            for e in (A1, A3):
                assert poses[e]["P"] is None and poses[e]["R"] is None
                got = sorted(tuple(round(v) for v in c["P"][:2]) for c in poses[e]["candidates"])
                want = sorted(tuple(round(v) for v in shelf.truth(x)[:2]) for x in (A1, A3))
                assert got == want
                assert all(
                    set(c) >= {"P", "R", "side", "phi_deg", "quaternion", "image_px"}
                    for c in poses[e]["candidates"]
                )
            assert _at(poses[A2], shelf.truth(A2))  # continuity keeps the one that was known

            # ... one departs: the other is resolved.
            await shelf.remove(client, A3)
            poses = await _until(client, "A1 resolved", lambda p: _at(p.get(A1), shelf.truth(A1)))
            assert poses[A1]["candidates"] is None

            # 6. A box moves while present: it keeps its EPC.
            shelf.move(A2, x=220, y=230, phi_deg=90)
            poses = await _until(
                client,
                "A2 moved",
                lambda p: _at(p.get(A2), shelf.truth(A2)) and _at(p.get(A1), shelf.truth(A1)),
            )
            assert poses[A2]["assigned_by"] in ("moved", "continuity")

            # 7. A box stacked onto another: the lower one's pattern is covered -> not_in_view.
            carton = shelf.boxes[CARTON]
            shelf.put(box(SMALL, carton.x, carton.y, 80, antenna=2, support=carton.top()))
            poses = await _until(
                client,
                "carton not in view",
                lambda p: (
                    p.get(CARTON, {}).get("status") == "not_in_view"
                    and p.get(SMALL, {}).get("status") == "ok"
                ),
            )
            assert poses[CARTON]["present"] is True and poses[CARTON]["P"] is None
            await shelf.remove(client, SMALL)
            await _until(client, "carton in view again", lambda p: _at(p.get(CARTON), shelf.truth(CARTON)))

            # 8. Zones decide between equal boxes arriving together on two antennas.
            await shelf.remove(client, A1, A2)
            shelf.put(box(A1, 90, 150, 45, antenna=1), box(A3, 300, 240, 0, antenna=2))
            poses = await _until(
                client,
                "zones decide",
                lambda p: _at(p.get(A1), shelf.truth(A1)) and _at(p.get(A3), shelf.truth(A3)),
            )
            # Without zones nothing tells them apart: they would stay ambiguous, whether the two tags
            # arrive in one round or in two (then the first is decided by its zone, the second by
            # arrival); later rounds say continuity.
            assert {poses[A1]["assigned_by"], poses[A3]["assigned_by"]} <= {"zone", "arrival", "continuity"}
            assert poses[A1]["antenna"] == 1 and poses[A3]["antenna"] == 2
    finally:
        results = [(p.popen.args[3], *p.stop()) for p in reversed(procs)]
    for name, code, err in results:
        assert code == 0, f"{name} exited {code}: {err[-2000:]}"
