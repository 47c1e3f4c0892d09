"""Settings: env names that are contracts, TOML via --config, precedence, and clear messages."""

from __future__ import annotations

import pytest

from app.settings import SettingsError, load_settings

pytestmark = pytest.mark.timeout(30)


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    import os

    for key in list(os.environ):
        if key.startswith("RFID_POSE_"):
            monkeypatch.delenv(key)


def test_defaults_are_valid():
    s = load_settings()
    assert s.reader.protocol == "r2000" and s.reader.poll_interval_s == 0.1 and s.camera.source == "synthetic"
    assert s.api_token is None and s.http.port == 8000


def test_contract_env_names(monkeypatch, tmp_path):
    cal = tmp_path / "cal.json"
    cal.write_text("{}")
    env = {
        "RFID_POSE_READER__PROTOCOL": "BRI",
        "RFID_POSE_READER__URL": "socket://127.0.0.1:2189",
        "RFID_POSE_READER__POLL_INTERVAL_S": "0.25",
        "RFID_POSE_READER__ANTENNAS": "1,2",
        "RFID_POSE_PML__URL_TEMPLATE": "http://ons.local/pml/{epc}.xml",
        "RFID_POSE_CAMERA__SOURCE": "opencv:0",
        "RFID_POSE_CAMERA__CALIBRATION": str(cal),
        "RFID_POSE_API_TOKEN": "0123456789abcdef",
        "RFID_POSE_HTTP__CORS_ORIGINS": "http://a.example, http://b.example",
    }
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    s = load_settings()
    assert s.reader.protocol == "bri" and s.reader.url == "socket://127.0.0.1:2189"
    assert s.reader.poll_interval_s == 0.25 and s.reader.antennas == [1, 2]
    assert s.pml.url_template == "http://ons.local/pml/{epc}.xml"
    assert s.camera.source == "opencv:0" and s.camera.calibration == cal
    assert s.api_token is not None and s.api_token.get_secret_value() == "0123456789abcdef"
    assert "0123456789abcdef" not in repr(s)  # a secret stays secret in logs
    assert s.http.cors_origins == ["http://a.example", "http://b.example"]


def test_toml_file_then_env_then_overrides(monkeypatch, tmp_path):
    cfg = tmp_path / "rfid-pose.toml"
    cfg.write_text(
        '[reader]\nprotocol = "bri"\nurl = "/dev/ttyUSB0"\npoll_interval_s = 0.5\n'
        '[pml]\nurl_template = "http://store/{epc}.xml"\n[http]\nport = 9000\ncors_origins = ["http://x"]\n'
    )
    s = load_settings(cfg)
    assert (s.reader.protocol, s.reader.url, s.reader.poll_interval_s) == ("bri", "/dev/ttyUSB0", 0.5)
    assert s.http.port == 9000 and s.http.cors_origins == ["http://x"]
    monkeypatch.setenv("RFID_POSE_READER__POLL_INTERVAL_S", "0.2")
    s = load_settings(cfg)
    assert s.reader.poll_interval_s == 0.2 and s.reader.url == "/dev/ttyUSB0"  # env wins, file fills the rest
    s = load_settings(cfg, http={"port": 1234})
    assert s.http.port == 1234 and s.http.cors_origins == ["http://x"]


@pytest.mark.parametrize(
    ("env", "message"),
    [
        (
            {"RFID_POSE_READER__POLL_INTERVAL_S": "0"},
            "RFID_POSE_READER__POLL_INTERVAL_S: Input should be greater than 0",
        ),
        (
            {"RFID_POSE_READER__POLL_INTERVAL_S": "fast"},
            "RFID_POSE_READER__POLL_INTERVAL_S: Input should be a valid",
        ),
        ({"RFID_POSE_CAMERA__SOURCE": "usb:0"}, "RFID_POSE_CAMERA__SOURCE: Value error, unknown camera kind"),
        (
            {"RFID_POSE_CAMERA__CALIBRATION": "/no/such.json"},
            "RFID_POSE_CAMERA__CALIBRATION: Value error, calibration",
        ),
        (
            {"RFID_POSE_PML__URL_TEMPLATE": "http://x/pml.xml"},
            "RFID_POSE_PML__URL_TEMPLATE: Value error, must contain",
        ),
        ({"RFID_POSE_READER__ANTENNAS": "0"}, "RFID_POSE_READER__ANTENNAS: Value error, must be one or more"),
        ({"RFID_POSE_API_TOKEN": "abc"}, "RFID_POSE_API_TOKEN: Value error, must be at least 8"),
        ({"RFID_POSE_HTTP__PORT": "70000"}, "RFID_POSE_HTTP__PORT: Input should be less than or equal"),
    ],
)
def test_bad_values_name_the_variable(monkeypatch, env, message):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SettingsError) as err:
        load_settings()
    assert message in str(err.value)
    assert "Traceback" not in str(err.value)
    if "API_TOKEN" in message:
        assert "abc" not in str(err.value).split(":", 1)[1].replace("at least", "")


