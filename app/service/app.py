"""`create_app(settings)`: the FastAPI application and the lifespan that owns the drivers.

No module-level app or settings: each call builds a fresh, independent instance (its own metrics
registry, pose store, hub), which is what lets tests run several side by side. The lifespan builds
the parts from the settings (reader + poller, presence tracker, PML client, camera, calibration),
starts the orchestrator, and on shutdown stops them in reverse order. `Parts` lets a test or the
demo hand in some of them ready-made (the demo's synthetic world, a test double); whatever is not
given is built from the settings.

`build_parts` is also what `rfid-pose serve` calls before binding the port, so that a bad
calibration file or an unknown reader protocol stops the program with one clear line.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi

from app import __version__
from app.pose.heap import keep_frame_buffers
from app.service import memory
from app.service.hub import Hub
from app.service.metrics import ServiceMetrics, counter, gauge, labelled_counter
from app.service.middleware import ServiceMiddleware
from app.service.openapi import tidy_openapi
from app.service.orchestrator import Orchestrator
from app.service.pose_store import PoseStore, StoredPose
from app.service.problems import install_problem_handlers
from app.service.process_metrics import process_gauges
from app.service.routes import dashboard, detect, docs, frame, health, metrics, poses, tags, ws
from app.service.service import Service
from app.service.supervisor import close_all
from app.service.uploads import UploadPool
from app.settings import Settings, SettingsError
from drivers.cameras.base import Camera

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"


@dataclass
class Parts:
    """Ready-made parts; None means "build it from the settings"."""

    poller: Any | None = None
    presence: Any | None = None
    pml: Any | None = None
    camera: Camera | None = None
    calibration: Any | None = None
    world: Any | None = None  # the synthetic camera's scene (app.sim.world.World), for the demo
    camera_model: Any | None = None  # app.sim.render.CameraModel of the synthetic camera
    analyse: Any | None = None  # (image, calibration, dims, method) -> FrameAnalysis
    to_pose: Any | None = None  # detection_to_pose
    no_reader: bool = False  # run without any reader (tests of the HTTP surface only)


def _calibration(settings: Settings, parts: Parts) -> Any:
    from app.pose.calibration import CalibrationError, load_calibration
    from drivers.cameras.registry import parse_camera_source

    if parts.calibration is not None:
        return parts.calibration
    if settings.camera.calibration is not None:
        try:
            return load_calibration(settings.camera.calibration)
        except CalibrationError as exc:
            raise SettingsError(f"RFID_POSE_CAMERA__CALIBRATION: {exc}") from None
    if parse_camera_source(settings.camera.source).kind == "synthetic":
        return _camera_model(settings, parts).to_calibration()
    raise SettingsError(
        f"RFID_POSE_CAMERA__CALIBRATION is not set: a {settings.camera.source.split(':')[0]} camera needs a "
        "calibration file (SPEC §6; make one with `rfid-pose calibrate`)"
    )


def _camera_model(settings: Settings, parts: Parts) -> Any:
    if parts.camera_model is None:
        from app.sim.render import CameraModel

        parts.camera_model = CameraModel.thesis_bench(
            settings.camera.width or 640, settings.camera.height or 480
        )
    return parts.camera_model


def build_parts(settings: Settings, parts: Parts | None = None) -> Parts:
    """Every part not given, built (not started) from `settings`; SettingsError when one can't be."""
    parts = Parts(**vars(parts)) if parts is not None else Parts()
    parts.calibration = _calibration(settings, parts)
    if parts.camera is None:
        from app.cameras import create_camera
        from drivers.cameras.registry import parse_camera_source

        kind = parse_camera_source(settings.camera.source).kind
        extra: dict[str, Any] = {}
        if kind == "synthetic":
            extra["camera_model"] = _camera_model(settings, parts)
            if parts.world is not None:
                extra["world"] = parts.world
        try:
            parts.camera = create_camera(
                settings.camera.source, width=settings.camera.width, height=settings.camera.height, **extra
            )
        except (ValueError, OSError) as exc:
            raise SettingsError(f"RFID_POSE_CAMERA__SOURCE: {exc}") from None
    if parts.poller is None and not parts.no_reader:
        from drivers.readers.poller import ReaderPoller
        from drivers.readers.registry import create_reader

        if not settings.reader.url:
            raise SettingsError(
                "RFID_POSE_READER__URL is not set: give the reader's device path (/dev/ttyUSB0) or a "
                "pyserial URL (socket://host:2189), for LLRP tcp://host:5084; `rfid-pose demo` runs with a "
                "simulated reader instead"
            )
        try:
            reader = create_reader(
                settings.reader.protocol, settings.reader.url, **settings.reader.reader_options()
            )
        except ValueError as exc:
            raise SettingsError(f"RFID_POSE_READER__PROTOCOL / options: {exc}") from None
        parts.poller = ReaderPoller(reader, poll_interval_s=settings.reader.poll_interval_s)
    if parts.presence is None:
        from app.presence import PresenceTracker

        parts.presence = PresenceTracker(
            reads_to_arrive=settings.reader.reads_to_arrive,
            window_s=settings.reader.window_s,
            lost_timeout_s=settings.reader.lost_timeout_s,
        )
    if parts.pml is None:
        from app.pml.client import PmlClient

        p = settings.pml
        try:
            parts.pml = PmlClient(
                p.url_template,
                connect_timeout_s=p.connect_timeout_s,
                read_timeout_s=p.read_timeout_s,
                retries=p.retries,
                ttl_s=p.ttl_s,
                max_bytes=p.max_bytes,
                default_unit=p.default_unit,
            )
        except ValueError as exc:
            raise SettingsError(f"RFID_POSE_PML__URL_TEMPLATE: {exc}") from None
    if parts.analyse is None:
        from app.pose.estimate import analyse_frame

        def analyse(image: Any, calibration: Any, dims: Any, method: str) -> Any:
            return analyse_frame(image, calibration, dims, method=method)

        parts.analyse = analyse
    if parts.to_pose is None:
        from app.pose.estimate import detection_to_pose

        parts.to_pose = detection_to_pose
    return parts


