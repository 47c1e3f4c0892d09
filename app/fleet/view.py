"""The fleet's state from the stations' MQTT messages: the newest pose of every EPC from any station,
and every station's status (pure: fed with (topic, payload), no I/O).

One entry per EPC, whichever station it came from, so memory is bounded by the EPCs known (and by
the pose store's `max_entries`, longest-departed first), not by stations × EPCs. Which pose is
"newest" when two stations speak of one box (it was carried from one shelf to the next):

- a station's own messages on one topic arrive in order, so its newer message always replaces its
  older one;
- between stations, a box in the field of an online station beats one that departed (or whose
  station is offline), and then the later frame (`captured_at`; the time of receipt when the pose has
  no frame) wins. So the box carried from A to B is at B whichever of A's departure and B's arrival
  arrives first, also when the fleet view starts and gets all retained messages at once.

Bad messages (not JSON, not a Pose, an EPC that is not the topic's) are counted by kind and logged
(the first of each kind loudly, then at debug), never stored. Every message is checked against the
whole Pose schema (app.fleet.pose_decoder: msgspec first, pydantic for what it refuses); a message
only pydantic's lenient mode accepts (`"side": "1"`), or whose `station` is not the topic's, is
stored re-serialised, so what the fleet serves is always canonical Pose JSON.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from app.epc import InvalidEpc, is_epc, normalize_epc
from app.fleet.pose_decoder import PoseDecoder
from app.models import Pose
from app.mqtt.topics import parse_topic, rfc3339
from app.service.pose_store import PoseStore, StoredPose

log = logging.getLogger(__name__)


class StatusMessage(BaseModel):
    """`{prefix}/{station}/status` (SPEC §14)."""

    model_config = ConfigDict(extra="forbid")

    state: Literal["online", "offline"]
    since: datetime | None = None


class StationView(BaseModel):
    """One station as `GET /stations` shows it."""

    model_config = ConfigDict(extra="forbid")

    station: str
    state: Literal["online", "offline", "unknown"]
    since: str | None = None
    poses: int = 0  # EPCs whose newest pose is this station's
    present: int = 0  # of those, boxes in its field now


@dataclass(slots=True)
class StationState:
    state: Literal["online", "offline", "unknown"] = "unknown"
    since: str | None = None


class FleetPoses(PoseStore):
    """The fleet's pose store: entries are the stations' own JSON bytes, stored as received (no
    re-serialisation on the hot path), beside a slim Pose (`slim_pose`); the routes, the websocket and the
    middleware read it like a station's store."""

    def adopt(self, stored: StoredPose) -> None:
        epc = stored.pose.epc
        assert epc is not None
        self._entries[epc] = stored
        self._entries.move_to_end(epc)
        if len(self._entries) > self.max_entries:
            self._evict()
        if self._on_change is not None:
            self._on_change(stored)


SLIM_FIELDS = ("epc", "station", "present", "status", "captured_at")
_new_pose = Pose.__new__
_set = object.__setattr__
# What model_construct does for these five fields, without its walk over every field's default
# (about 19 µs per message, more than the check itself); only for a plain model like Pose.
_PLAIN_MODEL = not Pose.__private_attributes__ and not Pose.__pydantic_post_init__


def slim_pose(epc: str, station: str, present: bool, status: str, captured_at: datetime | None) -> Pose:
    """The fields the fleet's readers look at (routes, websocket, eviction), of a checked pose: the
    stored JSON bytes are the answer, and a full Pose model costs about 6 KB per EPC. The other
    fields are not set (reading one raises AttributeError)."""
    if not _PLAIN_MODEL:
        return Pose.model_construct(
            epc=epc, station=station, present=present, status=status, captured_at=captured_at
        )
    slim = _new_pose(Pose)
    _set(
        slim,
        "__dict__",
        {"epc": epc, "station": station, "present": present, "status": status, "captured_at": captured_at},
    )
    _set(slim, "__pydantic_fields_set__", set(SLIM_FIELDS))
    _set(slim, "__pydantic_extra__", None)
    _set(slim, "__pydantic_private__", None)
    return slim


