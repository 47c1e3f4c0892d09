"""docker/docker-compose.yml, parsed and cross-checked against the project (no Docker engine here).

Every command in it is a real `rfid-pose` subcommand whose arguments its own parser accepts; every
port agrees with the Dockerfile, nginx.conf and the commands that listen on it; every RFID_POSE_* key
(in the compose file and in rfid-pose.env.example) is a setting and its value passes the settings'
validation (and the parts build from it); every volume's host path exists and every container path a
setting names is inside a volume; the sim profile's reader and camera show the same boxes, whose PML
documents exist; healthchecks exist wherever `depends_on` waits for `service_healthy`.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import re
import shlex
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
import yaml
from pydantic import BaseModel

from app.cli import COMMANDS
from app.settings import Settings

REPO = Path(__file__).resolve().parent.parent
DOCKER = REPO / "docker"
COMPOSE = DOCKER / "docker-compose.yml"
ENV_EXAMPLE = DOCKER / "rfid-pose.env.example"
IMAGE_SERVICES = (
    "rfid-pose", "reader-sim", "rfid-pose-sim", "reader-sim-llrp", "rfid-pose-sim-llrp",
    "station-a", "station-b", "fleet",
)
# Each simulation profile: its reader simulator and the service reading it.
SIM_PAIRS = {"sim": ("reader-sim", "rfid-pose-sim"), "sim-llrp": ("reader-sim-llrp", "rfid-pose-sim-llrp")}
SERVICES_OF_THE_APP = ("rfid-pose", "rfid-pose-sim", "rfid-pose-sim-llrp")
FLEET_STATIONS = ("station-a", "station-b")
# Host paths the operator provides (docs/deployment.md says how); everything else must be in the repo.
OPERATOR_PATHS = {"./config"}

pytestmark = pytest.mark.timeout(60)


# -- helpers --------------------------------------------------------------------------------------------


def interpolate(value: Any, env: dict[str, str] | None = None) -> Any:
    """Compose's `${VAR}`, `${VAR:-default}` and `$$`, with `env` (defaults when unset), recursively."""
    env = env or {}
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name, op, default = m.group(1), m.group(2), m.group(3)
        if op == ":?":  # required: compose stops with the message when unset; "" here
            return env.get(name) or ""
        return env.get(name) or (default if default is not None else "")

    return re.sub(r"\$\$|\$\{(\w+)(?:(:[-?])([^}]*))?\}", sub, value)


def compose() -> dict[str, Any]:
    doc = yaml.safe_load(COMPOSE.read_text())
    return {k: v for k, v in interpolate(doc).items() if not k.startswith("x-")}


def environment_of(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: str(v) for k, v in env.items()}


