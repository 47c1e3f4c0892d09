"""A short soak (benchmarks/soak.py, about 1.5 minutes): the real service, reader simulator and
faulty PML store under every scheduled fault, websocket clients, REST load and hostile uploads.

Checked here: counts and bounds only, never times (the long run's figures are in the README): every
fault kind was injected, nothing was left pending, every arrival got a status, no 5xx but the
documented 503s, each hostile upload got its 4xx, open files / threads / tasks / websocket clients
stayed within bounds after warm-up, posing happened, shutdown was clean, the plot was drawn.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def test_short_soak_keeps_counts_bounded_and_loses_nothing(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    pytest.importorskip("websockets")
    out, png = tmp_path / "soak.json", tmp_path / "soak.png"
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "soak.py"), "--minutes", "1.2", "--fault-every", "7",
         "--settle", "6", "--json", str(out), "--plot", str(png), "--quiet"],
        cwd=REPO, capture_output=True, text=True, timeout=220,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert set(r["faults"]) == {"reader_unplug", "pml_5xx", "camera_drop", "reader_noise", "pml_stall",
                                "noise_frames"}
    assert r["shutdown"]["exit_code"] == 0
    assert r["pending_at_end"] == [] and r["arrivals_without_status"] == 0
    assert r["arrivals_counted_by_service"] >= 3 and r["poses_ok"] > 0
    assert r["service_5xx"] == 0 and r["upload_5xx"] == 0
    uploads = r["uploads"]
    for kind, status in (("garbage", 415), ("truncated_png", 422), ("lying_png_header", 413),
                         ("jpeg_marker_walk", 422), ("over_size", 413), ("missing_fields", 422),
                         ("bad_dims", 422), ("valid", 200)):
        got = {k.split()[-1] for k in uploads if k.split()[0] == kind}
        assert got == {str(status)}, (kind, uploads)
    span = r["steady_min_max"]
    assert span["fds"][1] - span["fds"][0] <= 10, span
    assert span["threads"][1] <= 16, span
    assert span["tasks"][1] - span["tasks"][0] <= 25, span
    assert span["ws_clients"][1] <= 5, span  # 1 fast, 3 slow, 1 that comes and goes
    assert png.stat().st_size > 10_000
