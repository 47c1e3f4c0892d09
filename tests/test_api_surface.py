"""The HTTP surface around the poses: auth, problem JSON for every error, health, metrics, OpenAPI, CORS."""

from __future__ import annotations

import pytest
from service_doubles import (
    CARTON_EPC,
    THESIS_EPC,
    build_test_app,
    catalogue,
    pose_when,
    running,
    service_settings,
    wait_for,
)

pytestmark = pytest.mark.timeout(60)

TOKEN = "s3cret-token-for-tests"


async def test_unknown_route_and_wrong_method_are_problem_json_never_html():
    app, _, _ = build_test_app()
    async with running(app) as client:
        r = await client.get("/nope")
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
        assert r.json() == {
            "type": "about:blank",
            "title": "Not Found",
            "status": 404,
            "detail": "no route /nope",
        }
        r = await client.delete(f"/pose/{THESIS_EPC}")
        assert r.status_code == 405 and r.headers["content-type"] == "application/problem+json"
        assert "allow" in r.headers and r.json()["status"] == 405
        r = await client.post("/poses")
        assert r.status_code == 405


async def test_an_unexpected_error_is_a_500_problem_with_an_id(caplog):
    app, _, _ = build_test_app()

    @app.get("/boom")
    async def boom() -> None:
        raise RuntimeError("secret internals")

    async with running(app) as client:
        r = await client.get("/boom")
    assert r.status_code == 500 and r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert "secret internals" not in r.text and body["error_id"] in body["detail"]
    assert sum("unhandled error" in rec.getMessage() for rec in caplog.records) == 1  # logged once


async def test_token_guards_everything_but_healthz():
    app, poller, world = build_test_app(service_settings(api_token=TOKEN))
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        assert (await client.get("/healthz")).status_code == 200
        for path in (
            f"/pose/{THESIS_EPC}",
            "/poses",
            "/tags",
            "/readyz",
            "/metrics",
            "/openapi.json",
            "/docs",
            "/x",
        ):
            for headers in (
                {},
                {"Authorization": "Bearer wrong-token-xx"},
                {"Authorization": f"Basic {TOKEN}"},
                {"Authorization": "Bearer"},
            ):
                r = await client.get(path, headers=headers)
                assert r.status_code == 401, (path, headers)
                assert r.headers["content-type"] == "application/problem+json"
                assert r.headers["www-authenticate"].startswith("Bearer")
        r = await client.post("/detect", files={"image": ("a.png", b"x")})
        assert r.status_code == 401
        good = {"Authorization": f"Bearer {TOKEN}"}
        poller.push([THESIS_EPC])

        async def posed():
            r = await client.get(f"/pose/{THESIS_EPC}", headers=good)
            return r.status_code == 200 and r.json()["status"] == "ok"

        await wait_for(posed)
        assert (await client.get("/metrics", headers=good)).status_code == 200
        assert (await client.get("/openapi.json", headers=good)).status_code == 200


def test_short_token_is_refused_and_empty_means_none():
    from app.settings import SettingsError, load_settings

    with pytest.raises(SettingsError, match=r"RFID_POSE_API_TOKEN: .*at least 8"):
        load_settings(api_token="short")
    assert load_settings(api_token="").api_token is None


async def test_healthz_and_readyz():
    app, poller, _ = build_test_app()
    async with running(app) as client:
        r = await client.get("/healthz")
        assert r.status_code == 200 and r.json()["status"] == "ok"
        r = await client.get("/readyz")
        assert r.status_code == 503 and r.json()["components"]["reader"]["ok"] is False  # no round yet
        poller.push([])  # an empty round is the reader answering too

        async def ready():
            r = await client.get("/readyz")
            return r if r.status_code == 200 else None

        r = await wait_for(ready)
        body = r.json()
        assert body["ready"] is True and set(body["components"]) == {"reader", "camera", "pml", "tasks"}
        assert body["components"]["camera"]["info"]["source"] == "synthetic"


async def test_readyz_is_503_while_the_pml_store_is_down():
    from app.pml.client import PmlClient

    dead = PmlClient(
        "http://127.0.0.1:9/{epc}.xml", connect_timeout_s=0.2, retries=0
    )  # port 9: discard, closed
    app, _, _ = build_test_app(pml=dead)
    async with running(app) as client:
        orch = app.state.service.orchestrator
        await orch.check_health()
        r = await client.get("/readyz")
        assert r.status_code == 503 and r.json()["components"]["pml"]["ok"] is False
        assert "pml" in r.json()["detail"]


