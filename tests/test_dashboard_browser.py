"""The dashboard (`/`, `/static/*`, `/dashboard/scene`, `/frame.jpg`), tested in a real headless Chromium.

The browser tests start `rfid-pose demo` (simulated reader on a pty, PML store over HTTP, synthetic
camera, the moving shelf) with the API token set, and open the page through a small TCP proxy of our
own, so that the websocket can be dropped the way a network drops it (connections reset, new ones
refused for a while) rather than by asking the page to close it. Chromium is Debian's, driven by
Playwright's Python package through `executable_path` (nothing is downloaded); `.ci/run` installs
both. Locally, without them, the browser tests are skipped with the reason; under CI they must run.

The demo is given its own PML directory with two small cartons only, so that every episode of its
choreography has boxes that pose (the thesis' 10 x 5 x 2 in box is larger than half the simulated
shelf and rarely shows its pattern whole).

The route tests come first and need no browser: they drive the same routes in process (and run before
the module's browser fixture starts Playwright's own event loop).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from service_doubles import (
    CARTON_EPC,
    PML_STORE,
    REPO,
    build_test_app,
    catalogue,
    running,
    service_settings,
    wait_for,
)

from app.pose.dims import Dims
from app.pose.pattern import face_size

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TOKEN = "dashboard-test-token-0123"
DEMO_BOXES = ("3034257BF7194E4000003039", "3034257BF7194E400000303A")
CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def _browser_or_skip() -> Any:
    """Playwright's sync API, or a skip (locally) / a failure (CI) saying what is missing."""
    missing = []
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing.append("the Python package playwright (pip install playwright)")
        sync_playwright = None
    if not os.access(CHROMIUM, os.X_OK):
        missing.append(f"Debian's chromium at {CHROMIUM} (apt-get install chromium)")
    if missing:
        why = "browser test needs " + " and ".join(missing)
        if CI:
            pytest.fail(why + "; .ci/run should have installed it")
        pytest.skip(why)
    return sync_playwright


# -- a TCP proxy that can drop every connection ---------------------------------------------------------


class DroppingProxy:
    """Forwards 127.0.0.1:<port> to the demo. `drop()` resets every open connection and refuses new ones
    (accepted, then reset) until `restore()`: what a page sees when the network goes away and comes back."""

    def __init__(self, target_port: int) -> None:
        self.target = ("127.0.0.1", target_port)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.refusing = False
        self.closed = False
        self.lock = threading.Lock()
        self.conns: set[socket.socket] = set()
        self.dropped = 0
        threading.Thread(target=self._accept, daemon=True, name="proxy accept").start()

    @staticmethod
    def _reset(sock: socket.socket) -> None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_RDWR)  # wakes the pump blocked in recv()
        with contextlib.suppress(OSError):
            sock.close()

    def _accept(self) -> None:
        while not self.closed:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            if self.refusing:
                self._reset(client)
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=10)
                upstream.settimeout(None)
            except OSError:
                self._reset(client)
                continue
            with self.lock:
                self.conns.update((client, upstream))
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True, name="proxy pump").start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                dst.shutdown(socket.SHUT_WR)
            with self.lock:
                self.conns.discard(src)

    def drop(self) -> None:
        self.refusing = True
        with self.lock:
            conns, self.conns = list(self.conns), set()
        self.dropped += len(conns)
        for sock in conns:
            self._reset(sock)

    def restore(self) -> None:
        self.refusing = False

    def close(self) -> None:
        self.closed = True
        self.drop()
        self.listener.close()