class FleetView:
    def __init__(
        self,
        prefix: str,
        *,
        max_epcs: int = 250_000,
        max_stations: int = 100_000,
        on_change: Callable[[StoredPose], None] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.prefix = prefix
        self.store = FleetPoses(max_entries=max_epcs, on_change=on_change)
        self.stations: dict[str, StationState] = {}
        self.max_stations = max_stations
        self.clock = clock
        self.received = 0
        self.unchanged = 0  # a station's repeat of what the view holds (retained messages after a reconnect)
        self.superseded = 0  # a pose older than another station's newer one of the same EPC
        self.reserialised = 0  # accepted by pydantic's lenient mode only, or naming another station
        self._decoder = PoseDecoder()
        self.rejected: Counter[str] = Counter()
        self._rank_time: dict[str, float] = {}  # EPC -> the time its stored pose is ranked by
        self._evicted_seen = 0  # store.evicted when _rank_time was last pruned

    # -- feeding ---------------------------------------------------------------------------------

    def ingest(self, topic: str, payload: bytes) -> bool:
        """One MQTT message; True when the view changed."""
        self.received += 1
        ref = parse_topic(self.prefix, topic)
        if ref is None:
            return self._reject("topic", f"not a topic of SPEC §14: {topic!r}")
        if ref.epc is None:
            return self._status(ref.station, payload)
        if not payload:
            return False  # a retained message cleared by an operator: the view keeps what it knows
        try:
            epc = ref.epc if is_epc(ref.epc) else normalize_epc(ref.epc)
        except InvalidEpc:
            return self._reject("epc", f"{topic}: the last level is not an EPC")
        current = self.store.get(epc)
        if current is not None and current.pose.station == ref.station and current.json == payload:
            self.unchanged += 1  # a retained message replayed after a reconnect: validated already
            return False
        checked = self._decoder.decode(payload)
        if checked is not None and checked.station == ref.station:  # the common case: stored as is
            if checked.epc != epc:
                return self._reject("epc", f"{topic}: the pose is of EPC {checked.epc}, not the topic's")
            slim = slim_pose(epc, ref.station, checked.present, checked.status, checked.captured_at)
            return self._pose(ref.station, epc, slim, payload, current)
        try:
            pose = Pose.model_validate_json(payload)
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            where = ".".join(str(p) for p in first.get("loc", ())) or "body"
            return self._reject("pose", f"{topic}: not a Pose JSON ({where}: {first.get('msg')})")
        if pose.epc != epc:
            return self._reject("epc", f"{topic}: the pose is of EPC {pose.epc}, not the topic's")
        # Lenient JSON (or a body naming another station than the topic, which names it): served
        # re-serialised, so readers get canonical Pose JSON.
        self.reserialised += 1
        pose = pose.model_copy(update={"station": ref.station})
        body = pose.model_dump_json().encode()
        slim = slim_pose(epc, ref.station, pose.present, pose.status, pose.captured_at)
        return self._pose(ref.station, epc, slim, body, current)

    def _pose(self, station: str, epc: str, pose: Pose, body: bytes, current: StoredPose | None) -> bool:
        self._known(station)
        at = pose.captured_at.timestamp() if pose.captured_at is not None else self.clock()
        if current is not None:
            if current.pose.station == station:
                if current.json == body:
                    self.unchanged += 1
                    return False
            elif self._rank(pose.present, station, at) < self._rank(
                current.pose.present, current.pose.station, self._rank_time.get(epc, 0.0)
            ):
                self.superseded += 1
                return False
        self._rank_time[epc] = at
        self.store.adopt(StoredPose(pose, body, time.monotonic(), None))
        if self.store.evicted - self._evicted_seen > 1024:  # forget the times of the evicted EPCs
            self._evicted_seen = self.store.evicted
            self._rank_time = {k: v for k, v in self._rank_time.items() if self.store.get(k) is not None}
        return True

    def _rank(self, present: bool, station: str | None, at: float) -> tuple[bool, float]:
        online = (
            station is not None and station in self.stations and self.stations[station].state != "offline"
        )
        return (present and online, at)

    def _status(self, station: str, payload: bytes) -> bool:
        if not payload:
            return False
        try:
            msg = StatusMessage.model_validate_json(payload)
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            return self._reject("status", f"status of {station!r}: {first.get('msg')}")
        st = self._known(station)
        if st is None:
            return False
        since = (
            rfc3339(msg.since)
            if msg.since is not None
            else rfc3339(datetime.fromtimestamp(self.clock(), UTC))
        )
        changed = st.state != msg.state or st.since != since
        if st.state != msg.state:
            log.info("fleet: station %r is %s (since %s)", station, msg.state, since)
        st.state, st.since = msg.state, since
        return changed

    def _known(self, station: str) -> StationState | None:
        st = self.stations.get(station)
        if st is None:
            if len(self.stations) >= self.max_stations:
                self._reject("stations", f"more than {self.max_stations} stations: {station!r} ignored")
                return None
            st = self.stations[station] = StationState()
        return st

    def _reject(self, kind: str, why: str) -> bool:
        self.rejected[kind] += 1
        if self.rejected[kind] == 1:
            log.warning("fleet: message rejected (%s; further ones of this kind are logged at debug)", why)
        else:
            log.debug("fleet: message rejected (%s)", why)
        return False

    # -- reading ---------------------------------------------------------------------------------

    def station_views(self) -> list[StationView]:
        counts: Counter[str] = Counter()
        present: Counter[str] = Counter()
        for entry in self.store.all():
            s = entry.pose.station or ""
            counts[s] += 1
            present[s] += entry.pose.present
        return [
            StationView(
                station=name, state=st.state, since=st.since, poses=counts[name], present=present[name]
            )
            for name, st in sorted(self.stations.items())
        ]
