"""The orchestrator with every real part in one process: the reader simulator on a pseudo-terminal
(R2000 and BRI), the real driver and poller, the real presence tracker, the PML client over the real
store app, the synthetic camera rendering the same World whose TagField the simulator reads."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from service_doubles import (
    CARTON_EPC,
    THESIS_EPC,
    catalogue,
    running,
    service_settings,
    store_pml_client,
    wait_for,
)

from app.service.app import Parts, create_app
from app.sim.render import box_pose
from app.sim.world import World
from drivers.readers.simserver import ReaderSimulator

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
async def sim_world():
    sims = []

    async def make(protocol: str):
        sim = ReaderSimulator(protocol, seed=1, unplug_downtime_s=1.5)
        sims.append(sim)
        path = await sim.start_pty()
        return sim, path, World(sim.field)

    yield make
    for sim in sims:
        await sim.stop()


def _app(path: str, protocol: str, world: World, **settings):
    s = service_settings(
        reader={
            "protocol": protocol,
            "url": path,
            "poll_interval_s": 0.05,
            "reads_to_arrive": 2,
            "lost_timeout_s": 0.6,
        },
        **{"pose": {"repose_interval_s": 0.3}, **settings},
    )
    return create_app(s, parts=Parts(world=world, pml=store_pml_client()))


@pytest.mark.parametrize("protocol", ["r2000", "bri"])
async def test_arrive_pose_move_leave_with_the_real_reader(sim_world, protocol):
    _, path, world = await sim_world(protocol)
    app = _app(path, protocol, world)
    box = replace(catalogue()[CARTON_EPC], side_up=4, phi_deg=250.0, x=180.0, y=140.0)
    async with running(app) as client:

        async def ready():
            return (await client.get("/readyz")).status_code == 200

        await wait_for(ready)
        world.put(box)

        async def pose_matching_truth():
            r = await client.get(f"/pose/{CARTON_EPC}")
            if r.status_code != 200 or r.json()["status"] != "ok":
                return None
            p_true, r_true = box_pose(world.boxes()[0].placement())
            pose = r.json()
            if np.linalg.norm(np.array(pose["P"]) - p_true) < 1.0 and np.allclose(
                pose["R"], r_true, atol=0.005
            ):
                return pose
            return None

        pose = await wait_for(pose_matching_truth)
        assert pose["side"] == 4 and pose["antenna"] == 1 and pose["present"] is True
        tags = (await client.get("/tags")).json()
        assert [t["epc"] for t in tags] == [CARTON_EPC] and tags[0]["present"] is True

        world.move(CARTON_EPC, x=230.0, phi_deg=10.0, side_up=5)  # re-posed at the re-pose interval
        pose = await wait_for(pose_matching_truth)
        assert pose["side"] == 5 and math.isclose(pose["phi_deg"], 10.0, abs_tol=0.5)

        world.remove_tag(CARTON_EPC)

        async def departed():
            return (await client.get(f"/pose/{CARTON_EPC}")).json()["present"] is False

        await wait_for(departed)
        last = (await client.get(f"/pose/{CARTON_EPC}")).json()
        assert last["status"] == "ok" and last["P"] is not None


async def test_thesis_policy_a_second_box_makes_both_ambiguous(sim_world):
    _, path, world = await sim_world("r2000")
    app = _app(path, "r2000", world, pose={"repose_interval_s": 0.3, "policy": "thesis"})
    cat = catalogue()
    async with running(app) as client:
        world.put(replace(cat[THESIS_EPC], x=150.0, y=150.0))

        async def status(epc, want):
            r = await client.get(f"/pose/{epc}")
            return r.status_code == 200 and r.json()["status"] == want

        await wait_for(lambda: status(THESIS_EPC, "ok"))
        world.put(replace(cat[CARTON_EPC], x=340.0, y=230.0))
        await wait_for(lambda: status(THESIS_EPC, "ambiguous"))
        await wait_for(lambda: status(CARTON_EPC, "ambiguous"))
        world.remove(CARTON_EPC)
        await wait_for(lambda: status(THESIS_EPC, "ok"))


async def test_reader_unplug_shows_then_recovers(sim_world):
    sim, path, world = await sim_world("r2000")
    app = _app(
        path,
        "r2000",
        world,
    )
    app.state.service  # noqa: B018 (the service exists before the lifespan starts)
    async with running(app) as client:
        world.put(replace(catalogue()[THESIS_EPC], x=200.0, y=150.0))

        async def status(want):
            r = await client.get(f"/pose/{THESIS_EPC}")
            return r.status_code == 200 and r.json()["status"] == want

        await wait_for(lambda: status("ok"))
        orch = app.state.service.orchestrator
        orch.reader_down_after_s = 0.2
        sim.inject("unplug", downtime_s=3.0)

        async def reader_down():
            await orch.check_health()
            r = await client.get("/readyz")
            return r.status_code == 503 and r.json()["components"]["reader"]["ok"] is False

        await wait_for(reader_down)
        r = (await client.get(f"/pose/{THESIS_EPC}")).json()
        assert r["status"] in ("reader_error", "ok")  # reader_error unless it already departed and returned
        await wait_for(lambda: status("ok"))  # the pty comes back, the poller reconnects, the box is re-posed
        st = orch.poller.status()
        assert st.reconnects >= 1
