"""Safe defaults of `rfid-pose serve`, checked on the real program: misspelt RFID_POSE_* variables
stop it with one line naming the closest setting; it refuses to listen beyond loopback without a
token unless told (--insecure / RFID_POSE_HTTP__INSECURE)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from app.env_names import NOT_SETTINGS, known_names, unknown_variables
from app.settings import ENV_PREFIX, Settings, SettingsError, load_settings

pytestmark = pytest.mark.timeout(60)


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("RFID_POSE_")}
    env.update(extra)
    return env


def serve(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app", "serve", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=_clean_env(**env),
    )


@pytest.mark.parametrize(
    ("var", "suggestion"),
    [
        ("RFID_POSE_LOG_LEVL", "RFID_POSE_LOG_LEVEL"),
        ("RFID_POSE_API_TOKNE", "RFID_POSE_API_TOKEN"),
        ("RFID_POSE_REDER__URL", "RFID_POSE_READER__URL"),
        ("RFID_POSE_HTTP__PROT", "RFID_POSE_HTTP__PORT"),
        ("rfid_pose_camera__sorce", "RFID_POSE_CAMERA__SOURCE"),
    ],
)
def test_a_misspelt_variable_is_refused_with_the_closest_name(monkeypatch, var, suggestion):
    for key in list(os.environ):
        if key.upper().startswith(ENV_PREFIX):
            monkeypatch.delenv(key)
    monkeypatch.setenv(var, "x")
    with pytest.raises(SettingsError) as err:
        load_settings()
    text = str(err.value)
    assert "\n" not in text and var in text and f"did you mean {suggestion}?" in text


def test_the_known_names_come_from_the_model_so_new_settings_are_known():
    from pydantic import BaseModel, ConfigDict

    class Mqtt(BaseModel):
        model_config = ConfigDict(extra="forbid")
        url: str = "mqtt://127.0.0.1"

    class Later(Settings):  # as a colleague's added group would be
        mqtt: Mqtt | None = None
        station: str = "s1"

    names, _ = known_names(Later, ENV_PREFIX)
    assert {"RFID_POSE_MQTT", "RFID_POSE_MQTT__URL", "RFID_POSE_STATION", "RFID_POSE_READER__URL"} <= names
    env = {"RFID_POSE_MQQT__URL": "x", "RFID_POSE_STATON": "y", "RFID_POSE_MQTT__URL": "z", "PATH": "/bin"}
    assert unknown_variables(env, Later, ENV_PREFIX) == [
        ("RFID_POSE_MQQT__URL", "RFID_POSE_MQTT__URL"),
        ("RFID_POSE_STATON", "RFID_POSE_STATION"),
    ]
    assert unknown_variables(dict.fromkeys(NOT_SETTINGS, "1"), Later, ENV_PREFIX) == []


def test_serve_stops_on_a_misspelt_variable_with_one_line():
    r = serve("--port", "0", RFID_POSE_LOG_LEVL="debug", RFID_POSE_READER__URL="/dev/null")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "RFID_POSE_LOG_LEVL (did you mean RFID_POSE_LOG_LEVEL?)" in lines[0]


def test_serve_refuses_a_non_loopback_bind_without_a_token():
    r = serve("--host", "0.0.0.0", "--port", "0", RFID_POSE_READER__URL="/dev/null")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "refusing to listen on 0.0.0.0 without RFID_POSE_API_TOKEN" in lines[0]
    assert "--insecure" in lines[0]


@pytest.mark.parametrize(
    ("args", "env"),
    [
        (("--insecure",), {}),
        ((), {"RFID_POSE_HTTP__INSECURE": "true"}),
        ((), {"RFID_POSE_API_TOKEN": "a-long-enough-token"}),
    ],
)
def test_told_or_with_a_token_it_gets_past_the_check(args, env):
    # Past the bind check the next refusal is the missing reader: proof the check let it through,
    # without binding 0.0.0.0 on a shared machine.
    r = serve("--host", "0.0.0.0", "--port", "0", *args, **env)
    assert r.returncode == 2 and "RFID_POSE_READER__URL is not set" in r.stderr, r.stderr


def test_loopback_addresses_need_no_token():
    from app.commands.serve import is_loopback

    assert all(is_loopback(h) for h in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "192.0.2.1", "example.com"))


def test_demo_has_the_same_safe_default():
    r = subprocess.run(
        [sys.executable, "-m", "app", "demo", "--host", "0.0.0.0", "--port", "0"],
        capture_output=True,
        text=True,
        timeout=120,
        env=_clean_env(),
    )
    assert r.returncode == 2
    assert "rfid-pose demo: error: refusing to listen on 0.0.0.0 without RFID_POSE_API_TOKEN" in r.stderr