def _collect(svc: Service) -> Any:
    """Scrape-time metrics read from the counters the parts keep anyway."""
    hub = svc.hub.stats
    yield gauge("ws_clients", "websocket clients connected", hub.clients)
    yield counter("ws_messages_delivered", "pose messages written to websockets", hub.delivered)
    yield counter("ws_messages_conflated", "undelivered poses replaced by a newer one", hub.conflated)
    yield counter("ws_closed_slow", "websocket clients closed for lagging (1013)", hub.closed_slow)
    yield counter("ws_refused", "websocket clients refused over the client limit (1013)", hub.refused)
    yield counter("pose_changes_published", "pose changes handed to the hub", hub.published)
    yield gauge("poses_stored", "EPCs in the pose store", len(svc.store))
    yield from process_gauges()
    if svc.uploads is not None:
        counts = svc.uploads.counts
        yield labelled_counter("detect_uploads", "POST /detect uploads by outcome", "outcome", counts)
        yield gauge("detect_slots_taken", "POST /detect pool slots in use", svc.uploads.taken)
    orch = svc.orchestrator
    if orch is None:
        return
    yield gauge("tags_present", "EPCs present in the field", len(orch.present))
    yield gauge("pose_queue", "EPCs waiting for a pose", orch.stats()["queued"])
    for name, h in orch.health.items():
        yield gauge("component_up", "1 when the component answers", 1 if h.ok else 0, {"component": name})
    yield labelled_counter(
        "task_failures",
        "background loops that raised (each was restarted)",
        "loop",
        {name: st.failures for name, st in orch.supervisor.loops.items()},
    )
    if orch.poller is not None:
        st = orch.poller.status()
        yield counter("reader_rounds", "inventory rounds completed by the reader", st.rounds)
        yield counter("reader_reconnects", "reader reconnects", st.reconnects)
        yield labelled_counter("reader_errors", "reader errors by kind", "kind", dict(st.errors))
    cam = orch.camera.status()
    yield counter("camera_frames", "frames the camera produced", cam.frames)
    yield counter("camera_dropped_frames", "frames replaced before anyone asked for them", cam.dropped)
    yield counter("camera_reconnects", "camera re-opens", cam.reconnects)
    yield labelled_counter("camera_errors", "camera errors by kind", "kind", dict(cam.errors))
    stats = orch.pml.stats()
    yield labelled_counter(
        "pml_client", "PML client counters", "counter", {k: int(v) for k, v in stats.items()}
    )


def _openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schema = tidy_openapi(schema)
    schema.setdefault("components", {}).setdefault("securitySchemes", {})["bearer"] = {
        "type": "http",
        "scheme": "bearer",
        "description": (
            "needed on every route but /healthz, / (the dashboard page) and its /static/* and "
            "/docs-static/* files when RFID_POSE_API_TOKEN is set"
        ),
    }
    for path, ops in schema.get("paths", {}).items():
        if path == "/healthz":
            continue
        for op in ops.values():
            if isinstance(op, dict):
                op["security"] = [{"bearer": []}, {}]
                op.setdefault("responses", {}).setdefault(
                    "401",
                    {
                        "description": "a token is set and the request did not carry it",
                        "content": {
                            "application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}
                        },
                    },
                )
    app.openapi_schema = schema
    return schema


