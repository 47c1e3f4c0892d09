"""The service's pipeline: reader rounds → presence → (on arrival) PML → capture → pose core → store.

Everything here runs on the event loop except the pose core and the synthetic renderer, which run in
a bounded thread pool (`pose.workers` threads): OpenCV releases the GIL in its heavy calls, so the
loop keeps answering while a frame is posed.

Policy `shelf` (the default, SPEC §12): every present EPC is posed. A decision round takes one frame
for all of them: the dimensions of every present EPC go to the pose core at once, and the pure
`app.shelf_policy.ShelfPolicy` (fed with the presence events too) says which pattern is whose, or
`ambiguous` (with the candidates) or `not_in_view`.

Policy `thesis` (10.4): a pose is computed only when exactly one EPC is present in the field. With
several, each present EPC gets `status: "ambiguous"` until one is left, which is then posed again.
A frame in which more than one pattern matches the box's dimensions is ambiguous too: nothing says
which of them carries the tag.

Pose requests are conflated per EPC (`_queue` holds each EPC at most once), so a flood of reasons to
re-pose (arrival, the re-pose timer, `?fresh=true`) costs one capture per EPC per worker pass and the
queue is bounded by the number of present EPCs. Every failure is stored as that EPC's status
(`pml_error`, `camera_error`, `no_pattern`, `reader_error`), counted in the metrics, logged once per
episode, and the loop goes on.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter, OrderedDict
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from app.models import DimsModel, Pose, PoseCandidate, PoseStatus
from app.pose.dims import Dims
from app.service.hub import Hub
from app.service.metrics import ServiceMetrics
from app.service.pose_store import PoseStore, StoredPose
from app.service.supervisor import Supervisor, SupervisorHealth, close_all
from app.service.threads import DaemonExecutor
from app.shelf_round import shelf_search
from app.trust import gate
from drivers.cameras.base import Camera, CameraError, Frame
from drivers.supervision import Spawn

log = logging.getLogger(__name__)

MAX_FAILING = 10_000  # (stage, EPC) failure flags kept for log-once; aged out with the tags too


# -- the parts it drives (structural types, so tests can hand in small doubles) --------------------


class ReadLike(Protocol):
    epc: str
    antenna: int
    rssi_dbm: float | None
    seen_at: float


class PresenceEventLike(Protocol):
    kind: str  # "arrived" | "departed"
    epc: str
    antenna: int | None


class PresenceLike(Protocol):
    def update(self, reads: Sequence[Any]) -> Sequence[Any]: ...

    def expire(self) -> Sequence[Any]: ...


class PollerLike(Protocol):
    def __aiter__(self) -> AsyncIterator[list[Any]]: ...

    def start(self, spawn: Spawn | None = None) -> None: ...

    async def stop(self) -> None: ...

    def status(self) -> Any: ...

    @property
    def outage_since(self) -> float | None: ...


class PmlLike(Protocol):
    async def get(self, epc: str) -> Any: ...

    async def check(self) -> bool: ...

    def stats(self) -> dict[str, int]: ...

    async def aclose(self) -> None: ...


class FrameAnalysisLike(Protocol):
    detections: list[Any]
    rejections: list[Any]
    candidates: int


Analyse = Callable[[np.ndarray, Any, Any, str], FrameAnalysisLike]  # dims: one Dims or a list of them
ToPose = Callable[..., Pose]


class NotPresent(Exception):
    """A fresh pose was asked for an EPC that is not in the field now."""


@dataclass
class TagState:
    epc: str
    antenna: int
    rssi_dbm: float | None
    last_seen: float  # monotonic
    reads: int = 0
    present: bool = False
    arrived_at: float | None = None


@dataclass
class Health:
    ok: bool = False
    detail: str = "not checked yet"
    since: float = field(default_factory=time.monotonic)

    def set(self, ok: bool, detail: str) -> bool:
        """Record a state; True when it changed (so the caller logs only transitions)."""
        changed = ok != self.ok
        if changed:
            self.since = time.monotonic()
        self.ok, self.detail = ok, detail
        return changed


def _status_pose(
    epc: str,
    status: PoseStatus,
    detail: str | None,
    *,
    units: str,
    present: bool,
    antenna: int | None,
    urn: str | None,
    dims: Dims | None = None,
    frame: Frame | None = None,
) -> Pose:
    return Pose(
        epc=epc,
        status=status,
        detail=detail,
        P=None,
        R=None,
        units=units,
        side=None,
        theta_deg=None,
        delta_deg=None,
        phi_deg=None,
        euler_xyz_deg=None,
        euler_zyz_deg=None,
        quaternion=None,
        image_px=None,
        dims=DimsModel(**dims.as_dict()) if dims is not None else None,
        captured_at=frame.captured_at if frame is not None else None,
        frame=frame.index if frame is not None else None,
        present=present,
        method=None,
        antenna=antenna,
        urn=urn,
    )


def _moved(old: Pose | None, new: Pose) -> bool:
    """A pose worth a log line: the first ok one, another side, or a move of 1 unit / 1 degree."""
    if old is None or old.status != "ok" or old.P is None or new.P is None or old.side != new.side:
        return True
    shift = max(abs(a - b) for a, b in zip(old.P, new.P, strict=True))
    turn = abs(((old.phi_deg or 0.0) - (new.phi_deg or 0.0) + 180.0) % 360.0 - 180.0)
    return shift >= 1.0 or turn >= 1.0


class Orchestrator:
    def __init__(
        self,
        *,
        poller: PollerLike | None,
        presence: PresenceLike,
        pml: PmlLike,
        camera: Camera,
        calibration: Any,
        store: PoseStore,
        hub: Hub,
        metrics: ServiceMetrics,
        analyse: Analyse,
        to_pose: ToPose,
        epc_to_urn: Callable[[str], str | None] = lambda epc: None,
        method: str = "pinhole",
        repose_interval_s: float = 1.0,
        capture_timeout_s: float = 2.0,
        lost_timeout_s: float = 2.0,
        workers: int = 1,
        health_interval_s: float = 1.0,
        reader_down_after_s: float = 1.0,
        max_xy_95: float | None = None,
        shelf_policy: Any | None = None,
    ) -> None:
        self.poller = poller
        self.presence = presence
        self.pml = pml
        self.camera = camera
        self.calibration = calibration
        self.store = store
        self.hub = hub
        self.metrics = metrics
        self._analyse = analyse
        self._to_pose = to_pose
        self._epc_to_urn = epc_to_urn
        self.method = method
        self.repose_interval_s = repose_interval_s
        self.capture_timeout_s = capture_timeout_s
        self.lost_timeout_s = lost_timeout_s
        self.workers = workers
        self.health_interval_s = health_interval_s
        self.reader_down_after_s = reader_down_after_s
        self.max_xy_95 = max_xy_95  # poses less precise than this are `uncertain` (app.trust)
        self.units: str = calibration.units
        self.tags: dict[str, TagState] = {}
        self.present: dict[str, int | None] = {}  # present EPC -> antenna, in order of arrival
        self._antennas: dict[str, set[int]] = {}  # EPC -> antennas it is present on
        self.health: dict[str, Health | SupervisorHealth] = {
            "reader": Health(),
            "camera": Health(),
            "pml": Health(),
        }
        self.rounds = 0
        # Daemon threads: a pose-core call that runs long must not hold up the process's exit.
        self.executor = DaemonExecutor(max_workers=workers, thread_name_prefix="pose")
        self.supervisor = Supervisor()
        self.health["tasks"] = SupervisorHealth(self.supervisor)
        self._queue: OrderedDict[str, str] = OrderedDict()  # EPC -> reason, each EPC at most once
        self._wake = asyncio.Event()
        self._in_flight: set[str] = set()
        self._reader_error_marked = False
        self._failing: dict[tuple[str, str], bool] = {}  # (stage, epc) -> already logged
        self.last_frame: tuple[Frame, Any, str | None] | None = None  # for GET /frame.jpg
        self.shelf = shelf_policy  # app.shelf_policy.ShelfPolicy; None = the thesis policy
        self._stale_dims: set[str] = set()  # EPCs whose dimensions came from a stale PML copy
        # Presence events that arrive while a decision round runs reach the policy after it: the
        # round's frame was taken while those tags were still (or not yet) in the field.
        self._round_running = False
        self._deferred_events: list[tuple[str, str, int]] = []

    # -- lifecycle ------------------------------------------------------------------------------------

    async def start(self) -> None:
        spawn = self.supervisor.spawn  # every loop restarts with back-off when it raises
        await self.camera.start(spawn=spawn)  # the drivers' own loops and threads too
        if self.poller is not None:
            self.poller.start(spawn)
            spawn("reader rounds", self._consume_rounds)
        if self.shelf is not None:
            spawn("shelf decision rounds", self._shelf_worker)
        else:
            for i in range(self.workers):
                spawn(f"pose worker {i}", self._pose_worker)
        spawn("health", self._health_loop)
        if self.repose_interval_s > 0:
            spawn("re-pose", self._repose_loop)

    async def stop(self) -> None:
        """Stop the loops and close every part, whatever failed before (each close is bounded)."""
        await self.supervisor.stop()
        closers = [("camera", self.camera.close), ("PML client", self.pml.aclose)]
        if self.poller is not None:
            closers.insert(0, ("reader poller", self.poller.stop))
        await close_all(closers)
        # Running pose-core calls finish on their own; don't wait for them on shutdown.
        self.executor.shutdown(wait=False, cancel_futures=True)

    # -- reader side ----------------------------------------------------------------------------------

    async def _consume_rounds(self) -> None:
        assert self.poller is not None
        async for reads in self.poller:
            self.handle_round(reads)

    def handle_round(self, reads: Sequence[ReadLike]) -> None:
        """One inventory round (an empty one too): update tags and presence, start what follows."""
        self.rounds += 1
        self.metrics.reader_rounds.inc()
        if self._reader_error_marked or not self.health["reader"].ok:
            self._reader_back()
        for r in reads:
            tag = self.tags.get(r.epc)
            if tag is None:
                tag = self.tags[r.epc] = TagState(r.epc, r.antenna, r.rssi_dbm, r.seen_at)
            tag.antenna, tag.rssi_dbm, tag.last_seen = r.antenna, r.rssi_dbm, r.seen_at
            tag.reads += 1
        self._apply_events(list(self.presence.update(list(reads))))  # update() includes due departures

    def _apply_events(self, events: Sequence[Any]) -> None:
        """Presence events are per (EPC, antenna); an EPC is present while it is on any antenna."""
        if not events:
            return
        before = len(self.present)
        arrived: list[str] = []
        for ev in events:
            antennas = self._antennas.setdefault(ev.epc, set())
            if ev.kind == "arrived":
                antennas.add(ev.antenna)
                if self.shelf is not None:
                    self._shelf_event("arrived", ev.epc, ev.antenna)
                if ev.epc in self.present:
                    continue  # already present on another antenna
                self.present[ev.epc] = ev.antenna
                tag = self.tags.get(ev.epc)
                if tag is not None:
                    tag.present, tag.arrived_at = True, time.monotonic()
                arrived.append(ev.epc)
                self.metrics.presence_events.labels("arrived").inc()
                log.info("tag %s arrived (antenna %s)", ev.epc, ev.antenna)
            elif ev.kind == "departed":
                antennas.discard(ev.antenna)
                if self.shelf is not None:
                    self._shelf_event("departed", ev.epc, ev.antenna)
                if antennas:
                    self.present[ev.epc] = min(antennas)  # still read on another antenna
                    continue
                del self._antennas[ev.epc]
                if self.present.pop(ev.epc, None) is None:
                    continue
                self._queue.pop(ev.epc, None)
                tag = self.tags.get(ev.epc)
                if tag is not None:
                    tag.present = False
                self.metrics.presence_events.labels("departed").inc()
                log.info("tag %s departed", ev.epc)
                self.store.update(ev.epc, present=False)  # keeps the last pose and its time
        for epc in arrived:
            self._put_status(epc, "pending", "arrived; pose on its way")
        if self.shelf is not None:
            self._shelf_after_events(arrived)
            return
        if len(self.present) == 1:
            # The only box arrived, or the others left: pose what is there now.
            if arrived or before != 1:
                (only,) = self.present
                self.request_pose(only, "arrived" if only in arrived else "alone again")
        elif len(self.present) > 1 and (arrived or before != len(self.present)):
            self._mark_ambiguous()

    def _mark_ambiguous(self) -> None:
        n = len(self.present)
        for epc, antenna in self.present.items():
            self._queue.pop(epc, None)
            self._put_status(
                epc,
                "ambiguous",
                f"{n} EPCs in the field; a pose needs exactly one (thesis 10.4)",
                antenna=antenna,
            )

    def _forget_old_tags(self, now: float) -> None:
        horizon = max(self.lost_timeout_s * 5, 30.0)
        for epc in [e for e, t in self.tags.items() if not t.present and now - t.last_seen > horizon]:
            del self.tags[epc]
        # An EPC that never got a PML is never posed, so its "already logged" flags would stay
        # forever: they go with the tag (a later failure of it is logged again, once).
        for key in [k for k in self._failing if k[1] not in self.tags and k[1] not in self.present]:
            del self._failing[key]

    def _reader_down(self, detail: str) -> None:
        if self.health["reader"].set(False, detail):
            log.warning("reader down: %s", detail)
        if not self._reader_error_marked:
            self._reader_error_marked = True
            for epc in self.present:
                self.store.update(epc, status="reader_error", detail=f"reader down: {detail}")
                self.metrics.failures.labels("reader").inc()

    def _reader_back(self) -> None:
        if self.health["reader"].set(True, "rounds succeed"):
            log.info("reader answering")
        if self._reader_error_marked:
            self._reader_error_marked = False
            for epc in self.present:
                self.request_pose(epc, "reader back")

    # -- health -----------------------------------------------------------------------------------------

    async def _health_loop(self) -> None:
        while True:
            await self.check_health()
            await asyncio.sleep(self.health_interval_s)

    async def check_health(self) -> None:
        now = time.monotonic()
        if self.poller is not None:
            outage = self.poller.outage_since
            st = self.poller.status()
            if outage is not None and now - outage >= self.reader_down_after_s:
                self._reader_down(st.last_error or "inventory rounds fail")
            elif not st.connected and self.rounds == 0:
                self.health["reader"].set(False, st.last_error or "not connected yet")
            # Presence must age even when no rounds arrive (reader down): departures still happen.
            self._apply_events(list(self.presence.expire()))
        cam = self.camera.status()
        cam_ok = cam.connected
        if self.health["camera"].set(cam_ok, "connected" if cam_ok else (cam.last_error or "not connected")):
            (log.info if cam_ok else log.warning)("camera %s: %s", cam.source, self.health["camera"].detail)
        try:
            # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancel that races completion.
            async with asyncio.timeout(5.0):
                pml_ok = await self.pml.check()
            why = getattr(self.pml, "last_check_error", None)
            detail = "answers" if pml_ok else (why or "does not answer")
        except Exception as exc:  # check() should not raise; a broken one must not kill the health loop
            pml_ok, detail = False, f"check failed: {exc}"
        if self.health["pml"].set(pml_ok, detail):
            (log.info if pml_ok else log.warning)("PML store %s", detail)
        self._forget_old_tags(now)
        ready = all(h.ok for h in self.health.values())
        self.metrics.ready.set(1 if ready else 0)

    @property
    def ready(self) -> bool:
        return all(h.ok for h in self.health.values())

    # -- posing -----------------------------------------------------------------------------------------

    def request_pose(self, epc: str, reason: str) -> None:
        """Ask for a pose of `epc` from a new frame; conflated with any request already queued."""
        if epc not in self._queue:
            self._queue[epc] = reason
        self._wake.set()

    async def fresh_pose(self, epc: str, timeout_s: float) -> StoredPose:
        """A pose of `epc` from a frame exposed after this call; NotPresent, or TimeoutError."""
        if epc not in self.present:
            raise NotPresent(epc)
        after = time.monotonic()
        self.request_pose(epc, "fresh")
        return await self.store.wait_fresh(epc, after, timeout_s)

    async def _repose_loop(self) -> None:
        while True:
            await asyncio.sleep(self.repose_interval_s)
            if self.shelf is not None:
                if self.present and not self._reader_error_marked and not self._queue:
                    self.request_pose(next(iter(self.present)), "re-pose")  # one round poses them all
                continue
            if len(self.present) == 1 and not self._reader_error_marked:
                (only,) = self.present
                if only not in self._in_flight:
                    self.request_pose(only, "re-pose")

    async def _pose_worker(self) -> None:
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            epc, reason = self._queue.popitem(last=False)
            if epc in self._in_flight:
                self._queue[epc] = reason  # another worker has it; try again after it is done
                await asyncio.sleep(0.005)
                continue
            self._in_flight.add(epc)
            try:
                await self._pose_one(epc, reason)
            except Exception:
                # A bug in a stage must cost one pose, not the worker.
                log.exception("posing %s failed unexpectedly", epc)
                self.metrics.failures.labels("internal").inc()
                self._put_status(epc, "camera_error", "internal error while posing; see the service log")
            finally:
                self._in_flight.discard(epc)

    def _once(self, stage: str, epc: str, message: str, *args: Any) -> None:
        """Log a failure the first time it happens for this EPC and stage, until it succeeds again."""
        if not self._failing.get((stage, epc)):
            if len(self._failing) >= MAX_FAILING:  # bounded whatever the field does; oldest first
                del self._failing[next(iter(self._failing))]
            self._failing[(stage, epc)] = True
            log.warning(message, *args)

    def _succeeded(self, epc: str) -> None:
        # A pose from a stale PML copy is a success, but the store is still down: that flag is
        # cleared when the store answers again, not here.
        for key in [k for k in self._failing if k[1] == epc and k[0] != "pml_stale"]:
            del self._failing[key]

    def _put_status(
        self,
        epc: str,
        status: PoseStatus,
        detail: str | None,
        *,
        dims: Dims | None = None,
        frame: Frame | None = None,
        antenna: int | None = None,
        present: bool | None = None,
    ) -> StoredPose:
        pose = _status_pose(
            epc,
            status,
            detail,
            units=self.units,
            present=(epc in self.present) if present is None else present,
            antenna=antenna if antenna is not None else self.present.get(epc),
            urn=self._epc_to_urn(epc),
            dims=dims,
            frame=frame,
        )
        self.metrics.poses.labels(status).inc()
        return self.store.put(pose, frame_monotonic=frame.monotonic if frame is not None else None)

    async def _dims_for(self, epc: str) -> tuple[Dims, bool] | None:
        """The box's dimensions in the calibration's unit, and whether they come from a stale cached
        copy (the store did not answer); None when there are none (the EPC's status says why)."""
        from app.pml.errors import PmlError

        started = time.perf_counter()
        try:
            result = await self.pml.get(epc)
        except PmlError as exc:
            self.metrics.failures.labels("pml").inc()
            self._once("pml", epc, "PML for %s: %s (%s)", epc, exc, exc.kind)
            self._put_status(epc, "pml_error", f"{exc.kind}: {exc}")
            return None
        finally:
            self.metrics.pml_seconds.observe(time.perf_counter() - started)
        obj = result.object
        dims: Dims = obj.dims
        if obj.unit != self.units:
            dims = dims.converted(obj.unit, self.units)
        if result.stale:
            self._once("pml_stale", epc, "PML for %s: store not answering, using the cached copy", epc)
        elif self._failing.pop(("pml_stale", epc), False):
            log.info("PML for %s: the store answers again", epc)
        return dims, result.stale

    async def _pose_one(self, epc: str, reason: str) -> None:
        if epc not in self.present:
            return  # departed while queued
        if len(self.present) > 1:
            self._mark_ambiguous()
            return
        found = await self._dims_for(epc)
        if found is None:
            return
        dims, stale_pml = found
        try:
            frame = await self._capture()
        except CameraError as exc:
            self.metrics.failures.labels("camera").inc()
            self._once("camera", epc, "camera failed while posing %s: %s", epc, exc)
            self._put_status(epc, "camera_error", str(exc), dims=dims)
            return
        try:
            analysis = await self._analyse_timed(frame, dims)
        except ValueError as exc:  # CalibrationError is a ValueError: the frame does not fit the calibration
            self.metrics.failures.labels("pose_core").inc()
            self._once("core", epc, "cannot pose %s: %s", epc, exc)
            self._put_status(
                epc, "camera_error", f"frame does not fit the calibration: {exc}", dims=dims, frame=frame
            )
            return
        self.last_frame = (frame, analysis, epc)
        present = epc in self.present
        if len(self.present) > 1:
            self._mark_ambiguous()  # someone arrived while we were posing
            return
        detections = analysis.detections
        if not detections:
            self.metrics.failures.labels("no_pattern").inc()
            size = f"{dims.length:g} x {dims.width:g} x {dims.height:g} {self.units}"
            why = f"no pattern matching {size} in frame {frame.index}"
            if analysis.rejections:
                reasons = sorted({str(r.reason) for r in analysis.rejections})
                why += f" ({analysis.candidates} candidate blobs rejected: {'; '.join(reasons[:3])})"
            self._once("no_pattern", epc, "%s: %s", epc, why)
            self._put_status(epc, "no_pattern", why, dims=dims, frame=frame, present=present)
            return
        if len(detections) > 1:
            self._put_status(
                epc,
                "ambiguous",
                f"{len(detections)} patterns in frame {frame.index} match the dimensions of {epc}",
                dims=dims,
                frame=frame,
                present=present,
            )
            return
        pose = self._to_pose(
            detections[0],
            epc=epc,
            units=self.units,
            captured_at=frame.captured_at,
            frame=frame.index,
            present=present,
            antenna=self.present.get(epc),
            urn=self._epc_to_urn(epc),
        )
        if stale_pml:
            pose = pose.model_copy(
                update={"detail": "dimensions from a cached PML copy: the PML store did not answer"}
            )
        self._store_posed(epc, pose, frame, reason)

    # -- shelf policy: one frame per decision round for every present EPC ----------------------------

    def _shelf_after_events(self, arrived: Sequence[str]) -> None:
        """Arrivals and departures change what the policy can decide: a round for everyone present."""
        for epc in list(self._stale_dims):
            if epc not in self.present:
                self._stale_dims.discard(epc)
        if self.present:
            for epc in arrived:
                self.request_pose(epc, "arrived")
            if not arrived:
                self.request_pose(next(iter(self.present)), "departure")

    def _shelf_event(self, kind: str, epc: str, antenna: int) -> None:
        assert self.shelf is not None
        if self._round_running:
            self._deferred_events.append((kind, epc, antenna))
        elif kind == "arrived":
            self.shelf.arrived(epc, antenna)
        else:
            self.shelf.departed(epc, antenna)

    def _flush_shelf_events(self) -> None:
        self._round_running = False
        events, self._deferred_events = self._deferred_events, []
        for kind, epc, antenna in events:
            self._shelf_event(kind, epc, antenna)

    async def _shelf_worker(self) -> None:
        while True:
            while not self._queue:
                self._wake.clear()
                await self._wake.wait()
            reasons = dict(self._queue)  # everything asked for so far is answered by this one round
            self._queue.clear()
            self._in_flight.update(reasons)
            self._round_running = True
            try:
                await self._shelf_round(reasons)
            except Exception:
                # A bug in a stage must cost one round, not the worker.
                log.exception("decision round failed unexpectedly")
                self.metrics.failures.labels("internal").inc()
            finally:
                self._in_flight.clear()
                self._flush_shelf_events()

    async def _shelf_dims(self) -> set[str]:
        """The dimensions of every present EPC, fetched concurrently (the PML client's cache answers
        most of them); returns the EPCs whose fetch failed this round (their status says why)."""
        assert self.shelf is not None
        epcs = list(self.present)
        found = await asyncio.gather(*(self._dims_for(e) for e in epcs))
        failed = set()
        for epc, got in zip(epcs, found, strict=True):
            if got is None:
                failed.add(epc)
                continue
            self.shelf.set_dims(epc, got[0])
            if got[1]:
                self._stale_dims.add(epc)
            else:
                self._stale_dims.discard(epc)
        return failed

    async def _shelf_round(self, reasons: dict[str, str]) -> None:
        assert self.shelf is not None
        if not self.present:
            return
        failed = await self._shelf_dims()
        search = shelf_search(self.shelf)
        if not search.dims_list:
            return  # every present EPC's PML failed; their status says why
        try:
            frame = await self._capture()
        except CameraError as exc:
            self.metrics.failures.labels("camera").inc()
            self._once("camera", "*", "camera failed in a decision round: %s", exc)
            for epc in self.present:
                self._put_status(epc, "camera_error", str(exc))
            return
        try:
            analysis = await self._analyse_timed(frame, search.boxes)
        except ValueError as exc:  # the frame does not fit the calibration
            self.metrics.failures.labels("pose_core").inc()
            self._once("core", "*", "cannot pose frame %s: %s", frame.index, exc)
            for epc in self.present:
                self._put_status(epc, "camera_error", f"frame does not fit the calibration: {exc}")
            return
        self._failing.pop(("camera", "*"), None)
        self._failing.pop(("core", "*"), None)
        # Which sizes each pattern may be, by the frame's readings (app.pose.assign): a few ms, up to
        # tens with many boxes, so in the pose workers too.
        sizes = await asyncio.get_running_loop().run_in_executor(
            self.executor, search.possible_sizes, analysis.detections
        )
        # the policy's zones and tracks see each pattern where it would be reported for each size
        view = search.view(analysis.detections)
        decisions = self.shelf.decide(search.dims_list, analysis.detections, sizes, view)
        posed = [e for e, d in decisions.items() if d.kind == "pose"]
        self.last_frame = (frame, analysis, posed[0] if len(posed) == 1 else None)
        for epc, decision in decisions.items():
            # One that departed while the frame was analysed gets this frame's answer with present false
            # (it was in the field when the frame was taken), as under the thesis policy.
            if epc not in failed:
                self._store_decision(epc, decision, view, frame, reasons.get(epc))

    async def _capture(self) -> Frame:
        """A frame from the camera (CameraError as it raises), its wait in the capture metric."""
        asked = time.perf_counter()
        frame = await self.camera.capture(timeout_s=self.capture_timeout_s)
        self.metrics.capture_seconds.observe(time.perf_counter() - asked)
        return frame

    async def _analyse_timed(self, frame: Frame, dims: Any) -> Any:
        """The pose core on `frame` in the pose workers (ValueError when it does not fit the
        calibration), its time in the pose metric whatever happens, its rejected blobs counted by
        the check that rejected them."""
        started = time.perf_counter()
        try:
            analysis = await asyncio.get_running_loop().run_in_executor(
                self.executor, self._analyse, frame.image, self.calibration, dims, self.method
            )
        finally:
            self.metrics.pose_seconds.observe(time.perf_counter() - started)
        for kind, n in Counter(r.kind.value for r in analysis.rejections).items():
            self.metrics.rejected_blobs.labels(kind).inc(n)
        return analysis

    def _store_decision(
        self,
        epc: str,
        decision: Any,
        view: Callable[[int, Dims], Any],
        frame: Frame,
        reason: str | None,
    ) -> None:
        dims = self.shelf.dims(epc) if self.shelf is not None else None

        def as_box(i: int) -> Any:
            # a pattern given to this EPC's size is reported at that size's fit (`ShelfSearch.view`);
            # the policy decides only EPCs whose dimensions it has
            assert dims is not None
            return view(i, dims)

        if decision.kind != "pose":
            before = self.store.get(epc)
            if before is None or before.pose.status != decision.kind:
                log.info("%s is %s: %s", epc, decision.kind, decision.detail)
            if decision.kind == "not_in_view":
                self.metrics.failures.labels("not_in_view").inc()
                stored = self._put_status(epc, "not_in_view", decision.detail, dims=dims, frame=frame)
            else:
                stored = self._put_status(epc, "ambiguous", decision.detail, dims=dims, frame=frame)
                candidates = [self._candidate(as_box(i)) for i in decision.candidates]
                self.store.put(
                    stored.pose.model_copy(update={"candidates": candidates}),
                    frame_monotonic=frame.monotonic,
                )
            return
        pose = self._to_pose(
            as_box(decision.pattern),
            epc=epc,
            units=self.units,
            captured_at=frame.captured_at,
            frame=frame.index,
            present=epc in self.present,
            antenna=self.present.get(epc),
            urn=self._epc_to_urn(epc),
        )
        update: dict[str, Any] = {"assigned_by": decision.rule}
        if epc in self._stale_dims:
            update["detail"] = "dimensions from a cached PML copy: the PML store did not answer"
        self._store_posed(epc, pose.model_copy(update=update), frame, reason, rule=decision.rule)

    def _store_posed(
        self, epc: str, pose: Pose, frame: Frame, reason: str | None, *, rule: str | None = None
    ) -> None:
        """Store a pose made from `frame` (through the uncertainty gate), log it when the box moved,
        clear the EPC's failure flags and observe its arrival-to-pose time."""
        pose = gate(pose, self.max_xy_95)
        if self._reader_error_marked and pose.status == "ok":
            # A pose in flight when the reader went down: its frame is good, but whether the box is
            # still in the field is unknown until rounds succeed again (then it is re-posed).
            pose = pose.model_copy(
                update={"status": "reader_error", "detail": f"reader down: {self.health['reader'].detail}"}
            )
        previous = self.store.get(epc)
        self.store.put(pose, frame_monotonic=frame.monotonic)
        self.metrics.poses.labels(pose.status).inc()
        if _moved(previous.pose if previous is not None else None, pose):
            assert pose.P is not None
            log.info(
                "posed %s%s: side %s up, P = (%.1f, %.1f, %.1f) %s, phi %.1f° (frame %s)",
                epc,
                f" ({rule})" if rule else "",
                pose.side,
                *pose.P,
                pose.units,
                pose.phi_deg or 0.0,
                pose.frame,
            )
        self._succeeded(epc)
        tag = self.tags.get(epc)
        if reason == "arrived" and tag is not None and tag.arrived_at is not None:
            self.metrics.arrival_to_pose_seconds.observe(time.monotonic() - tag.arrived_at)

    def _candidate(self, detection: Any) -> PoseCandidate:
        pose = self._to_pose(detection, epc=None, units=self.units, captured_at=None, frame=None)
        assert pose.P is not None and pose.R is not None and pose.side is not None
        assert pose.quaternion is not None and pose.image_px is not None
        return PoseCandidate(
            P=pose.P,
            R=pose.R,
            side=pose.side,
            phi_deg=pose.phi_deg or 0.0,
            quaternion=pose.quaternion,
            image_px=pose.image_px,
        )

    # -- POST /detect ------------------------------------------------------------------------------------

    async def detect(
        self,
        image: np.ndarray,
        dims: Dims,
        *,
        epc: str | None,
        calibration: Any | None = None,
        method: str | None = None,
        run: Callable[..., Awaitable[Any]] | None = None,
    ) -> list[Pose]:
        """Pose an uploaded image (no reader, no store); raises ValueError when it does not fit.
        `run(fn, *args)` runs the pose core (POST /detect's own pool; never the live pose worker)."""
        from datetime import UTC, datetime

        calib = calibration or self.calibration
        analysis = await (run or asyncio.to_thread)(self._analyse, image, calib, dims, method or self.method)
        now = datetime.now(UTC)
        return [
            self._to_pose(
                d,
                epc=epc,
                units=calib.units,
                captured_at=now,
                frame=None,
                present=False,
                urn=self._epc_to_urn(epc) if epc else None,
            )
            for d in analysis.detections
        ]

    async def analyse_upload(
        self,
        image: np.ndarray,
        dims_list: list[Dims],
        *,
        calibration: Any | None = None,
        method: str | None = None,
        run: Callable[..., Awaitable[Any]] | None = None,
    ) -> FrameAnalysisLike:
        """The frame analysis of an uploaded image for several boxes (POST /detect with `box`); `run`
        as for `detect`. Raises ValueError when the image does not fit the calibration."""
        calib = calibration or self.calibration
        result: FrameAnalysisLike = await (run or asyncio.to_thread)(
            self._analyse, image, calib, dims_list, method or self.method
        )
        return result

    # -- views ------------------------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        return {
            "rounds": self.rounds,
            "present": len(self.present),
            "queued": len(self._queue),
            "in_flight": len(self._in_flight),
            "tags": len(self.tags),
        }