def test_bad_config_files(tmp_path):
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[reader\nprotocol=")
    with pytest.raises(SettingsError, match="not valid TOML"):
        load_settings(bad)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text('[reader]\nprotocl = "bri"\n[nonsense]\nx = 1\n')
    with pytest.raises(SettingsError) as err:
        load_settings(unknown)
    text = str(err.value)
    assert "RFID_POSE_READER__PROTOCL (or [reader] protocl in the config file): unknown setting" in text
    assert "RFID_POSE_NONSENSE (or nonsense in the config file): unknown setting" in text


def test_building_the_parts_checks_what_the_settings_cannot(tmp_path):
    from app.service.app import build_parts

    with pytest.raises(SettingsError, match="RFID_POSE_READER__URL is not set"):
        build_parts(load_settings())
    with pytest.raises(SettingsError, match="unknown reader protocol 'mqtt'"):
        build_parts(load_settings(reader={"protocol": "mqtt", "url": "/dev/null"}))
    with pytest.raises(SettingsError, match="RFID_POSE_CAMERA__CALIBRATION is not set: a opencv camera"):
        build_parts(load_settings(reader={"url": "/dev/null"}, camera={"source": "opencv:0"}))
    bad = tmp_path / "cal.json"
    bad.write_text('{"model": "pinhole", "units": "mm"}')
    with pytest.raises(SettingsError, match=r"RFID_POSE_CAMERA__CALIBRATION: .*cal\.json"):
        build_parts(load_settings(reader={"url": "/dev/null"}, camera={"calibration": str(bad)}))
    parts = build_parts(load_settings(reader={"url": "/dev/null"}))
    assert parts.calibration.units == "mm" and tuple(parts.calibration.image_size) == (640, 480)


def test_shelf_policy_settings_from_env_and_toml(monkeypatch, tmp_path):
    assert load_settings().pose.policy == "shelf"  # the default (SPEC §12)
    monkeypatch.setenv("RFID_POSE_POSE__POLICY", "thesis")
    monkeypatch.setenv("RFID_POSE_POSE__ZONES", '{"1": [[[0, 0], [200, 0], [200, 300]]]}')
    s = load_settings()
    assert s.pose.policy == "thesis" and s.pose.zones == {1: [[(0.0, 0.0), (200.0, 0.0), (200.0, 300.0)]]}
    monkeypatch.delenv("RFID_POSE_POSE__ZONES")
    cfg = tmp_path / "site.toml"
    cfg.write_text("[pose]\ncontinuity_mm = 8\n[pose.zones]\n2 = [[[0, 0], [1, 0], [1, 1], [0, 1]]]\n")
    s = load_settings(cfg)
    assert s.pose.continuity_mm == 8 and list(s.pose.zones) == [2]


@pytest.mark.parametrize(
    ("env", "message"),
    [
        ({"RFID_POSE_POSE__POLICY": "greedy"}, "RFID_POSE_POSE__POLICY"),
        ({"RFID_POSE_POSE__ZONES": '{"1": [[[0, 0], [1, 1]]]}'}, "at least 3 corners"),
        ({"RFID_POSE_POSE__ZONES": '{"0": [[[0, 0], [1, 0], [1, 1]]]}'}, "1-based"),
        ({"RFID_POSE_POSE__CONTINUITY_MM": "0"}, "RFID_POSE_POSE__CONTINUITY_MM"),
    ],
)
def test_bad_shelf_policy_settings_are_one_clear_line(monkeypatch, env, message):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SettingsError, match=message):
        load_settings()


def test_an_llrp_reader_url_is_checked_at_start_in_one_line(monkeypatch):
    from app.service.app import build_parts

    monkeypatch.setenv("RFID_POSE_READER__PROTOCOL", "llrp")
    monkeypatch.setenv("RFID_POSE_READER__URL", "/dev/ttyUSB0")
    with pytest.raises(SettingsError) as err:
        load_settings()
    (line,) = str(err.value).splitlines()[1:]
    assert line.strip().startswith("RFID_POSE_READER__URL: ") and "tcp://HOST:PORT or HOST:PORT" in line
    monkeypatch.setenv("RFID_POSE_READER__URL", "tcp://192.0.2.7:5084")
    monkeypatch.setenv("RFID_POSE_READER__KEEPALIVE_S", "2.5")
    settings = load_settings()
    assert settings.reader.keepalive_s == 2.5
    parts = build_parts(settings)  # opens nothing
    reader = parts.poller.reader
    assert (reader.protocol, reader.host, reader.port) == ("llrp", "192.0.2.7", 5084)
    assert reader.settings.keepalive_s == 2.5
    monkeypatch.setenv("RFID_POSE_READER__KEEPALIVE_S", "0")
    with pytest.raises(SettingsError, match="RFID_POSE_READER__KEEPALIVE_S"):
        load_settings()


def test_antenna_zero_means_all_for_llrp_only():
    from drivers.readers.registry import create_reader

    assert load_settings(reader={"protocol": "llrp", "url": "h:5084", "antennas": "0"}).reader.antennas == [0]
    with pytest.raises(SettingsError, match=r"ANTENNAS: .*\(0, all antennas, is for llrp\)"):
        load_settings(reader={"protocol": "r2000", "url": "/dev/null", "antennas": "0"})
    with pytest.raises(SettingsError, match="RFID_POSE_READER__ANTENNAS"):
        load_settings(reader={"protocol": "llrp", "url": "h:5084", "antennas": "0,1"})
    with pytest.raises(ValueError, match=r"antenna 0 .* is for LLRP readers"):
        create_reader("bri", "/dev/null", antennas="0")
