"""Unknown `RFID_POSE_*` environment variables: an operator's typo must stop the program, not run
it with defaults.

pydantic-settings refuses an unknown key inside a known group (`RFID_POSE_READER__PROTOCL`) but
silently ignores a misspelt top-level name or group (`RFID_POSE_LOG_LEVL`, `RFID_POSE_MQQT__URL`).
The known names are derived from the settings model itself (every field, every nested group, and
each group as a whole, which pydantic-settings accepts as JSON), so a setting added to the model is
known here with no list to update. The closest known name is suggested (difflib).
"""

from __future__ import annotations

import difflib
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any

from pydantic import BaseModel

# RFID_POSE_* variables that are not settings of the program: docker compose's host-side knobs
# (docker/docker-compose.yml) and the dashboard test's switch to rewrite the README's screenshot.
NOT_SETTINGS = frozenset(
    {"RFID_POSE_PORT", "RFID_POSE_SERIAL_DEVICE", "RFID_POSE_VIDEO_DEVICE", "RFID_POSE_UPDATE_SCREENSHOT"}
)


def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model a field holds (through Optional / unions), or None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    origin = typing.get_origin(annotation)
    if origin is typing.Union or origin is types.UnionType:
        for arg in typing.get_args(annotation):
            found = _model_of(arg)
            if found is not None:
                return found
    if origin is typing.Annotated:
        return _model_of(typing.get_args(annotation)[0])
    return None


def known_names(model: type[BaseModel], prefix: str, nested: str = "__") -> tuple[set[str], set[str]]:
    """(every variable name the model reads, the names of its non-group fields) in upper case."""
    names: set[str] = set()
    leaves: set[str] = set()
    for field_name, info in model.model_fields.items():
        name = f"{prefix}{field_name}".upper()
        names.add(name)
        sub = _model_of(info.annotation)
        if sub is not None:
            sub_names, sub_leaves = known_names(sub, name + nested, nested)
            names |= sub_names
            leaves |= sub_leaves
        else:
            leaves.add(name)
    return names, leaves


def unknown_variables(
    environ: Mapping[str, str], model: type[BaseModel], prefix: str, nested: str = "__"
) -> list[tuple[str, str | None]]:
    """(variable, closest known name or None) for each `prefix*` variable the model does not read."""
    names, leaves = known_names(model, prefix, nested)
    out = []
    for var in sorted(environ):
        key = var.upper()
        if not key.startswith(prefix.upper()) or key in names or key in NOT_SETTINGS:
            continue
        # A dict- or list-valued field may take nested keys of its own (FIELD__KEY).
        if any(key.startswith(leaf + nested) for leaf in leaves):
            continue
        close = difflib.get_close_matches(key, sorted(names), n=1, cutoff=0.6)
        out.append((var, close[0] if close else None))
    return out


def describe_unknown(found: Iterable[tuple[str, str | None]]) -> str:
    """One line: `unknown environment variable RFID_POSE_X (did you mean RFID_POSE_Y?), ...`."""
    items = [f"{var} (did you mean {close}?)" if close else var for var, close in found]
    noun = "variable" if len(items) == 1 else "variables"
    listed = ", ".join(items)
    return f"unknown environment {noun} {listed}: not settings of rfid-pose (docs/service.md lists them)"