# -- the demo -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """`rfid-pose demo --port 0` with the API token set, and a proxy in front of it."""
    sync_playwright = _browser_or_skip()
    tmp = tmp_path_factory.mktemp("dashboard")
    pml = tmp / "pml"
    pml.mkdir()
    boxes = [b for b in json.loads((PML_STORE / "boxes.json").read_text()) if b["epc"] in DEMO_BOXES]
    (pml / "boxes.json").write_text(json.dumps(boxes))
    for epc in DEMO_BOXES:
        shutil.copy(PML_STORE / f"{epc}.xml", pml / f"{epc}.xml")
    log_path = tmp / "demo.log"
    log = log_path.open("w")
    env = {**os.environ, "RFID_POSE_API_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "demo", "--port", "0", "--pml-dir", str(pml), "--seed", "5",
         "--step", "3"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, env=env, text=True,
    )
    proxy = None
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        if not url.startswith("http://127.0.0.1:"):
            proc.kill()
            raise AssertionError(f"demo did not print its URL ({url!r}): {log_path.read_text()[-3000:]}")
        proxy = DroppingProxy(int(url.rsplit(":", 1)[1]))
        http = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)

        def ready() -> bool:
            with contextlib.suppress(httpx.HTTPError):
                return http.get("/readyz").status_code == 200
            return False

        _until(ready, 60, "the demo never became ready")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                yield {"url": url, "proxy": proxy, "http": http, "browser": browser, "tmp": tmp}
            finally:
                browser.close()
        http.close()
    finally:
        if proxy is not None:
            proxy.close()
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()
        log.close()


def _until(predicate: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.2) -> Any:
    """The first truthy value of `predicate()`; the timeout is a guard against hangs, not a speed test."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(interval_s)
    raise AssertionError(f"{what} (last value: {last!r})")


BOX_JS = """(epc) => {
  const svg = document.getElementById('topview');
  const boxes = [...document.querySelectorAll('#layer-boxes g.box')];
  const g = epc ? boxes.find((b) => b.dataset.epc === epc)
                : boxes.find((b) => b.classList.contains('present'));
  if (!g) return null;
  const m = svg.getScreenCTM();
  const at = new DOMPoint(Number(g.dataset.px), -Number(g.dataset.py)).matrixTransform(m);
  const poly = g.querySelector('polygon.footprint');
  const r = poly.getBoundingClientRect();
  const pts = poly.getAttribute('points').trim().split(/\\s+/).map((p) => p.split(',').map(Number));
  const label = [...document.querySelectorAll('#layer-labels g.label')]
    .find((l) => l.dataset.epc === g.dataset.epc);
  return {epc: g.dataset.epc, cls: g.getAttribute('class'),
          px: Number(g.dataset.px), py: Number(g.dataset.py),
          frame: g.dataset.frame, expected: [at.x, at.y], centre: [r.x + r.width / 2, r.y + r.height / 2],
          points: pts.map(([x, y]) => [x, -y]), text: (label ? label.textContent : '')};
}"""

BOUNDS_JS = """(epc) => {
  const g = [...document.querySelectorAll('#layer-boxes g.box')].find((b) => b.dataset.epc === epc);
  const c = g && g.querySelector('circle.xy95');
  const w = g && g.querySelector('path.angle95');
  if (!c) return null;
  return {r: Number(c.getAttribute('r')), cx: Number(c.getAttribute('cx')),
          cy: Number(c.getAttribute('cy')), xy95: Number(c.dataset.xy95),
          wedge: w ? Number(w.dataset.angle95) : null};
}"""

TABLE_JS = """() => [...document.querySelectorAll('#poses tbody tr')].map((tr) => ({
  epc: tr.dataset.epc, status: tr.dataset.status, present: tr.dataset.present === 'true',
  side: tr.querySelector('td.side').textContent, pos: tr.querySelector('td.pos').textContent,
  age: tr.querySelector('td.age').textContent}))"""


def _polygon_area_and_angle(points: list[list[float]]) -> tuple[float, float]:
    """Shoelace area, and the direction of the longest edge in degrees mod 180."""
    area = 0.0
    longest = (0.0, 0.0)
    for (x0, y0), (x1, y1) in zip(points, points[1:] + points[:1], strict=True):
        area += x0 * y1 - x1 * y0
        length = math.hypot(x1 - x0, y1 - y0)
        if length > longest[0]:
            longest = (length, math.degrees(math.atan2(y1 - y0, x1 - x0)) % 180)
    return abs(area) / 2, longest[1]


def _table_matches(page: Any, http: httpx.Client) -> str | None:
    """None when the page's table says what `GET /poses` says, else what differs."""
    rows = {r["epc"]: r for r in page.evaluate(TABLE_JS)}
    poses = {p["epc"]: p for p in http.get("/poses").json()}
    if set(rows) != set(poses):
        return f"EPCs differ: page {sorted(rows)}, REST {sorted(poses)}"
    for epc, pose in poses.items():
        row = rows[epc]
        if row["status"] != pose["status"] or row["present"] != pose["present"]:
            return f"{epc}: page {row['status']}/{row['present']}, REST {pose['status']}/{pose['present']}"
        if row["side"] != (str(pose["side"]) if pose["side"] is not None else "—"):
            return f"{epc}: side {row['side']} vs {pose['side']}"
        if pose["P"] is None:
            if row["pos"] != "—":
                return f"{epc}: page shows P {row['pos']} for a pose without one"
            continue
        shown = [float(v.strip(",")) for v in row["pos"].replace(pose["units"], "").split()]
        if len(shown) != 3 or any(abs(a - b) > 0.051 for a, b in zip(shown, pose["P"], strict=True)):
            return f"{epc}: P {row['pos']} vs {pose['P']}"
        if not row["age"] or row["age"] == "—":
            return f"{epc}: no age shown"
    return None


