"""`mqtts://` with `RFID_POSE_MQTT__CA_FILE`: a private Mosquitto with a TLS listener whose
certificate is signed by a CA made here (openssl), a station publishing through it and the fleet
view reading through it; a station that is not given the CA does not connect (and keeps serving)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from mosquitto_broker import MOSQUITTO, Mosquitto
from service_doubles import ServerThread, build_test_app, running, service_settings, wait_for

from app.fleet.app import create_fleet_app
from app.models import Pose
from app.service.schemas import EXAMPLE_POSE
from app.settings import Settings

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(
        not Path(MOSQUITTO).exists() or shutil.which("openssl") is None, reason="needs mosquitto and openssl"
    ),
]


def make_ca_and_server_cert(d: Path) -> tuple[Path, Path, Path]:
    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d, timeout=60)

    ssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-days",
        "2",
        "-subj",
        "/CN=test-ca",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
    )
    ssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-subj",
        "/CN=localhost",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
    )
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    ssl(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-extfile",
        "ext.cnf",
        "-out",
        "server.pem",
    )
    return d / "ca.pem", d / "server.pem", d / "server.key"


class TlsMosquitto(Mosquitto):
    def __init__(self, workdir: Path, cert: Path, key: Path) -> None:
        super().__init__(workdir)
        text = self.config.read_text().replace(
            f"listener {self.port} 127.0.0.1\n",
            f"listener {self.port} 127.0.0.1\ncertfile {cert}\nkeyfile {key}\n",
        )
        # Started as root, Debian's mosquitto drops to its own user: it must still read the key.
        self.config.write_text(text + "user root\n")

    @property
    def url(self) -> str:
        return f"mqtts://127.0.0.1:{self.port}"


async def test_a_station_and_the_fleet_view_speak_mqtts_with_the_ca_file(tmp_path):
    ca, cert, key = make_ca_and_server_cert(tmp_path)
    broker = TlsMosquitto(tmp_path, cert, key).start()
    try:
        settings = service_settings(mqtt={"url": broker.url, "ca_file": str(ca)}, station="tls-station")
        app, _, _ = build_test_app(settings)
        async with running(app):
            app.state.service.store.put(Pose.model_validate(EXAMPLE_POSE))
            await wait_for(lambda: app.state.mqtt.published >= 2, timeout_s=30)  # online + the pose
            fleet_settings = Settings(mqtt={"url": broker.url, "ca_file": str(ca)})
            with ServerThread(create_fleet_app(fleet_settings)) as fleet:
                import httpx

                async with httpx.AsyncClient(base_url=fleet.url, timeout=10) as c:

                    async def fleet_has_it() -> bool:
                        r = await c.get(f"/pose/{EXAMPLE_POSE['epc']}")
                        return r.status_code == 200 and r.json()["station"] == "tls-station"

                    await wait_for(fleet_has_it, timeout_s=30)
                    views = (await c.get("/stations")).json()
                    assert [(v["station"], v["state"]) for v in views] == [("tls-station", "online")]
    finally:
        broker.stop()


async def test_without_the_ca_the_broker_is_not_trusted_and_the_station_keeps_serving(tmp_path):
    _, cert, key = make_ca_and_server_cert(tmp_path)
    broker = TlsMosquitto(tmp_path, cert, key).start()
    try:
        settings = service_settings(mqtt={"url": broker.url})  # the system's CAs do not know test-ca
        app, _, _ = build_test_app(settings)
        async with running(app) as client:
            app.state.service.store.put(Pose.model_validate(EXAMPLE_POSE))
            await wait_for(lambda: app.state.mqtt.connect_failures >= 1, timeout_s=30)
            assert not app.state.mqtt.connected and app.state.mqtt.published == 0
            assert "CERTIFICATE_VERIFY_FAILED" in (app.state.mqtt.last_error or "").upper().replace(" ", "_")
            assert (await client.get(f"/pose/{EXAMPLE_POSE['epc']}")).status_code == 200
    finally:
        broker.stop()
