"""Reader protocols by configured name, imported only when asked for (python-can's interface map).

`create_reader("r2000", "/dev/ttyUSB0", antennas=(1, 2))` builds `ReaderSettings` from the options
and returns an unconnected reader; call `connect()` or hand it to `ReaderPoller`.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import Any

from drivers.readers.base import Reader, ReaderSettings

# name -> (module, class)
READERS: dict[str, tuple[str, str]] = {
    "r2000": ("drivers.readers.r2000.driver", "R2000Reader"),
    "bri": ("drivers.readers.bri.driver", "BriReader"),
    "llrp": ("drivers.readers.llrp.driver", "LlrpReader"),
}


def _antennas(value: int | str | Iterable[int | str]) -> tuple[int, ...]:
    """Accept 1, "1,2", [1, 2] or ("1", "2") from a config file or an environment variable."""
    if isinstance(value, int):
        return (value,)
    if isinstance(value, str):
        value = [v for v in value.replace(" ", "").split(",") if v]
    return tuple(int(v) for v in value)


def create_reader(protocol: str, url: str, **options: Any) -> Reader:
    """A reader for `protocol` at `url`; options are ReaderSettings fields (baudrate, address,
    antennas, poll_interval_s, reply_timeout_s, keepalive_s). Unknown protocols and options are
    ValueErrors."""
    key = protocol.strip().lower()
    try:
        module_name, class_name = READERS[key]
    except KeyError:
        raise ValueError(
            f"unknown reader protocol {protocol!r}; known: {', '.join(sorted(READERS))}"
        ) from None
    if "antennas" in options:
        options["antennas"] = _antennas(options["antennas"])
    allowed = set(ReaderSettings.__dataclass_fields__) - {"protocol", "url"}
    unknown = set(options) - allowed
    if unknown:
        raise ValueError(
            f"unknown reader option(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(allowed))}"
        )
    settings = ReaderSettings(protocol=key, url=url, **options)
    cls = getattr(importlib.import_module(module_name), class_name)
    reader = cls(settings)
    assert isinstance(reader, Reader)
    return reader