def env_file_values(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, sep, value = line.partition("=")
            assert sep, f"{path.name}: {line!r} is not KEY=VALUE"
            out[key.strip()] = value.strip()
    return out


def setting_path_of(key: str) -> tuple[str, ...] | None:
    """RFID_POSE_READER__URL -> ("reader", "url") when that is a field of Settings, else None."""
    if not key.startswith("RFID_POSE_"):
        return None
    parts = tuple(p.lower() for p in key.removeprefix("RFID_POSE_").split("__"))
    model: Any = Settings
    for i, part in enumerate(parts):
        fields = getattr(model, "model_fields", {})
        if part not in fields:
            return None
        annotation = fields[part].annotation
        if i < len(parts) - 1:
            if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
                return None
            model = annotation
    return parts


def volumes_of(service: dict[str, Any]) -> list[tuple[str, str, bool]]:
    """(host, container, read_only) of each bind mount."""
    out = []
    for v in service.get("volumes", []):
        assert isinstance(v, str), "write volumes as host:container[:ro]"
        host, container, *mode = v.split(":")
        out.append((host, container, "ro" in mode))
    return out


def host_path_of(service: dict[str, Any], container_path: str) -> Path | None:
    """Where a container path comes from on the host, through the service's volumes (None: not mounted)."""
    for host, target, _ in volumes_of(service):
        if container_path == target or container_path.startswith(target.rstrip("/") + "/"):
            return (DOCKER / host / Path(container_path).relative_to(target)).resolve()
    return None


def parse_command(argv: list[str]) -> argparse.Namespace:
    """argv as `rfid-pose` would take it: the subcommand's own parser must accept the rest."""
    assert argv[0] == "rfid-pose", argv
    assert argv[1] in COMMANDS, f"{argv[1]} is not an rfid-pose command"
    module = importlib.import_module(COMMANDS[argv[1]][0])
    parser = argparse.ArgumentParser(prog=f"rfid-pose {argv[1]}", exit_on_error=False)
    module.add_arguments(parser)
    try:
        return parser.parse_args(argv[2:])
    except SystemExit as exc:  # argparse exits on some errors even with exit_on_error=False
        raise AssertionError(f"rfid-pose {argv[1]} rejects {argv[2:]}") from exc


def dockerfile() -> Any:
    from test_docker_files import parse_dockerfile

    return parse_dockerfile()[1][-1]


def nginx_listen_port() -> int:
    m = re.search(r"^\s*listen\s+(\d+)\s*;", (DOCKER / "nginx.conf").read_text(), re.MULTILINE)
    assert m, "nginx.conf: no `listen PORT;`"
    return int(m.group(1))


def command_of(name: str, service: dict[str, Any]) -> list[str]:
    cmd = service.get("command")
    if cmd is None:
        exec_form = dockerfile().all("CMD")[-1].exec_form()
        assert exec_form is not None
        return exec_form
    return cmd if isinstance(cmd, list) else shlex.split(cmd)


# -- the checks -----------------------------------------------------------------------------------------


def test_services_and_profiles() -> None:
    services = compose()["services"]
    assert set(services) == {"pml-store", "mosquitto", *IMAGE_SERVICES}
    assert "profiles" not in services["pml-store"]  # the store runs in both modes
    assert services["rfid-pose"]["profiles"] == ["hardware"]
    for profile, (sim, app) in SIM_PAIRS.items():
        assert services[sim]["profiles"] == services[app]["profiles"] == [profile]
    for name in ("mosquitto", *FLEET_STATIONS, "fleet"):
        assert services[name]["profiles"] == ["fleet"], name


def test_image_services_build_the_dockerfile_from_the_repository_root() -> None:
    services = compose()["services"]
    images = set()
    for name in IMAGE_SERVICES:
        build = services[name]["build"]
        context = (DOCKER / build["context"]).resolve()
        assert context == REPO, name
        assert (context / build["dockerfile"]).resolve() == DOCKER / "Dockerfile"
        images.add(services[name]["image"])
    assert len(images) == 1  # one image, built once, for all of them


def test_every_command_is_an_rfid_pose_command_its_parser_accepts() -> None:
    services = compose()["services"]
    for name in IMAGE_SERVICES:
        argv = command_of(name, services[name])
        args = parse_command(argv)
        if name.startswith("reader-sim"):
            assert args.tcp and args.host == "0.0.0.0" and args.no_stdin and args.control_port
    # pml-store is nginx with its default command (nginx -g 'daemon off;'): the config is ours.
    assert services["pml-store"]["image"].startswith("nginx:") and "command" not in services["pml-store"]


def test_ports_agree_with_the_dockerfile_nginx_and_the_simulator() -> None:
    services = compose()["services"]
    final = dockerfile()
    http_port = final.env()["RFID_POSE_HTTP__PORT"]
    for name in SERVICES_OF_THE_APP:
        (mapping,) = services[name]["ports"]
        host, container = mapping.rsplit(":", 1)
        assert container == http_port and host == "8000", mapping  # 8000 unless RFID_POSE_PORT says
    assert services["pml-store"]["expose"] == [str(nginx_listen_port())]
    for sim_name, _ in SIM_PAIRS.values():
        sim = parse_command(command_of(sim_name, services[sim_name]))
        assert set(services[sim_name]["expose"]) == {str(sim.tcp), str(sim.control_port)}
    llrp = parse_command(command_of("reader-sim-llrp", services["reader-sim-llrp"]))
    assert llrp.protocol == "llrp" and llrp.tcp == 5084  # LLRP's own port, as a real reader has


def test_urls_in_the_settings_point_at_the_services() -> None:
    services = compose()["services"]
    location = re.search(r'location ~ "([^"]+)"', (DOCKER / "nginx.conf").read_text())
    assert location
    for name in SERVICES_OF_THE_APP:
        env = environment_of(services[name])
        pml = urlsplit(env["RFID_POSE_PML__URL_TEMPLATE"])
        assert pml.hostname == "pml-store" and pml.port == nginx_listen_port(), name
        assert re.fullmatch(location.group(1), pml.path.replace("{epc}", "3034257BF7194E4000003039"))
        assert "pml-store" in services[name]["depends_on"]
    for sim_name, app_name in SIM_PAIRS.values():
        sim = parse_command(command_of(sim_name, services[sim_name]))
        env = environment_of(services[app_name])
        reader = urlsplit(env["RFID_POSE_READER__URL"])
        scheme = "tcp" if sim.protocol == "llrp" else "socket"  # LLRP URLs are tcp://, serial ones pyserial's
        assert reader.scheme == scheme and reader.hostname == sim_name and reader.port == sim.tcp, app_name
        assert env["RFID_POSE_READER__PROTOCOL"] == sim.protocol


def test_every_env_key_is_a_setting() -> None:
    services = compose()["services"]
    keys = set(env_file_values(ENV_EXAMPLE))
    for name in IMAGE_SERVICES:
        keys |= set(environment_of(services[name]))
    unknown = sorted(k for k in keys if setting_path_of(k) is None)
    assert not unknown, f"not settings of rfid-pose serve: {unknown}"


def _host_env(name: str, service: dict[str, Any], env: dict[str, str]) -> dict[str, str]:
    """The service's settings with container paths replaced by where they come from on the host
    (the operator's calibration by the bundled sample one)."""
    out = dict(env)
    calib = out.get("RFID_POSE_CAMERA__CALIBRATION")
    if calib:
        host = host_path_of(service, calib)
        assert host is not None, f"{name}: {calib} is not inside a volume"
        out["RFID_POSE_CAMERA__CALIBRATION"] = str(
            host if host.is_file() else REPO / "app" / "samples" / "shelf_calibration.json"
        )
    source = out.get("RFID_POSE_CAMERA__SOURCE", "")
    if source.startswith("synthetic:"):
        path = source.removeprefix("synthetic:")
        host = host_path_of(service, path)
        assert host is not None and host.is_file(), f"{name}: scene {path} is not a mounted file"
        out["RFID_POSE_CAMERA__SOURCE"] = f"synthetic:{host}"
    return out


@pytest.mark.parametrize("name", SERVICES_OF_THE_APP)
def test_the_settings_of_each_mode_validate_and_build(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.service.app import build_parts
    from app.settings import load_settings

    services = compose()["services"]
    service = services[name]
    env: dict[str, str] = {}
    for entry in service.get("env_file", []):
        path = entry["path"] if isinstance(entry, dict) else entry
        example = DOCKER / (path + ".example")
        assert (DOCKER / path).is_file() or example.is_file(), f"{name}: env_file {path} has no .example"
        env.update(env_file_values(DOCKER / path if (DOCKER / path).is_file() else example))
    env.update(environment_of(service))
    env.update({k: v for k, v in dockerfile().env().items() if k.startswith("RFID_POSE_")})
    for key in list(__import__("os").environ):
        if key.startswith("RFID_POSE_"):
            monkeypatch.delenv(key)
    for key, value in _host_env(name, service, env).items():
        monkeypatch.setenv(key, value)
    settings = load_settings()
    assert settings.http.host == "0.0.0.0" and settings.http.port == 8000
    # No token, no start: serve refuses 0.0.0.0 without one (the example leaves it to the operator).
    from app.cli import CliError
    from app.commands.serve import refuse_open_bind

    assert settings.api_token is None
    with pytest.raises(CliError, match="without RFID_POSE_API_TOKEN"):
        refuse_open_bind(settings)
    monkeypatch.setenv("RFID_POSE_API_TOKEN", "a-generated-token")
    settings = load_settings()
    refuse_open_bind(settings)
    parts = build_parts(settings)  # builds, opens nothing: the reader, camera and PML client as configured
    asyncio.run(parts.pml.aclose())
    if name == "rfid-pose":
        devices = {d.split(":")[1] for d in service["devices"]}
        assert settings.reader.url in devices  # the serial device it reads is passed through
        assert settings.camera.source == "opencv:0" and "/dev/video0" in devices
        assert {"dialout", "video"} <= set(service["group_add"])
    else:
        assert type(parts.camera).__name__ == "SyntheticCamera"


def test_volumes_exist_and_the_store_is_read_only() -> None:
    services = compose()["services"]
    for name, service in services.items():
        for host, _target, _ro in volumes_of(service):
            if host in OPERATOR_PATHS:
                continue
            assert (DOCKER / host).exists(), f"{name}: volume source {host} does not exist"
    store = {target: (host, ro) for host, target, ro in volumes_of(services["pml-store"])}
    conf = (DOCKER / "nginx.conf").read_text()
    root = re.search(r"^\s*root\s+(\S+)\s*;", conf, re.MULTILINE)
    assert root and store[root.group(1)] == ("../pml_store", True)
    assert store["/etc/nginx/nginx.conf"] == ("./nginx.conf", True)
    assert services["pml-store"].get("read_only") is True
    guide = (REPO / "docs" / "deployment.md").read_text()
    for path in OPERATOR_PATHS:
        assert path.removeprefix("./") in guide, f"docs/deployment.md must say what goes into {path}"


@pytest.mark.parametrize("profile", sorted(SIM_PAIRS))
def test_the_sim_reader_and_camera_show_the_same_boxes_and_their_pml_exists(profile: str) -> None:
    from app.sim.world import load_scene

    services = compose()["services"]
    sim_name, app_name = SIM_PAIRS[profile]
    sim = parse_command(command_of(sim_name, services[sim_name]))
    tags = {t.split(":")[0]: int(t.split(":")[1]) if ":" in t else 1 for t in sim.tag}
    source = environment_of(services[app_name])["RFID_POSE_CAMERA__SOURCE"].removeprefix("synthetic:")
    scene_file = host_path_of(services[app_name], source)
    assert scene_file is not None
    scene = {b.epc: b.antenna for b in load_scene(scene_file)}
    assert scene == tags and scene
    for epc in scene:
        assert (REPO / "pml_store" / f"{epc}.xml").is_file(), epc


def test_healthchecks_wherever_depends_on_waits_for_them() -> None:
    services = compose()["services"]
    image_health = dockerfile().all("HEALTHCHECK")
    for name, service in services.items():
        for dep, cond in service.get("depends_on", {}).items():
            assert cond == {"condition": "service_healthy"}, (name, dep)
            target = services[dep]
            assert "healthcheck" in target or (dep in IMAGE_SERVICES and image_health), dep
    store_check = " ".join(services["pml-store"]["healthcheck"]["test"])
    assert f"127.0.0.1:{nginx_listen_port()}/healthz" in store_check
    assert "location = /healthz" in (DOCKER / "nginx.conf").read_text()
    for sim_name, _ in SIM_PAIRS.values():
        sim = parse_command(command_of(sim_name, services[sim_name]))
        sim_check = services[sim_name]["healthcheck"]["test"]
        assert f"('127.0.0.1', {sim.control_port})" in sim_check[-1]
        assert f"{sim.tcp})" not in sim_check[-1]  # the reader port is left to the service


def test_interpolation_helper() -> None:
    assert interpolate("${A:-x}-${B}-$$", {"B": "b"}) == "x-b-$"
    assert interpolate({"k": ["${A:-/dev/ttyUSB0}:/dev/ttyUSB0"]}) == {"k": ["/dev/ttyUSB0:/dev/ttyUSB0"]}


# -- the fleet profile (SPEC §14) -----------------------------------------------------------------------


def mosquitto_listener_port() -> int:
    m = re.search(r"^listener\s+(\d+)\s*$", (DOCKER / "mosquitto.conf").read_text(), re.MULTILINE)
    assert m, "mosquitto.conf: no `listener PORT`"
    return int(m.group(1))


def test_the_fleet_profile_points_every_station_and_the_fleet_view_at_the_mosquitto_service(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from app.settings import load_settings

    services = compose()["services"]
    broker = services["mosquitto"]
    assert broker["image"].startswith("eclipse-mosquitto:")
    assert ("./mosquitto.conf", "/mosquitto/config/mosquitto.conf", True) in volumes_of(broker)
    port = mosquitto_listener_port()
    assert broker["expose"] == [str(port)]
    check = broker["healthcheck"]["test"]
    assert f"-p {port}" in " ".join(check) and "$SYS/broker/uptime" in check
    names = set()
    for name in FLEET_STATIONS:
        service = services[name]
        args = parse_command(command_of(name, service))
        assert command_of(name, service)[1] == "demo" and args.host == "0.0.0.0" and args.port == 8000
        pml_dir = host_path_of(service, str(args.pml_dir))
        assert pml_dir is not None and (pml_dir / "boxes.json").is_file(), name
        env = environment_of(service)
        url = urlsplit(env["RFID_POSE_MQTT__URL"])
        assert (url.scheme, url.hostname, url.port) == ("mqtt", "mosquitto", port), name
        assert service["depends_on"] == {"mosquitto": {"condition": "service_healthy"}}
        for key in [k for k in __import__("os").environ if k.startswith("RFID_POSE_")]:
            monkeypatch.delenv(key)
        for key, value in env.items():
            monkeypatch.setenv(key, value)
        settings = load_settings()  # the station's MQTT settings validate
        assert settings.mqtt.url == env["RFID_POSE_MQTT__URL"]
        names.add(settings.station)
    assert names == set(FLEET_STATIONS)  # each station its own id: its own topics
    fleet = services["fleet"]
    args = parse_command(command_of("fleet", fleet))
    url = urlsplit(args.mqtt)
    assert (url.scheme, url.hostname, url.port) == ("mqtt", "mosquitto", port)
    assert args.host == "0.0.0.0" and args.port == 8000
    published = [services[n]["ports"][0].rsplit(":", 1)[0] for n in (*FLEET_STATIONS, "fleet")]
    assert published == ["8001", "8002", "8090"]  # none collides with the sim / hardware modes' 8000


def test_the_mosquitto_config_runs_in_a_real_mosquitto_and_keeps_retained_messages(tmp_path: Path) -> None:
    """Debian's mosquitto with docker/mosquitto.conf, only the listener moved to a free loopback port
    and the data directory to tmp: it starts, and a retained message survives a broker restart."""
    import os
    import shutil
    import socket
    import subprocess
    import time

    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not Path(exe).exists():
        pytest.skip("Debian's mosquitto is not installed (.ci/run installs it)")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conf = (DOCKER / "mosquitto.conf").read_text()
    conf = re.sub(r"^listener\s+\d+\s*$", f"listener {port} 127.0.0.1", conf, flags=re.MULTILINE)
    conf = conf.replace("/mosquitto/data/", f"{tmp_path}/")
    # Started as root, Debian's mosquitto drops to its own user, which cannot write to tmp_path; the
    # image runs it as its `mosquitto` user over its own /mosquitto/data.
    conf += "\nuser root\n" if os.geteuid() == 0 else ""
    (tmp_path / "m.conf").write_text(conf)

    def start() -> subprocess.Popen[bytes]:
        proc = subprocess.Popen(
            [exe, "-c", str(tmp_path / "m.conf")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        deadline = time.monotonic() + 10
        while True:
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            try:
                socket.create_connection(("127.0.0.1", port), 0.5).close()
                return proc
            except OSError:
                assert time.monotonic() < deadline, "mosquitto did not listen"
                time.sleep(0.05)

    import paho.mqtt.publish as publish
    import paho.mqtt.subscribe as subscribe

    proc = start()
    try:
        publish.single(
            "rfid-pose/s/status", b'{"state": "online"}', qos=1, retain=True, hostname="127.0.0.1", port=port
        )
    finally:
        proc.terminate()
        proc.wait(10)
    proc = start()  # persistence on: the retained status is still there
    try:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1) as pool:  # paho's simple() has no timeout of its own
            msg = pool.submit(
                subscribe.simple, "rfid-pose/+/status", hostname="127.0.0.1", port=port, retained=True
            ).result(timeout=15)
        assert msg.payload == b'{"state": "online"}' and msg.retain  # type: ignore[union-attr]
    finally:
        proc.terminate()
        proc.wait(10)


def test_the_token_is_required_not_defaulted() -> None:
    raw = yaml.safe_load(COMPOSE.read_text())["services"]
    token = raw["rfid-pose-sim"]["environment"]["RFID_POSE_API_TOKEN"]
    assert token.startswith("${RFID_POSE_API_TOKEN:?")  # compose stops with the message when unset
    assert "RFID_POSE_API_TOKEN" not in (raw["rfid-pose"].get("environment") or {})  # from the env file
    example = env_file_values(ENV_EXAMPLE)
    assert example["RFID_POSE_API_TOKEN"] == ""  # no shared default token; the comment says how to make one
    assert "secrets.token_urlsafe" in ENV_EXAMPLE.read_text()
