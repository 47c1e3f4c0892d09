"""The fleet view's check of a station's Pose JSON, at about a quarter of pydantic's CPU per message.

The fleet view takes every station's every pose (10,000 messages/s and more), and
`Pose.model_validate_json` alone cost about 30 µs of the ~120 µs per message. `PoseDecoder` checks
the same schema with msgspec, whose decoder validates while it parses (about 4x quicker here):
`msgspec.Struct` types derived from the pydantic models at import (`struct_of`), so the two cannot
drift apart: same fields, same types, same bounds (ge/le/gt/lt), `extra="forbid"` as
`forbid_unknown_fields`. A field type or constraint the derivation does not know makes the import
fail (TypeError) rather than check less.

msgspec is strict where pydantic's JSON mode is lenient (`"side": "1"`, `1.0` for an int, 2**70 for
an int, `"true"` for a bool): whatever msgspec refuses goes to `Pose.model_validate_json`, which has
the last word, so the set of accepted messages is pydantic's and the error messages are its own.
tests/test_fleet_pose_decoder.py checks both agree on valid and on hostile input (hypothesis).
"""

from __future__ import annotations

import types
from datetime import datetime
from typing import Annotated, Any, Literal, Protocol, Union, get_args, get_origin

import annotated_types as at
import msgspec
from pydantic import BaseModel

from app.models import Pose

_BOUNDS = {at.Ge: "ge", at.Le: "le", at.Gt: "gt", at.Lt: "lt"}
_PLAIN = (str, int, float, bool, datetime, type(None))


def struct_of(model: type[BaseModel], _made: dict[type[BaseModel], Any] | None = None) -> Any:
    """A msgspec Struct type checking what `model` checks (nested models become Structs too)."""
    made = {} if _made is None else _made
    if model in made:
        return made[model]
    if model.model_config.get("extra") != "forbid":
        raise TypeError(f"{model.__name__}: only extra='forbid' models are derived")
    required: list[tuple[str, Any]] = []
    optional: list[tuple[str, Any, Any]] = []
    for name, info in model.model_fields.items():
        if info.alias not in (None, name) or info.default_factory is not None:
            raise TypeError(f"{model.__name__}.{name}: aliases and default factories are not derived")
        bounds: dict[str, Any] = {}
        for m in info.metadata:
            key = _BOUNDS.get(type(m))
            if key is None:
                raise TypeError(f"{model.__name__}.{name}: constraint {m!r} is not derived")
            bounds[key] = getattr(m, key)
        kind = _convert(info.annotation, made, bounds)
        if info.is_required():
            required.append((name, kind))
        else:
            optional.append((name, kind, info.default))
    struct = msgspec.defstruct(
        f"{model.__name__}Check", [*required, *optional], forbid_unknown_fields=True, kw_only=True
    )
    made[model] = struct
    return struct


def _convert(kind: Any, made: dict[type[BaseModel], Any], bounds: dict[str, Any]) -> Any:
    origin = get_origin(kind)
    if origin in (Union, types.UnionType):
        return Union[tuple(_convert(arm, made, bounds) for arm in get_args(kind))]  # noqa: UP007
    if kind is type(None):
        return kind
    if bounds:  # on the one non-None type the field has
        if kind not in (int, float):
            raise TypeError(f"bounds {bounds} on {kind!r} are not derived")
        return Annotated[kind, msgspec.Meta(**bounds)]
    if isinstance(kind, type) and issubclass(kind, BaseModel):
        return struct_of(kind, made)
    if origin is list:
        return list[_convert(get_args(kind)[0], made, {})]  # type: ignore[misc]
    if origin is Literal and all(isinstance(a, str) for a in get_args(kind)):
        return kind
    if kind in _PLAIN:
        return kind
    raise TypeError(f"type {kind!r} is not derived")


class CheckedPose(Protocol):
    """The fields the fleet view decides with, of a message that passed the whole Pose check (the
    decoded Struct itself: copying them out would cost more than the check of some fields)."""

    epc: str | None
    station: str | None
    present: bool
    status: str
    captured_at: datetime | None


class PoseDecoder:
    """`decode(payload)`: a CheckedPose when the payload is a valid Pose JSON, else None (then ask
    pydantic: it may still accept it leniently, or it says what is wrong)."""

    def __init__(self) -> None:
        self._decoder = msgspec.json.Decoder(struct_of(Pose))

    def decode(self, payload: bytes) -> CheckedPose | None:
        try:
            checked: CheckedPose = self._decoder.decode(payload)
        except msgspec.DecodeError:  # not JSON, or (its subclass ValidationError) not a Pose
            return None
        return checked
