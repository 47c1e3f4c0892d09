"""The OpenAPI document is true: schemathesis (`--checks all`) against the real service, bounded.

Real processes: the PML store, the reader simulator on a pseudo-terminal and `rfid-pose serve` with
a token, so /readyz can be 200 and every route answers as in production. The run is bounded in
examples per operation and in time (this is CI's guard; a longer run by hand is in the README).
The documented exceptions (what JSON Schema cannot say about an upload's bytes) are in
`schemathesis.toml` at the repository root, which this run uses.

Also here: /docs and /redoc load nothing from another host (they work offline)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import httpx
import pytest
from service_doubles import PML_STORE, REPO

pytestmark = [pytest.mark.timeout(400), pytest.mark.slow]

TOKEN = "schemathesis-token-123"
MAX_EXAMPLES = int(os.environ.get("SCHEMATHESIS_MAX_EXAMPLES", "5"))
MAX_TIME_S = int(os.environ.get("SCHEMATHESIS_MAX_TIME_S", "60"))
SEED = os.environ.get("SCHEMATHESIS_SEED", "20261216")


def _start(*args: str, env: dict[str, str] | None = None, stdin: bool = False) -> subprocess.Popen[str]:
    base = {k: v for k, v in os.environ.items() if not k.upper().startswith("RFID_POSE_")}
    base.update(env or {})
    return subprocess.Popen(
        [sys.executable, "-m", "app", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        env=base,
        text=True,
    )


def _first_line(proc: subprocess.Popen[str]) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line:
        proc.kill()
        raise AssertionError(proc.communicate()[1][-3000:])
    return line


@pytest.fixture(scope="module")
def service():
    procs: list[subprocess.Popen[str]] = []
    try:
        store = _start("pml-store", "--dir", str(PML_STORE), "--port", "0")
        procs.append(store)
        store_url = _first_line(store)
        sim = _start("reader-sim", "--protocol", "r2000", "--pty", "--seed", "1", stdin=True)
        procs.append(sim)
        pty = _first_line(sim)
        serve = _start(
            "serve",
            "--port",
            "0",
            env={
                "RFID_POSE_READER__URL": pty,
                "RFID_POSE_PML__URL_TEMPLATE": store_url + "/{epc}.xml",
                "RFID_POSE_API_TOKEN": TOKEN,
                "RFID_POSE_HTTP__DETECT_TIMEOUT_S": "10",
                "RFID_POSE_POSE__FRESH_TIMEOUT_S": "0.5",  # ?fresh=true on a box nobody can pose: 504 soon
            },
        )
        procs.append(serve)
        url = _first_line(serve)
        auth = {"Authorization": f"Bearer {TOKEN}"}
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/readyz", headers=auth, timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the service never became ready"
            time.sleep(0.1)
        yield url
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()


def test_schemathesis_checks_all_pass(service: str, tmp_path) -> None:
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "schemathesis.cli",
            "--config-file",
            str(REPO / "schemathesis.toml"),
            "run",
            f"{service}/openapi.json",
            "--checks",
            "all",
            "-H",
            f"Authorization: Bearer {TOKEN}",
            "--max-examples",
            str(MAX_EXAMPLES),
            "--max-time",
            str(MAX_TIME_S),
            "--seed",
            SEED,
            "--request-timeout",
            "30",
            "--generation-database",
            "none",
            "--no-color",
        ],
        capture_output=True,
        text=True,
        timeout=MAX_TIME_S + 120,
        cwd=tmp_path,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-6000:]
    assert re.search(r"Tested:\s+9", out), out[-3000:]  # every operation was exercised
    assert TOKEN not in out  # schemathesis filters it; so does the service's log


def test_docs_and_redoc_load_nothing_from_another_host(service: str) -> None:
    auth = {"Authorization": f"Bearer {TOKEN}"}
    for page in ("/docs", "/redoc"):
        r = httpx.get(service + page, headers=auth)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']|url:\s*['"]([^'"]+)['"]""", r.text)
        urls = [a or b for a, b in refs]
        assert urls, r.text
        assert not [u for u in urls if re.match(r"(?i)(https?:)?//", u)], urls
        assert not re.search(r"(?i)https?://(?!127\.0\.0\.1)[\w.-]+\.(com|net|org|io)/", r.text), page
        for u in urls:
            if u.startswith("/docs-static/"):
                asset = httpx.get(service + u)  # no token: code, no data
                assert asset.status_code == 200 and len(asset.content) > 1000, u
    assert httpx.get(service + "/docs").status_code == 401  # the page itself needs the token
