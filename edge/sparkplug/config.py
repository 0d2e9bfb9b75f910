"""The ``sparkplug:`` block: the controller as a Sparkplug B edge node (off unless configured).

Pure schema (no MQTT, no protobuf), so ``edge validate`` and a pure-simulator install
read it without the ``sparkplug`` extra. Loopback unless ``host`` is set; a password
never sits in the YAML (``password_file`` or ``password_env``). References to loops, tags
and metric names are checked against the rest of the configuration by ``problems``,
called from ``edge.config`` so every error carries its key and line.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

from pydantic import Field, field_validator, model_validator

from edge.schema import StrictModel
from edge.units import Duration

KeyPath = tuple[str | int, ...]

# Sparkplug B topic ids: no MQTT separators or wildcards (spec: "UTF-8 ... shall not contain + / #")
_ID = re.compile(r"^[^/+#\s]+$")


def _check_id(value: str) -> str:
    if not _ID.match(value):
        raise ValueError(f"{value!r} must be non-empty without '/', '+', '#' or spaces (it is a topic level)")
    return value


class TlsConfig(StrictModel):
    """TLS to the broker (paho's ``tls_set``): the CA that signed the broker, optionally a client certificate."""

    ca_file: str | None = Field(default=None, description="CA certificates (PEM); default the system's")
    cert_file: str | None = Field(default=None, description="client certificate (PEM)")
    key_file: str | None = Field(default=None, description="client key (PEM)")
    insecure: bool = Field(default=False, description="skip the broker host name check (tests only)")

    @model_validator(mode="after")
    def _pair(self) -> TlsConfig:
        if (self.cert_file is None) != (self.key_file is None):
            raise ValueError("cert_file and key_file go together")
        return self


class BufferConfig(StrictModel):
    """Store-and-forward while the broker (or the primary host) is away: bounded by count and age."""

    max_messages: int = Field(default=10_000, ge=0, le=10_000_000, description="samples kept; the oldest go first")
    max_age: Duration = Field(default=3600.0, description="samples older than this are dropped, not replayed")

    @field_validator("max_age")
    @classmethod
    def _positive(cls, value: float) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError("max_age must be > 0")
        return value


class SparkplugConfig(StrictModel):
    host: str = Field(default="127.0.0.1", description="the MQTT broker")
    port: int = Field(default=1883, ge=1, le=65535)
    group_id: str
    edge_node_id: str
    device_id: str = Field(default="unit", description="the unit's device (one controller = one unit)")
    client_id: str | None = Field(default=None, description="MQTT client id; default edge-<group>-<node>")
    username: str | None = None
    password_file: str | None = Field(default=None, description="file whose first line is the password")
    password_env: str | None = Field(default=None, description="environment variable holding the password")
    tls: TlsConfig | None = None
    keepalive: Duration = Field(default=30.0, description="MQTT keep-alive; the broker sends NDEATH after 1.5x")
    reconnect_max: Duration = Field(default=10.0, description="longest wait between reconnection attempts (from 1 s)")
    primary_host: str | None = Field(
        default=None, description="primary host id: births and data wait for spBv1.0/STATE/<id> online"
    )
    deadband: float = Field(default=0.0, ge=0, description="default absolute deadband of the numeric metrics")
    deadbands: dict[str, float] = Field(
        default_factory=dict, description="per tag name (its PV/SP/OUT metrics) or per metric name"
    )
    commands: list[str] = Field(
        default_factory=list, description="metrics a DCMD may write (Loops/<loop>/SP, MODE or OUT); none by default"
    )
    queue: int = Field(default=1000, ge=1, le=1_000_000, description="samples waiting for the publisher thread")
    buffer: BufferConfig = Field(default_factory=BufferConfig)

    @field_validator("group_id", "edge_node_id", "device_id", "primary_host")
    @classmethod
    def _ids(cls, value: str | None) -> str | None:
        return value if value is None else _check_id(value)

    @field_validator("keepalive", "reconnect_max")
    @classmethod
    def _seconds(cls, value: float) -> float:
        if not (1.0 <= value <= 65535.0):
            raise ValueError("must be between 1 s and 65535 s")
        return value

    @field_validator("deadbands")
    @classmethod
    def _deadbands(cls, values: dict[str, float]) -> dict[str, float]:
        for key, v in values.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"deadband of {key!r} must be a finite number >= 0")
        return values

    @model_validator(mode="after")
    def _one_password(self) -> SparkplugConfig:
        if self.password_file is not None and self.password_env is not None:
            raise ValueError("use password_file or password_env, not both")
        if (self.password_file is not None or self.password_env is not None) and self.username is None:
            raise ValueError("a password needs a username")
        return self

    def problems(
        self, tags: Iterable[str], metrics: Iterable[str], writable: Iterable[str]
    ) -> list[tuple[KeyPath, str]]:
        """(key path, message) for each reference that does not resolve: a deadband's tag
        or metric, a command that is not a writable metric."""
        tag_set, metric_set, writable_set = set(tags), set(metrics), set(writable)
        out: list[tuple[KeyPath, str]] = []
        for key in self.deadbands:
            if key not in tag_set and key not in metric_set:
                out.append((("sparkplug", "deadbands", key), f"{key!r} is neither a tag nor a metric name"))
        for i, name in enumerate(self.commands):
            if name not in writable_set:
                choices = ", ".join(sorted(writable_set))
                out.append((("sparkplug", "commands", i), f"{name!r} is not a writable metric; writable: {choices}"))
        return out