# -- the routes, in process (no browser) ----------------------------------------------------------------


@pytest.mark.timeout(60)
async def test_page_is_open_but_data_routes_need_the_token() -> None:
    app, _, _ = build_test_app(service_settings(api_token=TOKEN))
    async with running(app) as client:
        r = await client.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert '<script type="module" src="/static/app.js">' in r.text
        for asset, kind in (("/static/app.js", "javascript"), ("/static/style.css", "text/css")):
            r = await client.get(asset)
            assert r.status_code == 200 and kind in r.headers["content-type"], asset
        for path in ("/frame.jpg", "/dashboard/scene"):
            assert (await client.get(path)).status_code == 401, path
        # The open prefix does not open anything else: a path that climbs out of /static is not /poses.
        r = await client.get("/static/%2e%2e/poses")
        assert r.status_code == 404
        assert (await client.get("/staticx")).status_code == 401


def test_page_loads_nothing_from_elsewhere() -> None:
    static = REPO / "app" / "static"
    for name in ("index.html", "app.js", "style.css"):
        text = (static / name).read_text()
        for needle in ("http://", "https://", "//cdn", "@import"):
            hits = [line for line in text.splitlines() if needle in line and "w3.org/2000/svg" not in line]
            assert not hits, (name, hits)


@pytest.mark.timeout(60)
async def test_scene_gives_the_field_of_view_and_the_antenna_zone() -> None:
    app, _, _ = build_test_app()
    async with running(app) as client:
        scene = (await client.get("/dashboard/scene")).json()
    assert scene["units"] == "mm" and scene["calibration_model"] == "pinhole"
    xs = [p[0] for p in scene["fov"]]
    ys = [p[1] for p in scene["fov"]]
    # The thesis bench: about 406 x 305 mm seen (1.02 x the shelf across), centred on the shelf.
    assert min(xs) < 0 < 406 < max(xs) and min(ys) < 0 < 305 < max(ys)
    assert (max(xs) - min(xs)) == pytest.approx(406 * 1.02, rel=0.02)
    (zone,) = scene["antenna_zones"]
    assert zone["antenna"] == 1 and zone["source"] == "simulated shelf" and not zone["assumed"]
    assert zone["polygon"] == [[0.0, 0.0], [406.0, 0.0], [406.0, 305.0], [0.0, 305.0]]


