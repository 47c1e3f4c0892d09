"""The store server (`create_store_app`, `rfid-pose pml-store`) and the demo's `pml_store/` directory."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from pml_servers import StoreServer

from app.epc import epc_to_urn, normalize_epc
from app.pml import PmlClient, format_pml
from app.pml.store_server import create_store_app, http_date, load_directory
from app.units import convert_length

pytestmark = pytest.mark.timeout(30)

REPO = Path(__file__).resolve().parents[1]
PML_STORE = REPO / "pml_store"
EPC = "3034257BF7194E4000003039"


@pytest.fixture
def store(tmp_path: Path) -> Iterator[StoreServer]:
    with StoreServer(tmp_path) as server:
        yield server


# ------------------------------------------------------------------------------------------ server


def test_serves_documents_with_validators(store: StoreServer) -> None:
    path = store.write(EPC)
    r = httpx.get(f"{store.url}/{EPC}.xml")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("application/xml")
    assert r.content == path.read_bytes()
    assert r.headers["etag"].startswith('"') and r.headers["etag"].endswith('"')
    assert r.headers["last-modified"] == http_date(path.stat().st_mtime)
    # Lower-case hex in the URL finds the same (upper-case) file.
    assert httpx.get(f"{store.url}/{EPC.lower()}.xml").content == r.content


def test_304_on_if_none_match(store: StoreServer) -> None:
    store.write(EPC)
    etag = httpx.get(f"{store.url}/{EPC}.xml").headers["etag"]
    for header in (etag, f"W/{etag}", f'"other", {etag}', "*"):
        r = httpx.get(f"{store.url}/{EPC}.xml", headers={"If-None-Match": header})
        assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == etag
    r = httpx.get(f"{store.url}/{EPC}.xml", headers={"If-None-Match": '"stale"'})
    assert r.status_code == 200
    assert store.not_modified(EPC) == 4 and store.served(EPC) == 2


def test_304_on_if_modified_since(store: StoreServer) -> None:
    path = store.write(EPC)
    mtime = path.stat().st_mtime
    url = f"{store.url}/{EPC}.xml"
    assert httpx.get(url, headers={"If-Modified-Since": http_date(mtime)}).status_code == 304
    assert httpx.get(url, headers={"If-Modified-Since": http_date(mtime + 60)}).status_code == 304
    assert httpx.get(url, headers={"If-Modified-Since": http_date(mtime - 60)}).status_code == 200
    assert httpx.get(url, headers={"If-Modified-Since": "not a date"}).status_code == 200
    # If-None-Match wins over If-Modified-Since (RFC 9110 §13.2.2).
    headers = {"If-None-Match": '"stale"', "If-Modified-Since": http_date(mtime + 60)}
    assert httpx.get(url, headers=headers).status_code == 200


def test_changed_file_gets_a_new_etag(store: StoreServer) -> None:
    store.write(EPC, dims=(3, 2, 1))
    first = httpx.get(f"{store.url}/{EPC}.xml").headers["etag"]
    store.write(EPC, dims=(4, 2, 1))
    r = httpx.get(f"{store.url}/{EPC}.xml", headers={"If-None-Match": first})
    assert r.status_code == 200 and r.headers["etag"] != first


def test_head(store: StoreServer) -> None:
    store.write(EPC)
    r = httpx.head(f"{store.url}/{EPC}.xml")
    assert r.status_code == 200 and r.content == b"" and "etag" in r.headers


def _problem(r: httpx.Response, status: int) -> dict[str, object]:
    assert r.status_code == status
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert set(body) >= {"type", "title", "status", "detail"} and body["status"] == status
    return dict(body)


def test_unknown_epc_is_a_404_problem(store: StoreServer) -> None:
    body = _problem(httpx.get(f"{store.url}/{EPC}.xml"), 404)
    assert body["detail"] == f"no PML document for EPC {EPC}"


@pytest.mark.parametrize(
    "path",
    [
        "/",
        "/pyproject.toml",
        "/../../etc/passwd",
        "/..%2F..%2Fetc%2Fpasswd",
        "/%2e%2e/%2e%2e/etc/passwd",
        f"/{EPC}.xml/../../secret",
        f"/{EPC}.XML",
        f"/{EPC}.xml.bak",
        "/3034257BF7194E400000303.xml",
        "/secret.xml",
    ],
)
def test_anything_else_is_refused(store: StoreServer, path: str) -> None:
    (store.directory / "secret.xml").write_text("<secret/>")
    (store.directory.parent / "secret").write_text("secret")
    with httpx.Client() as client:
        r = client.send(client.build_request("GET", store.url + path))
    assert r.status_code in (400, 404)
    assert b"secret" not in r.content and b"root:" not in r.content


def test_symlink_out_of_the_directory_is_refused(
    store: StoreServer, tmp_path_factory: pytest.TempPathFactory
) -> None:
    outside = tmp_path_factory.mktemp("outside") / "doc.xml"
    outside.write_bytes(format_pml(EPC, 3, 2, 1))
    (store.directory / f"{EPC}.xml").symlink_to(outside)
    _problem(httpx.get(f"{store.url}/{EPC}.xml"), 404)


def test_other_methods_are_a_405_problem(store: StoreServer) -> None:
    store.write(EPC)
    _problem(httpx.post(f"{store.url}/{EPC}.xml", content=b"x"), 405)
    _problem(httpx.delete(f"{store.url}/{EPC}.xml"), 405)


def test_healthz(store: StoreServer) -> None:
    store.write(EPC)
    body = httpx.get(f"{store.url}/healthz").json()
    assert body["status"] == "ok" and body["documents"] == 1


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        create_store_app(tmp_path / "nowhere")


# --------------------------------------------------------------------------------- demo documents


def test_demo_store_documents() -> None:
    objects = load_directory(PML_STORE)  # parses every file, checks it names its own EPC
    assert len(objects) >= 6
    thesis = objects["354A57182C246FFFFFFFFFFF"]
    assert thesis.unit == "in" and (thesis.dims.length, thesis.dims.width, thesis.dims.height) == (10, 5, 2)
    sizes_mm = {
        epc: [convert_length(v, o.unit, "mm") for v in (o.dims.length, o.dims.width, o.dims.height)]
        for epc, o in objects.items()
    }
    demo = {epc: s for epc, s in sizes_mm.items() if epc != "354A57182C246FFFFFFFFFFF"}
    assert len(demo) >= 6
    assert all(40 <= v <= 153 for s in demo.values() for v in s)
    # Told apart by size, except one SKU of three equal cartons (the shelf policy's equal boxes).
    same_sku = {"3034257BF7194E400000303A", "3034257BF7194E400000303B", "3034257BF7194E400000303C"}
    assert len({tuple(s) for s in demo.values()}) == len(demo) - 2
    assert len({tuple(demo[e]) for e in same_sku}) == 1
    decodable = [epc for epc in objects if epc_to_urn(epc)]
    assert "3034257BF7194E4000003039" in decodable and len(decodable) >= 4
    for path in PML_STORE.glob("*.xml"):
        assert path.stem == normalize_epc(path.stem)  # named in canonical form


def test_boxes_json_agrees_with_the_documents() -> None:
    boxes = json.loads((PML_STORE / "boxes.json").read_text())
    objects = load_directory(PML_STORE)
    assert {b["epc"] for b in boxes} == set(objects)
    for box in boxes:
        assert set(box) == {"epc", "length", "width", "height", "unit", "name"}
        o = objects[box["epc"]]
        for key in ("length", "width", "height"):
            expected = convert_length(getattr(o.dims, key), o.unit, box["unit"])
            assert box[key] == pytest.approx(expected, rel=1e-9), (box["epc"], key)
        assert box["name"]


async def test_demo_store_over_http_with_the_client() -> None:
    with StoreServer(PML_STORE) as server:
        async with PmlClient(server.template, default_unit="mm") as client:
            for epc in load_directory(PML_STORE):
                assert (await client.get(epc)).object.epc == epc


# --------------------------------------------------------------------------------------------- CLI


def _start_cli(*args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "app", "pml-store", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_serves_on_a_free_port_and_stops_cleanly(sig: signal.Signals) -> None:
    proc = _start_cli("--dir", "pml_store", "--port", "0")
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:") and not url.endswith("/")
        # The socket listens before the URL is printed: the first request must connect.
        r = httpx.get(f"{url}/3034257BF7194E4000003039.xml", timeout=10)
        assert r.status_code == 200 and b"<PML>" in r.content
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert re.search(r"serving \d+ PML documents from .* at http://127.0.0.1:\d+/{epc}.xml", err), err


def test_cli_missing_directory_is_a_one_line_error(tmp_path: Path) -> None:
    proc = _start_cli("--dir", str(tmp_path / "nowhere"), "--port", "0")
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 2
    assert out == ""
    assert err.strip().splitlines()[-1].startswith("rfid-pose pml-store: error: PML directory")
    assert "Traceback" not in err


def test_cli_port_in_use_is_a_one_line_error(store: StoreServer) -> None:
    proc = _start_cli("--dir", "pml_store", "--port", str(store.port))
    out, err = proc.communicate(timeout=20)
    assert out == ""
    assert proc.returncode == 2 and "cannot listen on 127.0.0.1" in err and "Traceback" not in err
