"""`drivers/` (hardware, protocols, their simulators) never imports `app/`: checked on the source."""

from __future__ import annotations

import ast
from pathlib import Path

DRIVERS = Path(__file__).resolve().parents[1] / "drivers"


def test_no_driver_module_imports_app() -> None:
    offenders = []
    for path in sorted(DRIVERS.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            offenders += [f"{path.relative_to(DRIVERS.parent)}:{node.lineno} {n}" for n in names
                          if n == "app" or n.startswith("app.")]
    assert not offenders, offenders
    assert len(list(DRIVERS.rglob("*.py"))) > 5
