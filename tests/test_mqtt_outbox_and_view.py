"""The pure parts of SPEC §14: the bounded newest-wins outbox, the topics, the fleet view's merge of
several stations' messages, and the MQTT settings' validation. No broker here (tests/test_mqtt_e2e.py
has the real Mosquitto)."""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.fleet.view import FleetView
from app.models import Pose
from app.mqtt.outbox import Outbox
from app.mqtt.topics import parse_topic, pose_topic, status_topic
from app.service.schemas import EXAMPLE_POSE
from app.settings import SettingsError, load_settings, station_id_from

pytestmark = pytest.mark.timeout(60)

EPC = "354A57182C246FFFFFFFFFFF"
T0 = datetime(2026, 1, 1, 12, 0, 0, tzinfo=UTC)


# -- outbox ---------------------------------------------------------------------------------------------


def test_outbox_keeps_the_newest_payload_per_topic_in_order_of_last_change():
    box = Outbox(10)
    box.put("a", b"1")
    box.put("b", b"1")
    box.put("a", b"2")  # replaces a's waiting payload and goes to the back
    assert box.peek_all() == [("b", b"1"), ("a", b"2")]
    assert box.stats.conflated == 1 and box.stats.dropped == 0
    assert box.take() == ("b", b"1") and box.take() == ("a", b"2") and box.take() is None


def test_outbox_is_bounded_and_drops_the_longest_waiting_topic():
    box = Outbox(3)
    for i in range(10):
        box.put(f"t{i}", str(i).encode())
    assert len(box) == 3 and box.stats.dropped == 7
    assert [t for t, _ in box.peek_all()] == ["t7", "t8", "t9"]
    box.put("t7", b"new")  # a waiting topic changes: nothing more is dropped
    assert len(box) == 3 and box.stats.dropped == 7 and box.peek_all()[-1] == ("t7", b"new")


@given(st.lists(st.tuples(st.integers(0, 20), st.integers(0, 1000)), max_size=200), st.integers(1, 8))
def test_outbox_never_exceeds_its_bound_and_what_it_holds_is_each_topics_newest(ops, bound):
    box = Outbox(bound)
    newest: dict[str, bytes] = {}
    for topic, value in ops:
        box.put(str(topic), str(value).encode())
        newest[str(topic)] = str(value).encode()
        assert len(box) <= bound
    for topic, payload in box.peek_all():
        assert payload == newest[topic]
    assert box.stats.offered == len(ops)
    assert len(box) + box.stats.dropped + box.stats.conflated == len(ops)


def test_outbox_refuses_a_bound_below_one():
    with pytest.raises(ValueError):
        Outbox(0)


# -- topics ---------------------------------------------------------------------------------------------


def test_topics_are_built_and_parsed_back():
    assert pose_topic("rfid-pose", "shelf-1", EPC) == f"rfid-pose/shelf-1/pose/{EPC}"
    ref = parse_topic("site/hall-2", f"site/hall-2/shelf_1/pose/{EPC}")
    assert ref is not None and (ref.station, ref.epc) == ("shelf_1", EPC)
    ref = parse_topic("rfid-pose", status_topic("rfid-pose", "s"))
    assert ref is not None and (ref.station, ref.epc) == ("s", None)
    for bad in (
        "other/s/status",
        "rfid-pose/s",
        "rfid-pose/s/pose",
        "rfid-pose/s t/status",
        "rfid-pose/s/x/y",
    ):
        assert parse_topic("rfid-pose", bad) is None, bad


# -- the fleet view's merge -----------------------------------------------------------------------------


def pose_json(
    station: str | None, *, present: bool = True, at: datetime | None = T0, x: float = 100.0
) -> bytes:
    body = {**EXAMPLE_POSE, "epc": EPC, "present": present, "P": [x, 50.0, 25.0]}
    body["captured_at"] = at.isoformat() if at is not None else None
    if station is not None:
        body["station"] = station
    return Pose.model_validate(body).model_dump_json().encode()


def online(view: FleetView, *stations: str) -> None:
    for s in stations:
        view.ingest(
            f"rfid-pose/{s}/status", json.dumps({"state": "online", "since": T0.isoformat()}).encode()
        )


def fleet_view() -> tuple[FleetView, list[str]]:
    changes: list[str] = []
    view = FleetView("rfid-pose", on_change=lambda stored: changes.append(stored.pose.station or "?"))
    return view, changes


def where(view: FleetView) -> tuple[str | None, bool]:
    stored = view.store.get(EPC)
    assert stored is not None
    return stored.pose.station, stored.pose.present


@pytest.mark.parametrize("departure_first", [True, False])
def test_a_box_carried_from_station_a_to_b_is_at_b_whichever_message_comes_first(departure_first):
    view, changes = fleet_view()
    online(view, "a", "b")
    assert view.ingest(f"rfid-pose/a/pose/{EPC}", pose_json("a", at=T0))
    departure = (f"rfid-pose/a/pose/{EPC}", pose_json("a", present=False, at=T0))
    arrival = (f"rfid-pose/b/pose/{EPC}", pose_json("b", at=T0 + timedelta(seconds=5)))
    for topic, payload in [departure, arrival] if departure_first else [arrival, departure]:
        view.ingest(topic, payload)
    assert where(view) == ("b", True)
    # It leaves b too: b's own newer message replaces b's pose.
    view.ingest(f"rfid-pose/b/pose/{EPC}", pose_json("b", present=False, at=T0 + timedelta(seconds=5)))
    assert where(view) == ("b", False)
    assert changes[-1] == "b"


