"""Topic names and status payloads of SPEC §14, built and parsed in one place (pure).

- `{prefix}/{station}/pose/{EPC}`: a Pose JSON with `station`, retained;
- `{prefix}/{station}/status`: `{"state": "online", "since": RFC 3339}` retained, `{"state": "offline"}`
  as the connection's will (and published by a clean shutdown).
"""

from __future__ import annotations

import functools
import json
import re
from datetime import UTC, datetime
from typing import NamedTuple

STATION_RE = re.compile(r"[A-Za-z0-9_-]+")


def pose_topic(prefix: str, station: str, epc: str) -> str:
    return f"{prefix}/{station}/pose/{epc}"


def status_topic(prefix: str, station: str) -> str:
    return f"{prefix}/{station}/status"


def pose_filter(prefix: str) -> str:
    return f"{prefix}/+/pose/+"


def status_filter(prefix: str) -> str:
    return f"{prefix}/+/status"


class TopicRef(NamedTuple):
    """What a topic under the prefix names: a station's status (`epc` None) or one EPC's pose (a
    tuple: one is made per message the fleet view takes, and a frozen dataclass costs 4x more)."""

    station: str
    epc: str | None


@functools.lru_cache(maxsize=16)
def _topic_re(prefix: str) -> re.Pattern[str]:
    # One match per message (the fleet view parses 10,000 topics/s): group 2 is the EPC level of a
    # pose topic, absent for a status topic.
    return re.compile(re.escape(prefix) + r"/([A-Za-z0-9_-]+)/(?:status|pose/([^/]+))")


def parse_topic(prefix: str, topic: str) -> TopicRef | None:
    """The station (and EPC) a topic names, or None when it is not one of SPEC §14's topics."""
    m = _topic_re(prefix).fullmatch(topic)
    return None if m is None else TopicRef(m[1], m[2])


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
