"""Shared pieces of the face tests: a ControlApp on the simulator stepped by hand, its
face on 127.0.0.1 (ephemeral port), users, a trusted client certificate, and asyncua
clients. Every wait is bounded and polls a condition."""

from __future__ import annotations

import asyncio
import shutil
import textwrap
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

from drivers.opcua_security import Pki, create_certificate
from edge.build import build_drivers
from edge.clock import SimClock
from edge.config import load_config
from edge.face.server import NAMESPACE_URI, FaceServer, start_face
from edge.face.users import add_user
from edge.runtime import ControlApp

MIN = 60.0
CLIENT_URI = "urn:edge-controller:test:dcs"
PASSWORDS = {"vera": "viewer-pw", "otto": "operator-pw", "erin": "engineer-pw"}
ROLES = {"vera": "viewer", "otto": "operator", "erin": "engineer"}


def config_text(tmp_path: Path, face_extra: str = "", faults: str = "[]", top_extra: str = "") -> str:
    return (
        textwrap.dedent(
            f"""
        sample_period: 1 min
        run: {{audit_file: {tmp_path / "audit.jsonl"}}}
        drivers:
          plant:
            type: simulator
            options: {{plant: {{model: wood-berry}}, scenario: none, faults: {faults}}}
        tags:
          y1: {{driver: plant, address: y1, unit: mol%, limits: [-20, 20]}}
          y2: {{driver: plant, address: y2, unit: mol%, limits: [-20, 20]}}
          d: {{driver: plant, address: d, unit: lb/min}}
          u1: {{driver: plant, address: u1, writable: true, readback: true, unit: lb/min, limits: [-1.9, 1.9]}}
          u2: {{driver: plant, address: u2, writable: true, readback: true, unit: lb/min, limits: [-1.7, 1.7]}}
        loops:
          - {{name: top, pv: y1, sp: 0.0, out: u1, kc: 0.2, ti: 4.44 min}}
          - {{name: bottom, pv: y2, sp: 0.0, out: u2, kc: -0.04, ti: 2.67 min}}
        disturbances: [d]
        {top_extra}
        face:
          port: 0
          pki: {tmp_path / "face-pki"}
          users_file: {tmp_path / "users.txt"}
        """
        ).lstrip("\n")
        + textwrap.indent(textwrap.dedent(face_extra).strip("\n"), "  ")
        + "\n"
    )


@dataclass
class Rig:
    app: ControlApp
    face: FaceServer
    clock: SimClock
    tmp_path: Path
    k: int = 0

    async def step(self, n: int = 1) -> None:
        """n samples, then wait until the face has published the last one."""
        for _ in range(n):
            self.k += 1
            deadline = self.k * MIN
            await self.clock.sleep_until(deadline)
            await self.app.sample(self.k, deadline)
        await until(lambda: self.face.published_k >= self.k, f"sample {self.k} published")

    def audit(self) -> list[dict[str, Any]]:
        import json

        path = self.tmp_path / "audit.jsonl"
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text().splitlines()]

    @property
    def client_pki(self) -> Pki:
        return Pki(self.tmp_path / "client-pki")

    def trust_client(self) -> None:
        cert = self.client_pki.own_pair("dcs")[0]
        shutil.copy(cert, self.face.pki.trusted / cert.name)


async def until(cond: Callable[[], Any], what: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


@asynccontextmanager
async def face_rig(
    tmp_path: Path,
    face_extra: str = "",
    faults: str = "[]",
    trust: bool = True,
    top_extra: str = "",
    edit: Callable[[str], str] = lambda text: text,
) -> AsyncIterator[Rig]:
    for name, pw in PASSWORDS.items():
        add_user(tmp_path / "users.txt", name, ROLES[name], pw)
    path = tmp_path / "cfg.yaml"
    path.write_text(edit(config_text(tmp_path, face_extra, faults, top_extra)), encoding="utf-8")
    cfg = load_config(path)
    clock = SimClock()
    app = ControlApp(cfg, clock, build_drivers(cfg, clock))
    face = await start_face(app)
    client_pki = Pki(tmp_path / "client-pki")
    client_pki.create()
    cert, key = client_pki.own_pair("dcs")
    create_certificate(cert, key, CLIENT_URI, common_name="dcs")
    rig = Rig(app, face, clock, tmp_path)
    if trust:
        rig.trust_client()
    try:
        await app.io.activate()
        yield rig
    finally:
        await app.shutdown()
        app.observers.close()
        await face.stop()


async def secure_client(rig: Rig, user: str | None, password: str | None) -> Client:
    """A client of the face on Basic256Sha256 SignAndEncrypt with the rig's certificate,
    logging in as ``user`` (anonymous for None); not connected yet."""
    client = Client(rig.face.endpoint, timeout=5)
    client.application_uri = CLIENT_URI
    cert, key = rig.client_pki.own_pair("dcs")
    await client.set_security(
        SecurityPolicyBasic256Sha256, str(cert), str(key), mode=ua.MessageSecurityMode.SignAndEncrypt
    )
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    return client


@asynccontextmanager
async def client_for(rig: Rig, user: str | None) -> AsyncIterator[Client]:
    client = await secure_client(rig, user, PASSWORDS[user] if user is not None else None)
    await client.connect()
    try:
        yield client
    finally:
        await client.disconnect()


async def node(client: Client, path: str) -> Any:
    ns = await client.get_namespace_index(NAMESPACE_URI)
    return client.get_node(ua.NodeId(path, ns))  # type: ignore[arg-type]