def create_app(settings: Settings, *, parts: Parts | None = None) -> FastAPI:
    """A new service instance. Parts are built and started by the lifespan, not here."""
    metrics_ = ServiceMetrics()
    hub = Hub(max_lag_s=settings.ws.max_lag_s, max_pending=settings.ws.max_pending)

    pose_sinks: list[Any] = []  # adapters fed with every change, like the hub (the MQTT publisher)

    def on_change(stored: StoredPose) -> None:
        if stored.pose.epc is not None:
            hub.publish(stored.pose.epc, stored.json.decode())
            for sink in pose_sinks:
                sink(stored)

    store = PoseStore(on_change=on_change)
    svc = Service(settings=settings, store=store, hub=hub, metrics=metrics_)
    metrics_.add_collector(lambda: _collect(svc))
    from app.mqtt.publisher import publisher_from_settings

    mqtt = publisher_from_settings(settings, snapshot=store.all)  # None while RFID_POSE_MQTT__URL is unset
    if mqtt is not None:
        pose_sinks.append(mqtt.offer)
        metrics_.add_collector(mqtt.collect)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        built = build_parts(settings, parts)
        assert built.presence is not None and built.pml is not None and built.calibration is not None
        assert built.analyse is not None and built.to_pose is not None and built.camera is not None
        orch = Orchestrator(
            poller=built.poller,
            presence=built.presence,
            pml=built.pml,
            camera=built.camera,
            calibration=built.calibration,
            store=store,
            hub=hub,
            metrics=metrics_,
            analyse=built.analyse,
            to_pose=built.to_pose,
            epc_to_urn=_urn,
            method=settings.pose.method,
            repose_interval_s=settings.pose.repose_interval_s,
            capture_timeout_s=settings.camera.capture_timeout_s,
            lost_timeout_s=settings.reader.lost_timeout_s,
            workers=settings.pose.workers,
            max_xy_95=settings.pose.max_xy_95,
            shelf_policy=_shelf_policy(settings, built.calibration.units),
        )
        if mqtt is not None:
            await mqtt.start()
        try:
            await orch.start()
        except BaseException:
            await orch.stop()  # whatever started is closed again
            if mqtt is not None:
                await mqtt.stop()
            raise
        hub.start(orch.supervisor.spawn)
        orch.supervisor.spawn("loop lag", metrics_.watch_loop_lag)
        orch.supervisor.spawn("native heap trim", memory.trim_native_heap)
        keep_frame_buffers()  # frame-sized buffers stay in the C heap between frames (app.pose.heap)
        svc.uploads = UploadPool(
            workers=settings.http.detect_workers, deadline_s=settings.http.detect_timeout_s
        )
        svc.orchestrator = orch
        log.info(
            "service up: reader %s at %s, camera %s, PML %s, calibration %s %sx%s",
            settings.reader.protocol,
            settings.reader.url if built.poller is not None else "(none)",
            settings.camera.source,
            settings.pml.url_template,
            built.calibration.units,
            *built.calibration.image_size,
        )
        memory.freeze_startup_objects()  # last: everything start-up made is alive for good
        try:
            yield
        finally:
            svc.orchestrator = None
            uploads, svc.uploads = svc.uploads, None
            if uploads is not None:
                await uploads.close()  # waiting uploads get 503, running ones are abandoned
            await close_all([("websocket hub", hub.close)])
            await orch.stop()
            if mqtt is not None:
                await mqtt.stop()  # after the orchestrator: its last changes go out before `offline`
            log.info("service stopped")

    app = FastAPI(
        title="rfid-pose",
        version=__version__,
        description=(
            "Pose of RFID-tagged boxes from a reader, their PML and one camera frame (after Lewis, MIT "
            "2002). Errors are RFC 9457 problem bodies (application/problem+json)."
        ),
        lifespan=lifespan,
        docs_url=None,  # served from local files by app.service.routes.docs (no CDN)
        redoc_url=None,
    )
    app.state.service = svc
    app.state.mqtt = mqtt
    install_problem_handlers(app)
    for module in (poses, tags, detect, health, metrics, ws, frame, dashboard):
        app.include_router(module.router)
    app.include_router(docs.router)
    if (assets := docs.assets_dir()) is not None:
        from fastapi.staticfiles import StaticFiles

        app.mount(docs.ASSETS_PREFIX, StaticFiles(directory=assets), name="docs-static")
    if STATIC_DIR.is_dir():
        from fastapi.staticfiles import StaticFiles

        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    token = settings.api_token.get_secret_value() if settings.api_token is not None else None
    app.add_middleware(
        ServiceMiddleware,
        token=token,
        max_body_bytes=settings.http.max_upload_bytes + 64_000,
        metrics=metrics_,
        lookup=lambda epc: found.json if (found := store.get(epc)) is not None else None,
    )
    if settings.http.cors_origins:
        # Added last = outermost, so that preflight requests (which carry no token) are answered.
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.http.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _shelf_policy(settings: Settings, units: str) -> Any | None:
    """The shelf policy from the settings (None: the thesis policy); tolerances in the calibration's unit."""
    if settings.pose.policy != "shelf":
        return None
    from app.shelf_policy import ShelfPolicy
    from app.units import convert_length

    return ShelfPolicy(
        continuity_distance=convert_length(settings.pose.continuity_mm, "mm", units),
        continuity_deg=settings.pose.continuity_deg,
        zones=settings.pose.zones,
    )


def _urn(epc: str) -> str | None:
    from app.epc import epc_to_urn

    return epc_to_urn(epc)