@pytest.mark.timeout(60)
async def test_frame_jpg_is_the_posed_frame_with_its_detection_and_revalidates() -> None:
    import cv2
    import numpy as np

    app, poller, world = build_test_app()
    async with running(app) as client:
        r = await client.get("/frame.jpg")  # nothing posed yet: a frame taken for the request
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.headers["x-frame-origin"] == "dashboard" and r.headers["x-frame-detections"] == "0"
        world.put(catalogue()[CARTON_EPC])
        poller.push([CARTON_EPC])

        async def posed() -> Any:
            r = await client.get(f"/pose/{CARTON_EPC}")
            return r.json()["status"] == "ok" and r.json()

        pose = await wait_for(posed)
        r = await client.get("/frame.jpg")
        assert r.status_code == 200
        assert r.headers["x-frame-origin"] == "pose" and r.headers["x-frame-epc"] == CARTON_EPC
        assert r.headers["x-frame-detections"] == "1" and int(r.headers["x-frame-index"]) == pose["frame"]
        annotated = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        again = await client.get("/frame.jpg", headers={"If-None-Match": r.headers["etag"]})
        assert again.status_code == 304 and not again.content
        plain = await client.get("/frame.jpg", params={"annotate": "false"})
        assert plain.headers["etag"] != r.headers["etag"]
        raw = cv2.imdecode(np.frombuffer(plain.content, np.uint8), cv2.IMREAD_COLOR)
        assert annotated.shape == raw.shape == (480, 640, 3)
        # The overlay is drawn where the pattern is: green pattern outline around the image centre of P.
        x, y = (round(v) for v in pose["image_px"])
        window = annotated[max(0, y - 60) : y + 60, max(0, x - 120) : x + 120].astype(int)
        green = (window[..., 1] > 180) & (window[..., 0] < 120) & (window[..., 2] < 120)
        assert green.sum() > 50
        pw = raw[max(0, y - 60) : y + 60, max(0, x - 120) : x + 120].astype(int)
        assert ((pw[..., 1] > 180) & (pw[..., 0] < 120) & (pw[..., 2] < 120)).sum() == 0  # none in the plain
        bad = await client.get("/frame.jpg", params={"quality": "5"})
        assert bad.status_code == 422 and bad.headers["content-type"] == "application/problem+json"


# -- in Chromium -----------------------------------------------------------------------------------------