async def test_metrics_exposes_counters_without_epc_labels():
    app, poller, world = build_test_app()
    world.put(catalogue()[THESIS_EPC])
    async with running(app) as client:
        poller.push([THESIS_EPC])

        async def posed():
            return (await client.get(f"/pose/{THESIS_EPC}")).json()["status"] == "ok"

        await wait_for(posed)
        await client.get("/pose/nothex")
        r = await client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    for name in (
        "rfid_pose_poses_total",
        "rfid_pose_http_requests_total",
        "rfid_pose_pose_core_seconds_bucket",
        "rfid_pose_event_loop_lag_seconds_bucket",
        "rfid_pose_tags_present",
        "rfid_pose_camera_frames_total",
        "rfid_pose_ws_clients",
        "rfid_pose_presence_events_total",
    ):
        assert name in text, name
    assert THESIS_EPC not in text and "nothex" not in text
    assert 'route="/pose/{epc}"' in text and 'status="422"' in text


async def test_metrics_count_the_rejected_blobs_by_the_check_that_rejected_them():
    # The thesis box on the shelf, the carton's tag in the field: the thesis pattern is a blob whose
    # size fits no carton at any feasible height.
    app, poller, world = build_test_app()
    world.put(catalogue()[THESIS_EPC], tag=False)
    async with running(app) as client:
        pose = await pose_when(client, CARTON_EPC, "not_in_view", reading=(poller, [CARTON_EPC]))
        text = (await client.get("/metrics")).text
    assert pose["P"] is None
    (line,) = [ln for ln in text.splitlines() if ln.startswith("rfid_pose_rejected_blobs_total{")]
    assert line.startswith('rfid_pose_rejected_blobs_total{kind="size"} ') and float(line.split()[-1]) >= 1


async def test_openapi_documents_the_contract():
    app, _, _ = build_test_app()
    async with running(app) as client:
        spec = (await client.get("/openapi.json")).json()
        assert (await client.get("/docs")).status_code == 200
    paths = spec["paths"]
    for p in ("/pose/{epc}", "/poses", "/tags", "/detect", "/healthz", "/readyz", "/metrics"):
        assert p in paths, p
    pose_get = paths["/pose/{epc}"]["get"]
    assert {"200", "404", "409", "422", "504"} <= set(pose_get["responses"])
    assert "examples" in pose_get["responses"]["200"]["content"]["application/json"]
    assert "application/problem+json" in pose_get["responses"]["404"]["content"]
    assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert "security" not in paths["/healthz"]["get"]
    pose_schema = spec["components"]["schemas"]["Pose"]
    for field in (
        "epc",
        "P",
        "R",
        "units",
        "side",
        "theta_deg",
        "delta_deg",
        "euler_xyz_deg",
        "euler_zyz_deg",
        "quaternion",
        "image_px",
        "dims",
        "captured_at",
        "frame",
        "present",
        "method",
        "quality",
        "status",
    ):
        assert field in pose_schema["properties"], field


async def test_cors_origins_are_configurable():
    app, _, _ = build_test_app(
        service_settings(http={"cors_origins": "http://dash.example"}, api_token=TOKEN)
    )
    async with running(app) as client:
        pre = await client.options(
            "/poses",
            headers={
                "Origin": "http://dash.example",
                "Access-Control-Request-Method": "GET",
                "Access-Control-Request-Headers": "authorization",
            },
        )
        assert pre.status_code == 200  # preflight needs no token
        assert pre.headers["access-control-allow-origin"] == "http://dash.example"
        r = await client.get("/healthz", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in r.headers


async def test_the_stored_json_fast_path_answers_like_the_route():
    app, poller, world = build_test_app(service_settings(api_token=TOKEN))
    world.put(catalogue()[THESIS_EPC])
    good = {"Authorization": f"Bearer {TOKEN}"}
    async with running(app) as client:
        poller.push([THESIS_EPC])

        async def posed():
            r = await client.get(f"/pose/{THESIS_EPC.lower()}", headers=good)
            return r.status_code == 200 and r.json()["status"] == "ok"

        await wait_for(posed)
        fast = await client.get(f"/pose/{THESIS_EPC}", headers=good)  # plain hex: middleware fast path
        lower = await client.get(f"/pose/{THESIS_EPC.lower()}", headers=good)  # either case is the fast path
        routed = await client.get(f"/pose/{THESIS_EPC}?fresh=false", headers=good)  # a query: the route
        assert lower.content == fast.content
        assert fast.status_code == routed.status_code == 200
        assert fast.content == routed.content and fast.headers["content-type"] == "application/json"
        assert (await client.get(f"/pose/{THESIS_EPC}")).status_code == 401  # the fast path is behind auth
        text = (await client.get("/metrics", headers=good)).text
    line = next(
        ln
        for ln in text.splitlines()
        if ln.startswith('rfid_pose_http_requests_total{method="GET",route="/pose/{epc}",status="200"}')
    )
    assert float(line.split()[-1]) >= 2
