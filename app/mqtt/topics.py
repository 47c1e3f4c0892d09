"""Topic names and status payloads of SPEC §14, built and parsed in one place (pure).

- `{prefix}/{station}/pose/{EPC}`: a Pose JSON with `station`, retained;
- `{prefix}/{station}/status`: `{"state": "online", "since": RFC 3339}` retained, `{"state": "offline"}`
  as the connection's will (and published by a clean shutdown).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from datetime import UTC, datetime

STATION_RE = re.compile(r"[A-Za-z0-9_-]+")


def pose_topic(prefix: str, station: str, epc: str) -> str:
    return f"{prefix}/{station}/pose/{epc}"


def status_topic(prefix: str, station: str) -> str:
    return f"{prefix}/{station}/status"


def pose_filter(prefix: str) -> str:
    return f"{prefix}/+/pose/+"


def status_filter(prefix: str) -> str:
    return f"{prefix}/+/status"


@dataclass(frozen=True, slots=True)
class TopicRef:
    """What a topic under the prefix names: a station's status (`epc` None) or one EPC's pose."""

    station: str
    epc: str | None


def parse_topic(prefix: str, topic: str) -> TopicRef | None:
    """The station (and EPC) a topic names, or None when it is not one of SPEC §14's topics."""
    head = prefix + "/"
    if not topic.startswith(head):
        return None
    levels = topic[len(head) :].split("/")
    if len(levels) == 2 and levels[1] == "status" and STATION_RE.fullmatch(levels[0]):
        return TopicRef(levels[0], None)
    if len(levels) == 3 and levels[1] == "pose" and STATION_RE.fullmatch(levels[0]) and levels[2]:
        return TopicRef(levels[0], levels[2])
    return None


def rfc3339(moment: datetime | None = None) -> str:
    moment = moment or datetime.now(UTC)
    return moment.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def online_payload(since: datetime) -> bytes:
    return json.dumps({"state": "online", "since": rfc3339(since)}).encode()


def offline_payload(since: datetime | None = None) -> bytes:
    body: dict[str, str] = {"state": "offline"}
    if since is not None:
        body["since"] = rfc3339(since)
    return json.dumps(body).encode()
