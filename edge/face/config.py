"""The ``face:`` block: the controller's own OPC UA server (off unless configured).

Secure by default: Basic256Sha256 SignAndEncrypt and the Aes policies; ``none`` only when
named (with a warning at start). Binds 127.0.0.1 unless ``host`` is set; a non-loopback
host needs ``allow_remote: true`` (as ``run.metrics_allow_remote``). Users come from a
file of salted hashes (``edge face adduser``), never from the YAML.
"""

from __future__ import annotations

import ipaddress
import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from edge.schema import StrictModel
from edge.units import Duration

DEFAULT_POLICIES = [
    "Basic256Sha256,SignAndEncrypt",
    "Aes128_Sha256_RsaOaep,SignAndEncrypt",
    "Aes256_Sha256_RsaPss,SignAndEncrypt",
]


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ShedConfig(StrictModel):
    """What a loop does when the DCS heartbeat stops (``on_shed``) and when it resumes."""

    on_shed: Literal["hold", "value", "handback"] = Field(
        default="hold",
        description="hold: MAN at the last output; value: MAN at 'value'; handback: MAN and stop writing the output",
    )
    value: float | None = None
    on_restore: Literal["auto", "wait"] = Field(
        default="auto", description="auto: back to the mode before the shed; wait: stay in MAN for an operator"
    )

    @model_validator(mode="after")
    def _value_given(self) -> ShedConfig:
        if self.on_shed == "value" and (self.value is None or not math.isfinite(self.value)):
            raise ValueError("on_shed 'value' needs a finite 'value'")
        return self


class HeartbeatConfig(StrictModel):
    """The DCS's heartbeat: a node the DCS writes on the face, or a tag read through any driver."""

    source: Literal["node", "tag"] = "node"
    tag: str | None = Field(default=None, description="source 'tag': the tag holding the DCS's counter")
    shed_after: Duration = Field(default=10.0, description="unchanged this long: the loops shed")
    write_tag: str | None = Field(
        default=None, description="a writable tag the edge writes its own counter to each sample (0, 1, ... wrapping)"
    )

    @field_validator("shed_after")
    @classmethod
    def _positive(cls, value: float) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError("shed_after must be > 0")
        return value

    @model_validator(mode="after")
    def _tag_given(self) -> HeartbeatConfig:
        if self.source == "tag" and self.tag is None:
            raise ValueError("source 'tag' needs 'tag'")
        return self


class FaceConfig(StrictModel):
    host: str = Field(default="127.0.0.1", description="address the server binds to")
    port: int = Field(default=4840, ge=0, le=65535, description="0: any free port")
    allow_remote: bool = Field(default=False, description="allow a non-loopback host")
    security: list[str] = Field(
        default_factory=lambda: list(DEFAULT_POLICIES), min_length=1, description="POLICY[,MODE] or none"
    )
    pki: str = Field(default="pki/face", description="server certificate (made on first use) and the trust list")
    users_file: str | None = Field(default=None, description="users with salted password hashes (edge face adduser)")
    audit_file: str | None = Field(default=None, description="default: run.audit_file; every write, one JSON line")
    heartbeat: HeartbeatConfig | None = None
    shed: dict[str, ShedConfig] = Field(default_factory=dict, description="per loop name; default hold / auto")

    @field_validator("security")
    @classmethod
    def _security(cls, values: list[str]) -> list[str]:
        from drivers.opcua_security import parse_security

        for v in values:
            parse_security(v)  # ValueError names the choices
        return values

    @model_validator(mode="after")
    def _remote(self) -> FaceConfig:
        if not is_loopback(self.host) and not self.allow_remote:
            raise ValueError(
                f"host {self.host!r} is not a loopback address; set 'allow_remote: true' to serve the DCS network"
            )
        return self
