"""The face in a whole run: ``run_async`` starts it from the config's ``face:`` block before
the drivers, a client watches the samples go by and steers a loop, the run's end stops it."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from asyncua import ua
from face_fixtures import PASSWORDS, ROLES, client_for, config_text, node, until

from drivers.opcua_security import Pki, create_certificate
from edge.clock import SimClock
from edge.config import load_config
from edge.face.server import FaceServer
from edge.face.users import add_user
from edge.runtime import ControlApp, run_async


@pytest.mark.timeout(300)  # longer than its own bound (120 s) on a step, so that bound reports first
async def test_run_async_serves_the_face_and_stops_it(tmp_path: Path) -> None:
    for name, pw in PASSWORDS.items():
        add_user(tmp_path / "users.txt", name, ROLES[name], pw)
    path = tmp_path / "cfg.yaml"
    path.write_text(config_text(tmp_path), encoding="utf-8")
    cfg = load_config(path)
    apps: list[ControlApp] = []
    stop = asyncio.Event()
    run = asyncio.create_task(run_async(cfg, clock=SimClock(speed=600.0), stop=stop, on_ready=apps.append))
    try:
        # the start makes the face's certificate and starts its server: seconds of CPU, which a
        # loaded machine stretches (10 s timed out beside 8 busy processes); the bound is for a hang
        await until(lambda: apps or run.done(), "the run to start", timeout=120.0)
        assert not run.done(), run
        face = next(o for o in apps[0].observers if isinstance(o, FaceServer))
        client_pki = Pki(tmp_path / "client-pki")
        client_pki.create()
        cert, key = client_pki.own_pair("dcs")
        create_certificate(cert, key, "urn:edge-controller:test:dcs", common_name="dcs")
        (face.pki.trusted / cert.name).write_bytes(cert.read_bytes())

        class _Rig:  # what client_for needs
            def __init__(self) -> None:
                self.face, self.client_pki = face, client_pki

        async with client_for(_Rig(), "otto") as client:  # type: ignore[arg-type]
            sample = await node(client, "Edge.Health.Sample")
            first = await sample.read_value()
            await until(lambda: face.published_k > first + 2, "samples published", timeout=60.0)
            assert await sample.read_value() > first
            await (await node(client, "Edge.Loops.bottom.MODE")).write_value(ua.Variant(1, ua.VariantType.Int32))
            await until(lambda: apps[0].operator.manual[1], "the MODE command applied", timeout=60.0)
    finally:
        stop.set()
        result = await asyncio.wait_for(run, 30)
    assert result.samples > 2
    assert face._server is None  # stopped with the run
