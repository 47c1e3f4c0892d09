"""docker/nginx.conf run by a real nginx (Debian's), serving pml_store/, and the compose sim profile
replayed on loopback through it: `rfid-pose reader-sim` with the compose file's own arguments, and
`rfid-pose serve` with the compose file's own environment, fetching its PML from that nginx.

Only what cannot be the same on a test machine is rewritten, each rewrite asserted to apply: the
listen port (a free one on 127.0.0.1), the root (the repository's pml_store/), the /tmp paths (a test
directory), the compose service names (127.0.0.1 and the ports the processes got), the container
paths (where the volumes come from) and the listen address of the service (loopback, not 0.0.0.0).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from test_docker_compose import SIM_PAIRS, command_of, compose, environment_of, host_path_of
from test_docker_files import parse_dockerfile

REPO = Path(__file__).resolve().parent.parent
DOCKER = REPO / "docker"
PML_STORE = REPO / "pml_store"
EPC = "3034257BF7194E4000003039"
CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")

pytestmark = pytest.mark.timeout(120)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rewrite(text: str, old: str, new: str, count: int) -> str:
    found = text.count(old)
    assert found == count, f"expected {count} x {old!r}, found {found}: the test's rewrite is stale"
    return text.replace(old, new)


def _until(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(httpx.HTTPError, OSError):
            value = predicate()
            if value:
                return value
        time.sleep(0.1)
    raise AssertionError(what)


def _stop(proc: subprocess.Popen[Any]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


@pytest.fixture(scope="module")
def nginx(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    exe = shutil.which("nginx") or ("/usr/sbin/nginx" if os.access("/usr/sbin/nginx", os.X_OK) else None)
    if exe is None:
        if CI:
            pytest.fail("nginx is missing: .ci/run installs it (apt-get install nginx)")
        pytest.skip("nginx is not installed (apt-get install nginx)")
    tmp = tmp_path_factory.mktemp("nginx")
    port = _free_port()
    conf = (DOCKER / "nginx.conf").read_text()
    # /tmp first: the checkout itself may live under /tmp, and its path must not be counted.
    conf = _rewrite(conf, " /tmp/", f" {tmp}/", 6)
    conf = _rewrite(conf, "listen 8081;", f"listen 127.0.0.1:{port};", 1)
    conf = _rewrite(conf, "root /usr/share/nginx/pml_store;", f"root {PML_STORE};", 1)
    (tmp / "nginx.conf").write_text(conf)
    # As root, workers would run as Debian's www-data, which may not reach a checkout under a private
    # home; in the image they run as nginx's own user over a volume it can read.
    globals_ = "daemon off;" + (" user root;" if os.geteuid() == 0 else "")
    base = [exe, "-p", str(tmp), "-c", str(tmp / "nginx.conf"), "-g", globals_]
    check = subprocess.run([*base, "-t"], capture_output=True, text=True, timeout=30)
    assert check.returncode == 0, check.stderr
    log = (tmp / "access.log").open("w")
    errors = (tmp / "error.log").open("w")
    proc = subprocess.Popen(base, stdout=log, stderr=errors, stdin=subprocess.DEVNULL, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        _until(lambda: httpx.get(url + "/healthz", timeout=2).status_code == 200, 30, "nginx did not start")
        yield {"url": url, "port": port, "log": tmp / "access.log"}
    finally:
        _stop(proc)
        log.close()
        errors.close()


def test_documents_with_validators_and_revalidation(nginx: dict[str, Any]) -> None:
    url = f"{nginx['url']}/{EPC}.xml"
    r = httpx.get(url)
    assert r.status_code == 200 and r.content == (PML_STORE / f"{EPC}.xml").read_bytes()
    assert r.headers["content-type"].startswith("application/xml")
    assert r.headers["cache-control"] == "no-cache"
    etag, modified = r.headers["etag"], r.headers["last-modified"]
    assert re.fullmatch(r'"[0-9a-f]+-[0-9a-f]+"', etag)  # strong: nginx's mtime-size
    r = httpx.get(url, headers={"If-None-Match": etag})
    assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == etag
    r = httpx.get(url, headers={"If-Modified-Since": modified})
    assert r.status_code == 304
    r = httpx.get(url, headers={"If-None-Match": '"something-else"'})
    assert r.status_code == 200


def test_only_pml_names_are_served(nginx: dict[str, Any]) -> None:
    base = nginx["url"]
    assert httpx.get(f"{base}/healthz").text == "ok\n"
    for path in ("/", f"/{EPC.lower()}.xml", "/boxes.json", "/README.md", f"/{EPC}.xml.bak",
                 "/%2e%2e/pyproject.toml", "/0000.xml"):
        r = httpx.get(base + path)
        assert r.status_code in (400, 404), path  # 400: nginx refuses a path that climbs out of the root
        assert r.headers.get("server", "nginx") == "nginx", r.headers  # server_tokens off: no version
        assert "nginx/" not in r.text


@pytest.mark.parametrize("profile", sorted(SIM_PAIRS))
def test_the_sim_profile_on_loopback_fetches_its_pml_through_nginx(
    nginx: dict[str, Any], tmp_path: Path, profile: str
) -> None:
    services = compose()["services"]
    sim_name, app_name = SIM_PAIRS[profile]
    # The reader simulator, as compose runs it, on free ports of 127.0.0.1.
    argv = command_of(sim_name, services[sim_name])
    swaps = {"--tcp": "0", "--control-port": "0", "--host": "127.0.0.1"}
    for flag, value in swaps.items():
        argv[argv.index(flag) + 1] = value
    logs = contextlib.ExitStack()
    sim_log = logs.enter_context((tmp_path / "sim.log").open("w"))
    serve_log = logs.enter_context((tmp_path / "serve.log").open("w"))
    sim = subprocess.Popen(
        [sys.executable, "-m", "app", *argv[1:]], cwd=tmp_path, stdout=subprocess.PIPE,
        stderr=sim_log, stdin=subprocess.DEVNULL, text=True,
    )
    serve: subprocess.Popen[str] | None = None
    try:
        assert sim.stdout is not None
        reader_url = sim.stdout.readline().strip()
        control = sim.stdout.readline().strip()
        scheme = "tcp" if profile == "sim-llrp" else "socket"
        assert reader_url.startswith(f"{scheme}://127.0.0.1:") and control.startswith("control socket://"), (
            reader_url, control, (tmp_path / "sim.log").read_text())
        # The service, with the compose environment of rfid-pose-sim(-llrp) and the image's ENV.
        service = services[app_name]
        env = {k: v for k, v in os.environ.items() if not k.startswith("RFID_POSE_")}
        env.update({k: v for k, v in parse_dockerfile()[1][-1].env().items() if k.startswith("RFID_POSE_")})
        env.update(environment_of(service))
        assert env["RFID_POSE_READER__URL"].startswith(f"{scheme}://{sim_name}:")
        env["RFID_POSE_READER__URL"] = reader_url
        env["RFID_POSE_PML__URL_TEMPLATE"] = _rewrite(
            env["RFID_POSE_PML__URL_TEMPLATE"], "//pml-store:8081/", f"//127.0.0.1:{nginx['port']}/", 1)
        scene = host_path_of(service, env["RFID_POSE_CAMERA__SOURCE"].removeprefix("synthetic:"))
        env["RFID_POSE_CAMERA__SOURCE"] = f"synthetic:{scene}"
        env["RFID_POSE_HTTP__HOST"] = "127.0.0.1"  # tests listen on loopback only
        env["RFID_POSE_PML__TTL_S"] = "0"  # every re-pose revalidates: the 304s must come from nginx
        serve = subprocess.Popen(
            [sys.executable, "-m", "app", "serve", "--port", "0"], cwd=tmp_path, env=env,
            stdout=subprocess.PIPE, stderr=serve_log, stdin=subprocess.DEVNULL, text=True,
        )
        assert serve.stdout is not None
        base = serve.stdout.readline().strip()
        assert base.startswith("http://127.0.0.1:"), (tmp_path / "serve.log").read_text()[-3000:]

        def posed() -> dict[str, Any] | None:
            r = httpx.get(f"{base}/pose/{EPC}", timeout=5)
            return r.json() if r.status_code == 200 and r.json()["status"] == "ok" else None

        pose = _until(posed, 60, "no pose: " + (tmp_path / "serve.log").read_text()[-3000:])
        # The scene's box: 152 x 102 x 76 mm (from the PML nginx served), side 1 up at (203, 152).
        assert pose["dims"] == {"length": 152.0, "width": 102.0, "height": 76.0}
        assert abs(pose["P"][0] - 203) < 2 and abs(pose["P"][1] - 152) < 2 and abs(pose["P"][2] - 38) < 1
        assert pose["side"] == 1
        ready = httpx.get(f"{base}/readyz", timeout=5)
        assert ready.status_code == 200, ready.text

        def revalidated() -> bool:
            log = nginx["log"].read_text()
            return f"GET /{EPC}.xml HTTP/1.1\" 200" in log and f"GET /{EPC}.xml HTTP/1.1\" 304" in log

        _until(revalidated, 30, "nginx never answered the service's revalidation with a 304")
        # The image's HEALTHCHECK against this service: healthy.
        (health,) = parse_dockerfile()[1][-1].all("HEALTHCHECK")
        cmd = health.exec_form()
        assert cmd is not None
        port = base.rsplit(":", 1)[1]
        check = subprocess.run([sys.executable, *cmd[1:]], env={**env, "RFID_POSE_HTTP__PORT": port},
                               capture_output=True, timeout=30)
        assert check.returncode == 0, check.stderr
    finally:
        if serve is not None:
            _stop(serve)
        _stop(sim)
        logs.close()
