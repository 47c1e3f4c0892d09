"""The fuzz harnesses (fuzz/): every seed and regression input replayed in-process, then a bounded
coverage-guided run of each under atheris (a few seconds, fresh corpus copy), failing on any crash.

Long campaigns: fuzz/README.md.
"""

from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FUZZ = REPO / "fuzz"
HARNESSES = {"r2000": "fuzz_r2000", "bri": "fuzz_bri", "pml": "fuzz_pml", "image": "fuzz_image_header"}


def _harness(module: str):
    sys.path.insert(0, str(FUZZ))
    try:
        return importlib.import_module(module)
    finally:
        sys.path.remove(str(FUZZ))


@pytest.mark.parametrize("corpus", sorted(HARNESSES))
def test_seed_and_regression_inputs_replay_cleanly(corpus: str) -> None:
    harness = _harness(HARNESSES[corpus])
    files = sorted((FUZZ / "corpus" / corpus).iterdir()) + sorted((FUZZ / "regressions" / corpus).glob("*"))
    assert len(files) >= 3
    for f in files:
        harness.test_one_input(f.read_bytes())


@pytest.mark.timeout(120)
@pytest.mark.parametrize("corpus", sorted(HARNESSES))
def test_bounded_fuzz_run_finds_no_crash(corpus: str, tmp_path: Path) -> None:
    pytest.importorskip("atheris")
    work = tmp_path / "corpus"
    shutil.copytree(FUZZ / "corpus" / corpus, work)
    proc = subprocess.run(
        [sys.executable, str(FUZZ / f"{HARNESSES[corpus]}.py"), "-runs=20000", "-max_total_time=8",
         "-timeout=60", "-rss_limit_mb=2048", f"-artifact_prefix={tmp_path}/", str(work)],
        cwd=tmp_path, capture_output=True, text=True, timeout=100,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "Done" in proc.stderr and not list(tmp_path.glob("crash-*"))
