"""`RFID_POSE_POSE__MAX_XY_95` through the real service: a pose less precise than the limit is
`uncertain` (P and R still given), and `ok` again once its bound is within the limit. The bounds are
in every place a pose is shown: REST, the websocket snapshot, the CLI line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from service_doubles import (
    THESIS_EPC,
    build_test_app,
    catalogue,
    pose_when,
    running,
    service_settings,
)

pytestmark = pytest.mark.timeout(90)
ROOT = Path(__file__).resolve().parents[1]


async def test_uncertain_raised_and_cleared():
    settings = service_settings(pose={"repose_interval_s": 0.2, "max_xy_95": 1e-6})
    app, poller, world = build_test_app(settings)
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        poller.push([THESIS_EPC])
        pose = await pose_when(client, THESIS_EPC, "uncertain")
        assert pose["P"] is not None and pose["R"] is not None
        assert pose["uncertainty"]["xy_95"] > 1e-6 and "exceeds the limit" in pose["detail"]
        orch = app.state.service.orchestrator
        orch.max_xy_95 = 10.0  # as if the view got better: the next re-pose is within the limit
        poller.push([THESIS_EPC])
        pose = await pose_when(client, THESIS_EPC, "ok")
        assert pose["detail"] is None and pose["uncertainty"]["xy_95"] < 10.0
        orch.max_xy_95 = 1e-6
        poller.push([THESIS_EPC])
        await pose_when(client, THESIS_EPC, "uncertain")
        metrics = (await client.get("/metrics")).text
        assert 'status="uncertain"' in metrics


async def test_bounds_in_rest_and_poses_list_without_a_limit():
    app, poller, world = build_test_app()
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        poller.push([THESIS_EPC])
        pose = await pose_when(client, THESIS_EPC, "ok")
        u = pose["uncertainty"]
        assert 0 < u["xy_95"] < 2.0 and 0 < u["angle_95_deg"] < 2.0 and u["z_95"] == 0.0
        listed = (await client.get("/poses")).json()
        assert any(p["epc"] == THESIS_EPC and p["uncertainty"] == u for p in listed)


def test_cli_detect_line_carries_the_bounds():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "app",
            "detect",
            str(ROOT / "app/samples/shelf.png"),
            "--calibration",
            str(ROOT / "app/samples/shelf_calibration.json"),
            "--dims",
            "152",
            "101.6",
            "50.8",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    line = json.loads(out.stdout.splitlines()[0])
    assert set(line["poses"][0]["uncertainty"]) == {"xy_95", "z_95", "angle_95_deg"}