def test_an_offline_stations_stale_present_pose_loses_to_a_departure_elsewhere_that_is_newer():
    view, _ = fleet_view()
    online(view, "a", "b")
    view.ingest(f"rfid-pose/a/pose/{EPC}", pose_json("a", at=T0))
    view.ingest("rfid-pose/a/status", b'{"state": "offline"}')  # a died with the box in its field
    view.ingest(f"rfid-pose/b/pose/{EPC}", pose_json("b", present=False, at=T0 + timedelta(seconds=9)))
    assert where(view) == ("b", False)


def test_an_older_pose_from_another_station_does_not_replace_a_newer_one():
    view, changes = fleet_view()
    online(view, "a", "b")
    view.ingest(f"rfid-pose/b/pose/{EPC}", pose_json("b", at=T0 + timedelta(seconds=5)))
    assert not view.ingest(f"rfid-pose/a/pose/{EPC}", pose_json("a", at=T0))
    assert where(view) == ("b", True) and view.superseded == 1 and changes == ["b"]


def test_a_repeated_retained_message_is_no_change_and_the_topic_names_the_station():
    view, changes = fleet_view()
    online(view, "a")
    assert view.ingest(f"rfid-pose/a/pose/{EPC}", pose_json(None))  # no station in the body
    assert not view.ingest(f"rfid-pose/a/pose/{EPC}", pose_json(None))
    assert where(view) == ("a", True) and view.unchanged == 1 and changes == ["a"]
    assert json.loads(view.store.get(EPC).json)["station"] == "a"  # type: ignore[union-attr]


def test_bad_messages_are_counted_by_kind_and_never_stored():
    view, changes = fleet_view()
    assert not view.ingest(f"rfid-pose/a/pose/{EPC}", b"not json")
    assert not view.ingest(f"rfid-pose/a/pose/{EPC}", b'{"epc": "x"}')
    assert not view.ingest("rfid-pose/a/pose/NOT-AN-EPC", pose_json("a"))
    assert not view.ingest("rfid-pose/a/pose/3034257BF7194E4000003039", pose_json("a"))  # another EPC's pose
    assert not view.ingest("rfid-pose/a/status", b'{"state": "sleepy"}')
    assert dict(view.rejected) == {"pose": 2, "epc": 2, "status": 1}
    assert len(view.store) == 0 and changes == []


def test_station_views_say_state_since_and_box_counts():
    view, _ = fleet_view()
    online(view, "a")
    view.ingest(f"rfid-pose/a/pose/{EPC}", pose_json("a"))
    view.ingest("rfid-pose/b/status", b'{"state": "offline"}')
    a, b = view.station_views()
    assert (a.station, a.state, a.poses, a.present) == ("a", "online", 1, 1)
    assert a.since == "2026-01-01T12:00:00.000Z"
    assert (b.station, b.state, b.poses) == ("b", "offline", 0) and b.since is not None


def test_memory_is_one_entry_per_epc_however_many_stations_report_it():
    view, _ = fleet_view()
    stations = [f"s{i}" for i in range(50)]
    online(view, *stations)
    for i, s in enumerate(stations):
        view.ingest(f"rfid-pose/{s}/pose/{EPC}", pose_json(s, at=T0 + timedelta(seconds=i)))
    assert len(view.store) == 1 and where(view) == ("s49", True)


# -- settings -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("env", "value", "says"),
    [
        ("RFID_POSE_MQTT__URL", "http://broker:1883", "must be mqtt://"),
        ("RFID_POSE_MQTT__URL", "mqtt://broker:99999", "bad port"),
        ("RFID_POSE_MQTT__URL", "mqtt://", "no host"),
        ("RFID_POSE_MQTT__URL", "mqtt://broker/topic", "only scheme://host"),
        ("RFID_POSE_MQTT__QOS", "3", "less than or equal to 2"),
        ("RFID_POSE_MQTT__TOPIC_PREFIX", "rfid/+/x", "without + #"),
        ("RFID_POSE_MQTT__TOPIC_PREFIX", "/rfid", "without + #"),
        ("RFID_POSE_MQTT__CA_FILE", "/nonexistent/ca.pem", "does not exist"),
        ("RFID_POSE_STATION", "shelf 1", "letters, digits"),
        ("RFID_POSE_STATION", "shelf/1", "letters, digits"),
    ],
)
def test_bad_mqtt_settings_are_refused_naming_the_variable(monkeypatch, env, value, says):
    monkeypatch.setenv(env, value)
    with pytest.raises(SettingsError) as err:
        load_settings()
    (line,) = str(err.value).splitlines()[1:]
    assert line.strip().startswith(env + ":") and says in line


def test_a_url_with_credentials_is_refused_without_echoing_the_password(monkeypatch):
    monkeypatch.setenv("RFID_POSE_MQTT__URL", "mqtts://user:s3cret-pw@broker")
    with pytest.raises(SettingsError) as err:
        load_settings()
    assert "RFID_POSE_MQTT__USERNAME" in str(err.value) and "s3cret-pw" not in str(err.value)


def test_mqtt_defaults_and_the_station_default_from_the_host_name(monkeypatch):
    monkeypatch.setenv("RFID_POSE_MQTT__URL", "mqtt://broker")
    s = load_settings()
    assert (s.mqtt.url, s.mqtt.topic_prefix, s.mqtt.qos) == ("mqtt://broker", "rfid-pose", 1)
    assert station_id_from("shelf.hall-2.example") == "shelf-hall-2-example"
    assert station_id_from("äb c_d") == "-b-c_d"
    assert load_settings().station  # the host name, cleaned: always a valid id
