"""The fleet view's quick Pose check (app/fleet/pose_decoder.py) against pydantic's, which is the
contract: it never accepts what `Pose.model_validate_json` refuses, it accepts every canonical Pose,
and through `FleetView.ingest` bad messages are still rejected and counted, lenient ones stored
re-serialised, and the newest state of every EPC is what the view ends with."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.fleet.pose_decoder import PoseDecoder, struct_of
from app.fleet.view import SLIM_FIELDS, FleetView, slim_pose
from app.models import Pose
from app.service.schemas import EXAMPLE_POSE

pytestmark = pytest.mark.timeout(120)

EPC = "354A57182C246FFFFFFFFFFF"
TOPIC = f"rfid-pose/a/pose/{EPC}"
BASE: dict[str, Any] = {**EXAMPLE_POSE, "epc": EPC, "station": "a"}
DECODER = PoseDecoder()


def pydantic_accepts(payload: bytes) -> bool:
    try:
        Pose.model_validate_json(payload)
    except ValidationError:
        return False
    return True


def test_a_canonical_pose_passes_and_gives_the_fields_the_view_needs():
    payload = Pose.model_validate(BASE).model_dump_json().encode()
    checked = DECODER.decode(payload)
    pose = Pose.model_validate_json(payload)
    assert checked is not None
    assert (checked.epc, checked.station, checked.present, checked.status, checked.captured_at) == (
        pose.epc,
        pose.station,
        pose.present,
        pose.status,
        pose.captured_at,
    )


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
# Values that are nearly right: what a buggy or hostile publisher sends.
near_values = st.sampled_from(
    [
        0, 7, 1.0, "1", "ok", "bogus", True, "true", None, -1.0, 0.0, [], [1, 2], [1, 2, 3], [[1]], ["x"],
        {"length": 1, "width": 1, "height": 0}, {"length": 1, "width": 1, "height": 1, "x": 1},
        "2026-01-01T12:00:00Z", "2026-01-01T12:00:00", "2026-13-01T12:00:00Z", "2026-01-01 12:00:00+02:00",
        1767268800, "1767268800", {"pattern_px": 1, "pattern_area_px": 1, "cell_margins": []},
        {"xy_95": -1, "z_95": 0, "angle_95_deg": 0},
    ]
)  # fmt: skip


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from([*Pose.model_fields, "extra_field", "quality.cell_margins", "dims.height"]),
    st.one_of(near_values, json_values),
    st.booleans(),
)
def test_the_quick_check_never_accepts_what_pydantic_refuses(field, value, drop):
    body = json.loads(json.dumps(BASE))
    if "." in field:
        outer, inner = field.split(".")
        target = body[outer]
        field = inner
    else:
        target = body
    if drop:
        target.pop(field, None)
    else:
        target[field] = value
    payload = json.dumps(body).encode()
    if DECODER.decode(payload) is not None:
        assert pydantic_accepts(payload), payload


@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_garbage_is_refused_by_both(payload):
    if DECODER.decode(payload) is not None:
        assert pydantic_accepts(payload)


def test_a_model_the_derivation_does_not_know_fails_loudly_instead_of_checking_less():
    class Patterned(BaseModel):
        model_config = ConfigDict(extra="forbid")
        code: str = Field(pattern="^[A-Z]+$")

    class Lax(BaseModel):
        x: int

    with pytest.raises(TypeError, match="constraint"):
        struct_of(Patterned)
    with pytest.raises(TypeError, match="extra='forbid'"):
        struct_of(Lax)


def test_slim_pose_holds_what_model_construct_would_for_the_readers_fields():
    pose = Pose.model_validate(BASE)
    values = {name: getattr(pose, name) for name in SLIM_FIELDS}
    slim = slim_pose(**values)
    built = Pose.model_construct(**values)
    assert isinstance(slim, Pose)
    assert {n: getattr(slim, n) for n in SLIM_FIELDS} == {n: getattr(built, n) for n in SLIM_FIELDS}
    assert slim.model_fields_set == set(SLIM_FIELDS)


# -- through the view -----------------------------------------------------------------------------------


def payload_with(**changes: Any) -> bytes:
    return json.dumps({**BASE, **changes}).encode()


@pytest.mark.parametrize(
    "payload",
    [
        payload_with(P="here"),
        payload_with(side=7),
        payload_with(status="great"),
        payload_with(dims={"length": 1, "width": 1, "height": -1}),
        payload_with(quality={**BASE["quality"], "colour": "red"}),
        payload_with(surprise=1),
        json.dumps({k: v for k, v in BASE.items() if k != "units"}).encode(),
        payload_with()[:-5],
        b"[]",
        b"\xff\xfe",
    ],
    ids=[
        "P-str",
        "side-7",
        "status",
        "dims-negative",
        "quality-extra",
        "extra",
        "no-units",
        "cut",
        "list",
        "bytes",
    ],
)
def test_bad_poses_are_still_rejected_counted_and_never_stored(payload):
    view = FleetView("rfid-pose")
    assert not view.ingest(TOPIC, payload)
    assert dict(view.rejected) == {"pose": 1} and len(view.store) == 0


def test_a_lenient_pose_is_stored_re_serialised_as_canonical_pose_json():
    view = FleetView("rfid-pose")
    assert view.ingest(TOPIC, payload_with(side="1", frame=12.0))
    stored = view.store.get(EPC)
    assert stored is not None and view.reserialised == 1
    body = json.loads(stored.json)
    assert body["side"] == 1 and body["frame"] == 12 and body["station"] == "a"
    assert stored.json == Pose.model_validate(body).model_dump_json().encode()
    # Its replay is no change, although the stored bytes are not the received ones.
    assert not view.ingest(TOPIC, payload_with(side="1", frame=12.0)) and view.unchanged == 1


def test_the_canonical_pose_of_a_station_is_stored_byte_for_byte():
    view = FleetView("rfid-pose")
    payload = Pose.model_validate(BASE).model_dump_json().encode()
    assert view.ingest(TOPIC, payload)
    stored = view.store.get(EPC)
    assert stored is not None and stored.json == payload and view.reserialised == 0


@given(st.lists(st.tuples(st.integers(0, 4), st.integers(0, 10**6), st.booleans()), min_size=1, max_size=60))
def test_the_view_ends_with_every_epcs_newest_pose_and_rejects_only_the_bad_ones(ops):
    """Each station's own messages arrive in order; some are broken on purpose."""
    view = FleetView("rfid-pose")
    newest: dict[str, bytes] = {}
    bad = 0
    for box, frame, broken in ops:
        epc = f"{EPC[:-1]}{box}"
        payload = payload_with(epc=epc, frame=frame, P=[float(frame), 0.0, 0.0])
        if broken:
            payload = payload_with(epc=epc, frame=frame, P=[float(frame), "x", 0.0])
            bad += 1
        else:
            newest[epc] = payload
        view.ingest(f"rfid-pose/a/pose/{epc}", payload)
    assert view.rejected["pose"] == bad
    assert {e: view.store.get(e).json for e in newest} == newest  # type: ignore[union-attr]
    assert len(view.store) == len(newest)


# -- topics (the one-regex parse against the level-by-level reading of SPEC §14) -------------------------


def topic_by_levels(prefix: str, topic: str) -> tuple[str, str | None] | None:
    if not topic.startswith(prefix + "/"):
        return None
    levels = topic[len(prefix) + 1 :].split("/")
    station_ok = bool(levels[0]) and all(c.isascii() and (c.isalnum() or c in "_-") for c in levels[0])
    if len(levels) == 2 and levels[1] == "status" and station_ok:
        return (levels[0], None)
    if len(levels) == 3 and levels[1] == "pose" and station_ok and levels[2]:
        return (levels[0], levels[2])
    return None


topic_parts = st.sampled_from(
    ["rfid-pose", "site/hall.2", "a", "s-1", "S_2", "pose", "status", "", " ", "é", "+", EPC]
)


@given(st.sampled_from(["rfid-pose", "site/hall.2"]), st.lists(topic_parts, min_size=1, max_size=6))
def test_parse_topic_reads_exactly_the_topics_of_spec_14(prefix, parts):
    from app.mqtt.topics import parse_topic

    topic = "/".join(parts)
    ref = parse_topic(prefix, topic)
    assert (None if ref is None else (ref.station, ref.epc)) == topic_by_levels(prefix, topic)
