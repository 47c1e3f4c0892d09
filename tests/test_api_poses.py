"""GET /pose/{epc}, GET /poses, GET /tags through the real orchestrator: real presence tracker, real PML
client over the real store app, synthetic camera rendering a World, real pose core. Only the reader
poller is a double here (so the test decides each round); the real reader is in test_orchestrator_real
and test_e2e_service."""

from __future__ import annotations

import math

import httpx
import numpy as np
import pytest
from service_doubles import (
    CARTON_EPC,
    PML_STORE,
    THESIS_EPC,
    build_test_app,
    catalogue,
    pose_when,
    running,
    service_settings,
    wait_for,
)

from app.pml.client import PmlClient
from app.pml.store_server import create_store_app
from app.sim.render import box_pose
from app.sim.world import World

pytestmark = pytest.mark.timeout(90)


def _truth(world: World, epc: str) -> tuple[np.ndarray, np.ndarray]:
    (box,) = [b for b in world.boxes() if b.epc == epc]
    return box_pose(box.placement())


def _rotation_error_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    c = (np.trace(r1.T @ r2) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


async def test_unknown_epc_is_404_problem_and_bad_epc_is_422():
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.get(f"/pose/{THESIS_EPC}")
        assert r.status_code == 404
        assert r.headers["content-type"] == "application/problem+json"
        body = r.json()
        assert body["status"] == 404 and body["title"] == "Unknown EPC" and THESIS_EPC in body["detail"]
        for bad in (
            "xyz",
            "354A57182C246FFFFFFFFFF",
            "354A57182C246FFFFFFFFFFG",
            "urn:epc:id:sgtin:1.2",
            "%00",
            " ",
        ):
            r = await client.get(f"/pose/{bad}")
            assert r.status_code in (404, 422), bad  # " " and "%00" may not even match the route
            assert r.headers["content-type"] == "application/problem+json"
            if r.status_code == 422:
                assert r.json()["type"] == "urn:rfid-pose:problem:invalid-epc"
        r = await client.get("/pose/" + "A" * 5000)
        assert r.status_code == 422 and len(r.json()["detail"]) < 200  # the input is not echoed whole


async def test_a_box_that_arrives_is_posed_to_the_truth():
    app, poller, world = build_test_app()
    box = catalogue()[THESIS_EPC]
    world.put(box.__class__(**{**box.__dict__, "phi_deg": 33.0, "x": 200.0, "y": 150.0}))
    async with running(app) as client:
        pose = await pose_when(client, THESIS_EPC, reading=(poller, [THESIS_EPC]))
        p_true, r_true = _truth(world, THESIS_EPC)
        assert np.linalg.norm(np.array(pose["P"]) - p_true) < 1.0
        assert _rotation_error_deg(np.array(pose["R"]), r_true) < 0.5
        assert pose["units"] == "mm" and pose["present"] is True and pose["side"] == 1
        assert pose["dims"] == {"length": 254.0, "width": 127.0, "height": 50.8}
        assert pose["epc"] == THESIS_EPC and pose["antenna"] == 1 and pose["method"] == "pinhole"
        assert pose["captured_at"].endswith("Z") or pose["captured_at"].endswith("+00:00")

        # The same pose by URN spelling and lower case; and in /poses and /tags.
        r = await client.get(f"/pose/{THESIS_EPC.lower()}")
        assert r.status_code == 200 and r.json()["epc"] == THESIS_EPC
        r = await client.get("/poses")
        assert [p["epc"] for p in r.json()] == [THESIS_EPC]
        r = await client.get("/tags")
        (tag,) = r.json()
        assert tag["epc"] == THESIS_EPC and tag["present"] is True and tag["antenna"] == 1


async def test_urn_spelling_finds_the_same_pose():
    app, poller, world = build_test_app()
    world.put(catalogue()[CARTON_EPC])
    async with running(app) as client:
        poller.push([CARTON_EPC])
        await pose_when(client, CARTON_EPC)
        r = await client.get("/pose/urn:epc:id:sgtin:0614141.812345.12345")
        assert r.status_code == 200 and r.json()["epc"] == CARTON_EPC
        assert r.json()["urn"] == "urn:epc:id:sgtin:0614141.812345.12345"


async def test_fresh_waits_for_a_new_frame_and_sees_a_move():
    app, poller, world = build_test_app()
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        poller.push([THESIS_EPC])
        first = await pose_when(client, THESIS_EPC)
        world.move(THESIS_EPC, x=190.0, phi_deg=120.0)
        poller.push([THESIS_EPC])  # keep it present
        r = await client.get(f"/pose/{THESIS_EPC}", params={"fresh": "true"})
        assert r.status_code == 200
        fresh = r.json()
        assert fresh["frame"] > first["frame"]
        p_true, r_true = _truth(world, THESIS_EPC)
        assert np.linalg.norm(np.array(fresh["P"]) - p_true) < 1.0
        assert _rotation_error_deg(np.array(fresh["R"]), r_true) < 0.5
        # Without fresh, the stored (moved) pose comes back as it is.
        r = await client.get(f"/pose/{THESIS_EPC}")
        assert r.json()["frame"] == fresh["frame"]


async def test_fresh_for_an_absent_epc_is_404_or_409():
    app, poller, world = build_test_app()
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        r = await client.get(f"/pose/{THESIS_EPC}?fresh=true")
        assert r.status_code == 404 and r.json()["type"].endswith("unknown-epc")
        poller.push([THESIS_EPC])
        await pose_when(client, THESIS_EPC)

        async def departed():
            poller.push([])  # empty rounds: the lost timeout (0.5 s) runs out
            r = await client.get(f"/pose/{THESIS_EPC}")
            return r.json() if r.json()["present"] is False else None

        gone = await wait_for(departed)
        assert gone["status"] == "ok" and gone["P"] is not None  # the last pose is kept
        r = await client.get(f"/pose/{THESIS_EPC}?fresh=true")
        assert r.status_code == 409 and r.json()["type"].endswith("not-present")
        r = await client.get("/poses", params={"present": "false"})
        assert [p["epc"] for p in r.json()] == [THESIS_EPC]
        r = await client.get("/poses", params={"present": "true"})
        assert r.json() == []
        r = await client.get(f"/pose/{THESIS_EPC}?fresh=maybe")
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"


async def test_thesis_policy_two_epcs_are_ambiguous_then_the_remaining_one_is_posed():
    app, poller, world = build_test_app(service_settings(pose={"policy": "thesis"}))
    cat = catalogue()
    world.put(cat[THESIS_EPC].__class__(**{**cat[THESIS_EPC].__dict__, "x": 150.0, "y": 150.0}))
    world.put(cat[CARTON_EPC].__class__(**{**cat[CARTON_EPC].__dict__, "x": 330.0, "y": 230.0}))
    async with running(app) as client:
        both = (poller, [THESIS_EPC, CARTON_EPC])
        a = await pose_when(client, THESIS_EPC, "ambiguous", reading=both)
        b = await pose_when(client, CARTON_EPC, "ambiguous", reading=both)
        assert a["P"] is None and "2 EPCs" in a["detail"] and b["present"] is True

        async def carton_gone_thesis_posed():
            poller.push([THESIS_EPC])
            r = await client.get(f"/pose/{THESIS_EPC}")
            return r.json() if r.json()["status"] == "ok" else None

        pose = await wait_for(carton_gone_thesis_posed)
        p_true, _ = _truth(world, THESIS_EPC)
        assert np.linalg.norm(np.array(pose["P"]) - p_true) < 1.0
        r = await client.get(f"/pose/{CARTON_EPC}")
        assert r.json()["present"] is False and r.json()["status"] == "ambiguous"


async def test_thesis_policy_tag_without_a_visible_box_is_no_pattern():
    app, poller, _ = build_test_app(service_settings(pose={"policy": "thesis"}))  # empty shelf
    async with running(app) as client:
        poller.push([THESIS_EPC])
        pose = await pose_when(client, THESIS_EPC, "no_pattern")
        assert pose["P"] is None and pose["frame"] is not None and "no pattern" in pose["detail"]
        assert pose["dims"]["length"] == 254.0


async def test_shelf_policy_tag_without_a_visible_box_is_not_in_view():
    app, poller, _ = build_test_app()  # empty shelf
    async with running(app) as client:
        # read every try: it stays in the field however slow the first round is
        pose = await pose_when(client, THESIS_EPC, "not_in_view", reading=(poller, [THESIS_EPC]))
        assert pose["P"] is None and pose["frame"] is not None and "no pattern" in pose["detail"]
        assert pose["dims"]["length"] == 254.0


async def test_shelf_policy_poses_two_skus_from_one_frame():
    app, poller, world = build_test_app()
    cat = catalogue()
    world.put(cat[THESIS_EPC].__class__(**{**cat[THESIS_EPC].__dict__, "x": 150.0, "y": 150.0}))
    world.put(cat[CARTON_EPC].__class__(**{**cat[CARTON_EPC].__dict__, "x": 330.0, "y": 230.0}))
    async with running(app) as client:
        poller.push([THESIS_EPC, CARTON_EPC])
        a = await pose_when(client, THESIS_EPC)
        b = await pose_when(client, CARTON_EPC)
        assert a["frame"] == b["frame"] and a["assigned_by"] == b["assigned_by"] == "dimensions"
        for pose, epc in ((a, THESIS_EPC), (b, CARTON_EPC)):
            p_true, r_true = _truth(world, epc)
            assert np.linalg.norm(np.array(pose["P"]) - p_true) < 1.0
            assert _rotation_error_deg(np.array(pose["R"]), r_true) < 0.5


async def test_epc_without_pml_is_pml_error_and_the_loop_goes_on():
    app, poller, world = build_test_app()
    world.put(catalogue()[THESIS_EPC])
    unknown = "E2801160600002084E3F1A2B"
    async with running(app) as client:
        poller.push([unknown])
        pose = await pose_when(client, unknown, "pml_error")
        assert pose["detail"].startswith("unknown_epc")

        async def unknown_gone():
            poller.push([])
            return (await client.get(f"/pose/{unknown}")).json()["present"] is False

        await wait_for(unknown_gone)
        poller.push([THESIS_EPC])
        await pose_when(client, THESIS_EPC)  # the next box is posed as usual


async def test_pml_units_are_converted_to_the_calibration_units(tmp_path):
    # The same box, its PML in inches: the pose's dims and P come out in mm all the same.
    (tmp_path / f"{THESIS_EPC}.xml").write_text(
        f'<PML><EPC>{THESIS_EPC}</EPC><VAL LABEL="LENGTH" UNIT="in">10</VAL>'
        '<VAL LABEL="WIDTH" UNIT="in">5</VAL><VAL LABEL="HEIGHT" UNIT="in">2</VAL></PML>'
    )
    from service_doubles import store_pml_client

    app, poller, world = build_test_app(pml=store_pml_client(tmp_path))
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        poller.push([THESIS_EPC])
        pose = await pose_when(client, THESIS_EPC)
        assert pose["dims"] == pytest.approx({"length": 254.0, "width": 127.0, "height": 50.8})
        assert pose["P"][2] == pytest.approx(25.4, abs=1e-6)


async def test_reader_down_shows_in_status_and_readyz():
    settings = service_settings(reader={"lost_timeout_s": 60.0})
    app, poller, world = build_test_app(settings)
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        poller.push([THESIS_EPC])
        await pose_when(client, THESIS_EPC)
        poller.fail()
        orch = app.state.service.orchestrator
        await orch.check_health()
        pose = (await client.get(f"/pose/{THESIS_EPC}")).json()
        assert pose["status"] == "reader_error" and "unplugged" in pose["detail"]
        assert pose["P"] is not None  # the last measured pose stays visible beside the failure
        r = await client.get("/readyz")
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        assert r.json()["components"]["reader"]["ok"] is False
        poller.recover()
        poller.push([THESIS_EPC])
        await pose_when(client, THESIS_EPC)  # re-posed once the reader answers again


async def test_camera_down_is_camera_error(tmp_path):
    settings = service_settings(
        camera={"source": f"file:{tmp_path / 'missing.png'}", "capture_timeout_s": 5.0}
    )
    world = World()
    from app.sim.render import CameraModel

    calibration = CameraModel.thesis_bench(640, 480).to_calibration()
    app, poller, _ = build_test_app(settings, world=world, calibration=calibration)
    async with running(app) as client:
        poller.push([THESIS_EPC])
        pose = await pose_when(client, THESIS_EPC, "camera_error")
        assert "missing.png" in pose["detail"]
        r = await client.get("/readyz")
        assert r.status_code == 503 and r.json()["components"]["camera"]["ok"] is False


async def test_a_pose_from_a_stale_pml_copy_says_so():
    """The store answers once, then fails: the pose is still made (from the cached copy) and says so."""
    store = create_store_app(PML_STORE)
    down = {"now": False}

    async def flaky(scope, receive, send):
        if scope["type"] == "http" and down["now"]:
            await send({"type": "http.response.start", "status": 503, "headers": []})
            await send({"type": "http.response.body", "body": b"down"})
            return
        await store(scope, receive, send)

    pml = PmlClient(
        "http://pml.test/{epc}.xml", transport=httpx.ASGITransport(app=flaky), ttl_s=0.0, retries=0
    )
    app, poller, world = build_test_app(pml=pml)
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        poller.push([THESIS_EPC], times=3)

        async def posed():
            r = await client.get(f"/pose/{THESIS_EPC}")
            return r.status_code == 200 and r.json()["status"] == "ok"

        await wait_for(posed)
        assert (await client.get(f"/pose/{THESIS_EPC}")).json()["detail"] is None
        down["now"] = True
        poller.push([THESIS_EPC], times=3)
        r = await client.get(f"/pose/{THESIS_EPC}", params={"fresh": "true"})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["status"] == "ok" and "cached PML copy" in body["detail"]


async def test_shelf_policy_two_of_one_sku_ambiguous_with_candidates_until_one_leaves():
    """In process (the reader poller is the double): two cartons of one SKU arrive in one round, both
    are ambiguous with both patterns as candidates; one tag and box go, the other is posed."""
    a, b = "3034257BF7194E400000303A", "3034257BF7194E400000303B"
    app, poller, world = build_test_app()
    cat = catalogue()
    world.put(cat[a].__class__(**{**cat[a].__dict__, "x": 100.0, "y": 100.0, "phi_deg": 20.0}))
    world.put(cat[b].__class__(**{**cat[b].__dict__, "epc": b, "x": 300.0, "y": 200.0, "phi_deg": 200.0}))
    async with running(app) as client:

        async def both_ambiguous():
            poller.push([a, b])
            got = [(await client.get(f"/pose/{e}")).json() for e in (a, b)]
            return got if all(p["status"] == "ambiguous" and p["candidates"] for p in got) else None

        for pose in await wait_for(both_ambiguous):
            assert pose["P"] is None and pose["present"] is True
            assert sorted(round(c["P"][0]) for c in pose["candidates"]) == [100, 300]
        world.remove(b)

        async def a_posed():
            poller.push([a])  # b is no longer read: it departs after the lost timeout
            r = (await client.get(f"/pose/{a}")).json()
            return r if r["status"] == "ok" else None

        pose = await wait_for(a_posed)
        p_true, _ = _truth(world, a)
        assert np.linalg.norm(np.array(pose["P"]) - p_true) < 1.0 and pose["candidates"] is None
        assert (await client.get(f"/pose/{b}")).json()["present"] is False


async def test_failure_flags_of_epcs_that_never_get_a_pml_are_forgotten_with_the_tag():
    app, poller, _ = build_test_app()
    unknown = "E2801160600002084E3F1A2B"
    async with running(app) as client:
        orch = app.state.service.orchestrator
        poller.push([unknown])
        await pose_when(client, unknown, "pml_error")
        assert ("pml", unknown) in orch._failing

        async def gone():
            poller.push([])
            return (await client.get(f"/pose/{unknown}")).json()["present"] is False

        await wait_for(gone)
        # Long after it left, the tag is forgotten and its failure flag with it.
        orch.tags[unknown].last_seen -= 3600
        await orch.check_health()
        assert unknown not in orch.tags and not any(k[1] == unknown for k in orch._failing)


async def test_the_failure_flags_are_bounded(monkeypatch):
    import app.service.orchestrator as orchestrator

    monkeypatch.setattr(orchestrator, "MAX_FAILING", 3)
    app, _, _ = build_test_app()
    async with running(app):
        orch = app.state.service.orchestrator
        for i in range(10):
            orch._once("pml", f"{i:024X}", "failure %s", i)
        assert list(orch._failing) == [("pml", f"{i:024X}") for i in (7, 8, 9)]


async def test_poses_are_paginated_and_without_limit_all_come_back():
    app, _, _ = build_test_app()
    async with running(app) as client:
        orch = app.state.service.orchestrator
        epcs = [f"{i:024X}" for i in range(5)]
        for epc in epcs:
            orch._put_status(epc, "pending", "test")
        r = await client.get("/poses")
        assert [p["epc"] for p in r.json()] == epcs and r.headers["x-total-count"] == "5"
        assert "link" not in r.headers
        r = await client.get("/poses", params={"limit": 2})
        assert [p["epc"] for p in r.json()] == epcs[:2]
        assert r.headers["link"] == '</poses?offset=2&limit=2>; rel="next"'
        seen = []
        url: str | None = "/poses?limit=2"
        while url:
            r = await client.get(url)
            seen += [p["epc"] for p in r.json()]
            link = r.headers.get("link")
            url = link.split(">")[0].lstrip("<") if link else None
        assert seen == epcs
        r = await client.get("/poses", params={"limit": 2, "offset": 4, "present": "false"})
        assert [p["epc"] for p in r.json()] == epcs[4:] and r.headers["x-total-count"] == "5"
        for bad in ({"limit": 0}, {"offset": -1}, {"limit": 10_001}):
            r = await client.get("/poses", params=bad)
            assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
