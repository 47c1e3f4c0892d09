"""The dashboard on the shelf demo, in a real headless Chromium: `rfid-pose demo` with its whole
pml_store (the shelf choreography: cartons of one SKU, a stack, three antennas with zones).

Checked: the zones of the settings are drawn; while two boxes of one size are ambiguous, their
candidates are drawn dashed and numbered (?1, ?2) and the table names them; labels never overlap, also
with many boxes; a box on a stack says so, with its height; departed boxes fade out of the top view
but stay in the table, and the toggle shows them again. The README's screenshot
(docs/img/dashboard.png) is taken here, at the ambiguous moment, when asked
(RFID_POSE_UPDATE_SCREENSHOT=1) or missing; never in a CI clone.

Chromium is Debian's, driven by Playwright (see tests/test_dashboard_browser.py for the skip rule).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from service_doubles import REPO
from test_dashboard_browser import CHROMIUM, CHROMIUM_ARGS, CI, TABLE_JS, _browser_or_skip, _until

TOKEN = "dashboard-shelf-token-0123"
SCREENSHOT = REPO / "docs" / "img" / "dashboard.png"

LABELS_JS = """() => [...document.querySelectorAll('#layer-labels g.label')].map((g) => {
  const texts = [...g.querySelectorAll('text')];
  if (!texts.length) return {epc: g.dataset.epc, hidden: true};
  const rs = texts.map((t) => t.getBoundingClientRect());
  const x0 = Math.min(...rs.map((r) => r.left)), y0 = Math.min(...rs.map((r) => r.top));
  const x1 = Math.max(...rs.map((r) => r.right)), y1 = Math.max(...rs.map((r) => r.bottom));
  return {epc: g.dataset.epc, hidden: false, box: [x0, y0, x1, y1], text: g.textContent};
})"""

CANDIDATES_JS = """() => [...document.querySelectorAll('#layer-candidates g.candidate')].map((g) => ({
  name: g.dataset.name, epcs: g.dataset.epcs.split(','), px: Number(g.dataset.px),
  py: Number(g.dataset.py), dash: getComputedStyle(g.querySelector('polygon')).strokeDasharray,
  text: g.querySelector('text').textContent}))"""


def _overlaps(labels: list[dict[str, Any]]) -> list[tuple[str, str]]:
    shown = [lab for lab in labels if not lab["hidden"]]
    bad = []
    for i, a in enumerate(shown):
        for b in shown[i + 1 :]:
            ax0, ay0, ax1, ay1 = a["box"]
            bx0, by0, bx1, by1 = b["box"]
            if ax0 < bx1 - 0.5 and bx0 < ax1 - 0.5 and ay0 < by1 - 0.5 and by0 < ay1 - 0.5:
                bad.append((a["epc"], b["epc"]))
    return bad


@pytest.fixture(scope="module")
def shelf_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    sync_playwright = _browser_or_skip()
    tmp = tmp_path_factory.mktemp("dashboard-shelf")
    log_path = tmp / "demo.log"
    log = log_path.open("w")
    env = {**os.environ, "RFID_POSE_API_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "demo", "--port", "0", "--step", "2.5"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=log,
        stdin=subprocess.DEVNULL,
        env=env,
        text=True,
    )
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        if not url.startswith("http://127.0.0.1:"):
            proc.kill()
            raise AssertionError(f"demo did not print its URL ({url!r}): {log_path.read_text()[-3000:]}")
        http = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30)

        def ready() -> bool:
            with contextlib.suppress(httpx.HTTPError):
                return http.get("/readyz").status_code == 200
            return False

        _until(ready, 60, "the demo never became ready")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                yield {"url": url, "http": http, "browser": browser, "tmp": tmp, "log": log_path}
            finally:
                browser.close()
        http.close()
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()
        log.close()


# Above the sum of the waits below (150 s + 150 s + the page's): on a quiet machine the test takes
# about 30 s; at load average 15 (other jobs on the 2 cores) it took over 300 s, and a timeout below
# the waits' sum ended it with a stack dump instead of the message of the step that was late.
@pytest.mark.timeout(420)
def test_shelf_dashboard_candidates_zones_labels_departed(shelf_demo: dict[str, Any]) -> None:
    http: httpx.Client = shelf_demo["http"]
    context = shelf_demo["browser"].new_context(viewport={"width": 1400, "height": 1100})
    page = context.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    try:
        page.goto(f"{shelf_demo['url']}/#token={TOKEN}")
        page.wait_for_selector("body[data-ws='open']", timeout=60_000)

        # The zones of the settings (antenna 1 left half, 2 right half; 3 has none: the shelf).
        page.wait_for_selector("#layer-zones g.zone[data-antenna='2']", timeout=30_000)
        zones = page.evaluate(
            "() => [...document.querySelectorAll('#layer-zones g.zone')].map((g) => [g.dataset.antenna,"
            " g.textContent])"
        )
        assert ["1", "antenna 1 zone (settings)"] in zones and ["2", "antenna 2 zone (settings)"] in zones

        # Two boxes of one SKU arrive together on the door antenna: both ambiguous, their two candidate
        # patterns drawn dashed and numbered, the table saying which numbers each may be.
        def ambiguous_pair() -> list[dict[str, Any]] | None:
            cands = page.evaluate(CANDIDATES_JS)
            rows = [r for r in page.evaluate(TABLE_JS) if r["status"] == "ambiguous" and r["present"]]
            return cands if len(cands) >= 2 and len(rows) >= 2 else None

        cands = _until(ambiguous_pair, 150, "the shelf demo never showed two ambiguous boxes")
        assert sorted(c["name"] for c in cands)[:2] == ["?1", "?2"]
        assert all(c["text"] == c["name"] and c["dash"] not in ("", "none") for c in cands)
        assert all(len(c["epcs"]) >= 2 for c in cands)  # each pattern may be either box
        rest = {p["epc"]: p for p in http.get("/poses").json()}
        for c in cands:
            for epc in c["epcs"]:
                assert rest[epc]["status"] == "ambiguous"
                assert any(
                    abs(k["P"][0] - c["px"]) < 1 and abs(k["P"][1] - c["py"]) < 1
                    for k in rest[epc]["candidates"]
                )
        notes = page.evaluate(
            "() => [...document.querySelectorAll('#poses tbody tr span.candidates')]"
            ".map((s) => s.textContent)"
        )
        assert any("?1" in n and "?2" in n for n in notes), notes
        assert not _overlaps(page.evaluate(LABELS_JS))

        shot = shelf_demo["tmp"] / "dashboard.png"
        page.screenshot(path=str(shot), full_page=True)
        if not CI and (os.environ.get("RFID_POSE_UPDATE_SCREENSHOT") == "1" or not SCREENSHOT.exists()):
            SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, SCREENSHOT)

        # Many boxes at once (20 made-up ones packed on the shelf, one of them on a stack): no label
        # is drawn over another; the stacked one says so, with the height of its top.
        page.evaluate(
            """() => {
              const now = new Date().toISOString();
              for (let i = 0; i < 20; i++) {
                const x = 30 + (i % 5) * 80, y = 30 + Math.floor(i / 5) * 70, stack = i === 7 ? 60 : 0;
                window.rfidPose.accept({epc: `3500000099000000000000${String(i).padStart(2, '0')}`,
                  status: 'ok', present: true, P: [x, y, stack + 20], side: 1, phi_deg: 10 * i,
                  R: [[0, -Math.sin(i / 2), Math.cos(i / 2)], [0, Math.cos(i / 2), Math.sin(i / 2)],
                      [1, 0, 0]],
                  dims: {length: 60, width: 45, height: 40}, units: 'mm', captured_at: now, frame: 1,
                  antenna: 3, urn: null, detail: null, candidates: null});
              }
              window.rfidPose.render();
            }"""
        )
        page.wait_for_timeout(300)
        labels = page.evaluate(LABELS_JS)
        assert len(labels) >= 20 and not _overlaps(labels), _overlaps(labels)
        stacked = [lab for lab in labels if lab["epc"].endswith("07") and not lab["hidden"]]
        assert stacked and "on a stack" in stacked[0]["text"] and "top Z 100.0 mm" in stacked[0]["text"]
        assert page.evaluate(
            "() => document.querySelector(\"#layer-boxes g.box[data-epc$='07']\")"
            ".classList.contains('stacked')"
        )

        # Departed boxes fade out of the view after a while, stay in the table, and the toggle shows them.
        def departed_row() -> str | None:  # one that was drawn: it had a pose (not only ambiguous)
            rows = [r["epc"] for r in page.evaluate(TABLE_JS) if not r["present"]]
            drawn = page.evaluate("(es) => es.filter((e) => window.rfidPose.state.lastGeometry.has(e))", rows)
            return drawn[0] if drawn else None

        gone = _until(departed_row, 150, "no box departed in the shelf demo")
        page.evaluate(  # as if they had left two minutes ago
            "() => { const s = window.rfidPose.state;"
            " for (const [k, v] of s.departedAt) s.departedAt.set(k, v - 120000); window.rfidPose.render(); }"
        )
        page.wait_for_timeout(300)
        in_view = (
            "(e) => [...document.querySelectorAll('#layer-boxes g.box')].some((g) => g.dataset.epc === e)"
        )
        assert not page.evaluate(in_view, gone)
        assert any(r["epc"] == gone for r in page.evaluate(TABLE_JS))
        page.check("#show-departed")
        page.wait_for_timeout(300)
        assert page.evaluate(in_view, gone)
        opacity = page.evaluate(
            "(e) => Number([...document.querySelectorAll('#layer-boxes g.box')]"
            ".find((g) => g.dataset.epc === e).getAttribute('opacity'))",
            gone,
        )
        assert 0 < opacity < 1
        assert not problems, problems
    finally:
        context.close()
