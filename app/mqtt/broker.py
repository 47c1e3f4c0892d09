"""Where the broker is and how to log in: one `BrokerConfig` from the settings, one aiomqtt client
from it. MQTT 3.1.1 (every broker speaks it), clean sessions, TLS for `mqtts://`."""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import aiomqtt

DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}


@dataclass(frozen=True)
class BrokerConfig:
    host: str
    port: int
    tls: bool
    ca_file: Path | None = None
    username: str | None = None
    password: str | None = None
    keepalive_s: int = 30
    timeout_s: float = 10.0

    @classmethod
    def from_url(cls, url: str, **options: Any) -> BrokerConfig:
        """`mqtt://host[:port]` or `mqtts://host[:port]` (validated by the settings already)."""
        parts = urlsplit(url)
        if parts.scheme not in DEFAULT_PORTS or not parts.hostname:
            raise ValueError(f"not an mqtt:// or mqtts:// URL: {url!r}")
        return cls(
            host=parts.hostname,
            port=parts.port or DEFAULT_PORTS[parts.scheme],
            tls=parts.scheme == "mqtts",
            **options,
        )

    @property
    def where(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    def tls_context(self) -> ssl.SSLContext | None:
        if not self.tls:
            return None
        return ssl.create_default_context(cafile=str(self.ca_file) if self.ca_file else None)

    def client(self, identifier: str, will: aiomqtt.Will | None = None, **extra: Any) -> aiomqtt.Client:
        return aiomqtt.Client(
            self.host,
            self.port,
            username=self.username,
            password=self.password,
            identifier=identifier,
            will=will,
            protocol=aiomqtt.ProtocolVersion.V311,
            clean_session=True,
            keepalive=self.keepalive_s,
            timeout=self.timeout_s,
            tls_context=self.tls_context(),
            **extra,
        )


def broker_from_settings(mqtt: Any) -> BrokerConfig:
    """The broker of `Settings.mqtt` (its `url` must be set)."""
    return BrokerConfig.from_url(
        mqtt.url,
        ca_file=mqtt.ca_file,
        username=mqtt.username,
        password=mqtt.password.get_secret_value() if mqtt.password is not None else None,
        keepalive_s=mqtt.keepalive_s,
    )