@pytest.mark.timeout(240)
def test_dashboard_in_chromium_follows_the_demo_and_survives_a_dropped_websocket(
    demo: dict[str, Any],
) -> None:
    http: httpx.Client = demo["http"]
    proxy: DroppingProxy = demo["proxy"]
    assert httpx.get(demo["url"] + "/poses").status_code == 401  # the token is really in force
    context = demo["browser"].new_context(viewport={"width": 1400, "height": 1050})
    page = context.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    try:
        page.goto(f"{proxy.url}/#token={TOKEN}")
        assert "#token" not in page.url  # taken out of the address bar once stored
        page.wait_for_selector("body[data-ws='open']", timeout=60_000)

        # A box appears where its pose says: the centre of its footprint on screen is P through the
        # view's transform, the footprint has the area of the face it rests on and is turned by R.
        def box_matches_rest() -> dict[str, Any] | None:
            # The box and its bounds in one look at the page (one JS task: one drawing of it), and
            # only when REST has the same frame's pose: a re-pose of a still box may give the same
            # P with other bounds, and the page may draw a newer frame between two looks.
            box = page.evaluate(f"(epc) => {{ const box = ({BOX_JS})(epc); return box && "
                                f"{{...box, bounds: ({BOUNDS_JS})(box.epc)}}; }}", None)
            if box is None:
                return None
            pose = http.get(f"/pose/{box['epc']}").json()
            if pose["status"] != "ok" or pose["P"] is None or str(pose["frame"]) != box["frame"]:
                return None  # the pose changed between the two looks; look again
            if abs(pose["P"][0] - box["px"]) > 1e-6 or abs(pose["P"][1] - box["py"]) > 1e-6:
                return None
            return {**box, "pose": pose}

        found = _until(box_matches_rest, 90, "no present box on the page matched GET /pose/{epc}")
        pose = found["pose"]
        assert math.dist(found["centre"], found["expected"]) < 1.5, found
        area, angle = _polygon_area_and_angle(found["points"])
        d = pose["dims"]
        long, short = face_size(Dims(d["length"], d["width"], d["height"]), pose["side"])
        assert area == pytest.approx(long * short, rel=0.01)
        phi = pose["phi_deg"] % 180
        assert min(abs(angle - phi), 180 - abs(angle - phi)) < 1.0, (angle, phi)
        assert "present" in found["cls"].split()
        assert found["epc"][:4] in found["text"] and f"side {pose['side']} up" in found["text"]
        if pose.get("urn"):
            assert pose["urn"] in found["text"]
        # The 95 % bounds: a circle of radius xy_95 about the centre, a wedge of angle_95_deg.
        bounds = found["bounds"]
        assert bounds is not None, "no xy_95 circle around the box's centre"
        unc = pose["uncertainty"]
        assert bounds["r"] == pytest.approx(unc["xy_95"]) and bounds["xy95"] == pytest.approx(unc["xy_95"])
        assert (bounds["cx"], -bounds["cy"]) == pytest.approx((pose["P"][0], pose["P"][1]))
        assert bounds["wedge"] == pytest.approx(unc["angle_95_deg"])

        # The table says what GET /poses says (looked at again while a change is in flight).
        _until(lambda: _table_matches(page, http) is None, 60, "table never matched GET /poses")

        # The annotated frame: a JPEG with the detection drawn, and the statuses.
        page.wait_for_function("Number(document.getElementById('frame').dataset.detections) >= 1",
                               timeout=60_000)
        page.wait_for_selector("#status-reader.ok", timeout=30_000)
        assert "ok" in page.inner_text("#status-camera")
        assert "R2000" in page.inner_text("#status-details").upper()

        # The README's picture is the shelf demo's (tests/test_dashboard_shelf.py); this one stays here.
        page.screenshot(path=str(demo["tmp"] / "dashboard.png"), full_page=True)

        # Drop the network: every connection reset, new ones refused for a few seconds.
        opens = int(page.evaluate("document.body.dataset.wsOpens"))
        proxy.drop()
        page.wait_for_function("document.body.dataset.ws !== 'open'", timeout=30_000)
        _until(lambda: "reconnecting" in page.inner_text("#conn"), 30, "the page did not say it reconnects")
        assert "websocket" in page.inner_text("#errors")  # shown, not silent
        time.sleep(2.5)  # a few refused attempts: the backoff runs
        assert page.evaluate("document.body.dataset.ws") != "open"
        proxy.restore()
        page.wait_for_function(
            f"document.body.dataset.ws === 'open' && Number(document.body.dataset.wsOpens) > {opens}",
            timeout=60_000,
        )
        _until(lambda: "websocket" not in page.inner_text("#errors"), 30, "the websocket error stayed up")
        # Changes after the reconnect reach the page: the shelf keeps moving, the table keeps up.
        before = {r["epc"]: (r["status"], r["pos"]) for r in page.evaluate(TABLE_JS)}
        _until(
            lambda: {r["epc"]: (r["status"], r["pos"]) for r in page.evaluate(TABLE_JS)} != before,
            60, "no pose change reached the page after the reconnect",
        )
        _until(lambda: _table_matches(page, http) is None, 60, "table never matched /poses after reconnect")
        assert not problems, problems
    finally:
        context.close()


@pytest.mark.timeout(120)
def test_dashboard_asks_for_the_token_and_works_once_given(demo: dict[str, Any]) -> None:
    context = demo["browser"].new_context()
    page = context.new_page()
    try:
        page.goto(demo["url"] + "/")  # no #token: the page must ask
        page.wait_for_selector("#token-dialog[open]", timeout=30_000)
        assert "401" in page.inner_text("#errors")
        page.fill("#token-input", TOKEN)
        page.click("#token-ok")
        page.wait_for_selector("body[data-ws='open']", timeout=60_000)
        _until(lambda: "auth" not in page.inner_text("#errors"), 30, "the auth error stayed up")
        assert page.evaluate("sessionStorage.getItem('rfid-pose-token')") == TOKEN
        page.reload()  # the tab keeps it
        page.wait_for_selector("body[data-ws='open']", timeout=60_000)
        assert not page.is_visible("#token-dialog")
    finally:
        context.close()
