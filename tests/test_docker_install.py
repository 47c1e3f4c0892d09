"""The Dockerfile's install steps replayed in a fresh virtualenv, then `rfid-pose serve --help` from it.

The build stage is read as data (tests/test_docker_files.py's parser): its COPY lines build a copy of
the build context (what the image would see, .dockerignore applied), its `python -m venv` line makes
the virtualenv (in a temporary directory instead of /opt/rfid-pose), its ENV lines are the
environment, and its `pip install` lines run as written, with `pip` the virtualenv's (the stage puts
the virtualenv first on PATH). Any other RUN line in the build stage fails the test: keep the
Dockerfile's install steps replayable. Installing from the package index takes a while: `slow`.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_docker_files import REPO, dockerignore_patterns, is_ignored, parse_dockerfile

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _copy_context(src: Path, dest: Path, patterns: list[str]) -> None:
    """`COPY src dest` as a builder does it: what .dockerignore excludes is not in the context."""
    if src.is_file():
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest)
        return
    for path in src.rglob("*"):
        rel = path.relative_to(REPO).as_posix()
        if path.is_dir() or is_ignored(rel, patterns):
            continue
        target = dest / path.relative_to(src)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, target)


def test_install_steps_replayed_in_a_fresh_virtualenv(tmp_path: Path) -> None:
    _, stages = parse_dockerfile()
    build = next(s for s in stages if s.name == "build")
    final = stages[-1]
    patterns = dockerignore_patterns()
    venv_target: str | None = None
    venv = tmp_path / "venv"
    workdir = tmp_path / "root"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIP_", "VIRTUAL_ENV", "PYTHON"))}
    cwd = workdir
    replayed = []
    for ins in build.instructions:
        if ins.keyword == "ENV":
            for key, value in build.env().items():
                if key != "PATH":
                    env[key] = value
        elif ins.keyword == "WORKDIR":
            cwd = workdir / ins.args.lstrip("/")
            cwd.mkdir(parents=True, exist_ok=True)
        elif ins.keyword == "COPY":
            *sources, dest = shlex.split(ins.args)
            target = cwd / dest if not dest.startswith("/") else workdir / dest.lstrip("/")
            for src in sources:
                into = target / Path(src).name if dest.endswith("/") else target
                _copy_context(REPO / src, into, patterns)
        elif ins.keyword == "RUN":
            words = shlex.split(ins.args)
            if words[:3] == ["python", "-m", "venv"]:
                (venv_target,) = words[3:]
                subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
            elif words[:2] == ["pip", "install"]:
                assert venv_target is not None, "pip install before the virtualenv exists"
                proc = subprocess.run(
                    [str(venv / "bin" / "pip"), *words[1:]], cwd=cwd, env=env, capture_output=True, text=True,
                    timeout=540,
                )
                assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
            else:
                pytest.fail(f"Dockerfile line {ins.line}: RUN {ins.args!r} is not replayable here "
                            "(keep the build stage to `python -m venv` and `pip install` lines)")
            replayed.append(ins.args)
    assert venv_target == "/opt/rfid-pose" and any(r.startswith("pip install") for r in replayed)
    # The final stage runs what the virtualenv holds: its PATH starts there and CMD is rfid-pose serve.
    assert final.env()["PATH"].startswith(venv_target + "/bin:")
    cmd = final.all("CMD")[-1].exec_form()
    assert cmd == ["rfid-pose", "serve"]
    exe = venv / "bin" / cmd[0]
    proc = subprocess.run([str(exe), *cmd[1:], "--help"], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path, env={k: v for k, v in env.items() if not k.startswith("RFID_POSE_")})
    assert proc.returncode == 0, proc.stderr
    assert "usage: rfid-pose serve" in proc.stdout and "--config" in proc.stdout
    # The package data the service serves (the dashboard) and reads (the sample) came along.
    found = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import app, pathlib; print(pathlib.Path(app.__file__).parent)"],
        capture_output=True, text=True, check=True, cwd=tmp_path, timeout=60,
    ).stdout.strip()
    installed = Path(found)
    assert installed.is_relative_to(venv)  # not the checkout
    for rel in ("static/index.html", "static/app.js", "static/style.css", "samples/shelf_calibration.json"):
        assert (installed / rel).is_file(), rel
