"""OPC UA security against the plant server on 127.0.0.1: encrypted sessions with trusted
certificates, refused certificates (both directions), user identities, and a None-only
client against a secure-only server. Keys and certificates live in tmp_path."""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import pytest
from opcua_fixtures import INPUTS, driver_for, plant_server, plant_tags, running, until

from drivers.base import Quality
from drivers.opcua import CLIENT_NAME
from drivers.opcua_security import POLICIES, Pki, certificate_uris, create_certificate, load_certificate_file
from edge.errors import DriverError
from sim.opcua_server import PlantOpcUaServer

CLIENT_URI = "urn:edge-controller:test:client"
SECURE = "Basic256Sha256,SignAndEncrypt"


def client_pki(tmp_path: Path) -> Pki:
    pki = Pki(tmp_path / "client-pki")
    pki.create()
    cert, key = pki.own_pair(CLIENT_NAME)
    create_certificate(cert, key, CLIENT_URI, common_name=CLIENT_NAME)
    return pki


def server_cert(server: PlantOpcUaServer) -> Path:
    assert server.pki is not None
    return server.pki.own_pair("server")[0]


def trust(cert: Path, pki: Pki) -> None:
    shutil.copy(cert, pki.trusted / cert.name)


async def secure_server(tmp_path: Path, security: str | list[str], **kw: object) -> PlantOpcUaServer:
    server = plant_server(security=security, pki=tmp_path / "server-pki", **kw)  # type: ignore[arg-type]
    await server.start()
    return server


@pytest.mark.parametrize(
    "security",
    [
        "Basic256Sha256,SignAndEncrypt",
        "Basic256Sha256,Sign",
        "Aes128_Sha256_RsaOaep,SignAndEncrypt",
        "Aes256_Sha256_RsaPss,SignAndEncrypt",
    ],
)
async def test_secure_session_with_trusted_certificates(tmp_path: Path, security: str) -> None:
    server = await secure_server(tmp_path, security)
    try:
        pki = client_pki(tmp_path)
        assert server.pki is not None
        trust(pki.own_pair(CLIENT_NAME)[0], server.pki)
        trust(server_cert(server), pki)
        driver = driver_for(server.endpoint, plant_tags(), input="read", security=security, pki=str(pki.root))
        async with running(driver):
            assert driver.health().connected
            client = driver._client
            assert client is not None
            policy, mode = security.split(",")
            assert client.security_policy.URI == POLICIES[policy].URI
            assert client.security_policy.Mode.name == mode
            assert all(r.accepted for r in (await driver.write({"U1": 0.3, "U2": 0.1})).values())
            got = await driver.read(list(INPUTS))
            assert all(r.quality is Quality.GOOD for r in got.values()), got
            assert got["K"].value == 1.0
    finally:
        await server.close()


async def test_untrusted_server_certificate_is_refused_and_copied_to_rejected(tmp_path: Path) -> None:
    server = await secure_server(tmp_path, "Basic256Sha256,SignAndEncrypt")
    try:
        pki = client_pki(tmp_path)
        assert server.pki is not None
        trust(pki.own_pair(CLIENT_NAME)[0], server.pki)  # the server trusts us; we do not trust it yet
        driver = driver_for(server.endpoint, plant_tags(), input="read", security=SECURE, pki=str(pki.root))
        with pytest.raises(DriverError) as err:
            await driver.activate()
        await driver.close()
        rejected = list(pki.rejected.iterdir())
        assert len(rejected) == 1
        msg = str(err.value)
        assert "not trusted" in msg and str(rejected[0]) in msg and str(pki.trusted) in msg
        assert load_certificate_file(rejected[0]) == load_certificate_file(server_cert(server))
        shutil.move(rejected[0], pki.trusted / rejected[0].name)  # what the message says to do
        async with running(
            driver_for(server.endpoint, plant_tags(), input="read", security=SECURE, pki=str(pki.root))
        ) as driver:
            assert (await driver.read(["Y1"]))["Y1"].quality is Quality.GOOD
    finally:
        await server.close()


async def test_client_certificate_refused_by_the_server_is_retried_until_trusted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The server does not trust the client certificate (created here on first use): the driver
    says so in one line naming the file to trust there, as the tags' detail and in the log, with
    no traceback; it keeps retrying with a growing delay and connects once the server trusts it."""
    server = await secure_server(tmp_path, "Basic256Sha256,SignAndEncrypt")
    try:
        pki = Pki(tmp_path / "fresh-pki")
        pki.create()
        trust(server_cert(server), pki)
        delays = [0.1, 0.2, 0.4, 0.8]  # reconnect_min doubling to reconnect_max, no jitter
        driver = driver_for(
            server.endpoint,
            plant_tags(),
            security=SECURE,
            pki=str(pki.root),
            reconnect_min=f"{delays[0]} s",
            reconnect_max=f"{delays[-1]} s",
            reconnect_jitter=0.0,
        )
        caplog.set_level(logging.WARNING)
        async with running(driver):  # activate() does not raise: the server's operator can fix this
            seen: list[float] = [time.monotonic()]  # the first attempt failed in activate()
            cert = pki.own_pair(CLIENT_NAME)[0]
            assert cert.exists()
            uris = certificate_uris(load_certificate_file(cert))
            assert len(uris) == 1 and uris[0].startswith("urn:") and uris[0].endswith(CLIENT_NAME)
            reason = f"{server.endpoint} refused this client's certificate (BadCertificateUntrusted): trust {cert} on the server"
            got = await driver.read(["Y1"])
            assert got["Y1"].quality is Quality.BAD and reason in got["Y1"].status, got
            assert "\n" not in got["Y1"].status
            # every attempt is a failed connect; the gaps between them grow with the backoff
            for _ in delays:
                count = driver.health().counters["failed_connects"]
                await until(lambda c=count: driver.health().counters["failed_connects"] > c, "the next attempt")
                seen.append(time.monotonic())
            gaps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
            assert all(gap >= delay - 0.02 for gap, delay in zip(gaps, delays, strict=True)), gaps
            assert not driver.health().connected
            assert server.pki is not None
            assert len(list(server.pki.rejected.iterdir())) == 1  # the server kept it for its operator
            trust(cert, server.pki)  # what the message says to do, while the driver runs
            await until(lambda: driver.health().connected, "the connection once the server trusts us")
            got = await driver.read(list(INPUTS))
            assert all(r.quality is Quality.GOOD for r in got.values()), got
        lines = [r for r in caplog.records if r.name.startswith("edge.drivers.opcua")]
        refusals = [r for r in lines if "refused this client's certificate" in r.getMessage()]
        assert len(refusals) == 1 and reason in refusals[0].getMessage()  # once, not per attempt
        assert not [r for r in caplog.records if r.exc_info or "Traceback" in r.getMessage()]
    finally:
        await server.close()


async def test_user_name_and_password(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    server = await secure_server(tmp_path, "Basic256Sha256,SignAndEncrypt", users={"operator": "s3cret"})
    try:
        pki = client_pki(tmp_path)
        assert server.pki is not None
        trust(pki.own_pair(CLIENT_NAME)[0], server.pki)
        trust(server_cert(server), pki)
        common = {"input": "read", "security": SECURE, "pki": str(pki.root)}
        monkeypatch.setenv("EDGE_TEST_OPCUA_PW", "wrong")
        wrong = driver_for(
            server.endpoint, plant_tags(), user={"username": "operator", "password_env": "EDGE_TEST_OPCUA_PW"}, **common
        )
        with pytest.raises(DriverError, match=r"refused the user identity .*(BadUserAccessDenied|BadIdentityToken)"):
            await wrong.activate()
        await wrong.close()
        anonymous = driver_for(server.endpoint, plant_tags(), **common)
        with pytest.raises(DriverError, match="refused the user identity"):
            await anonymous.activate()
        await anonymous.close()
        pw_file = tmp_path / "pw"
        pw_file.write_text("s3cret\n")
        right = driver_for(
            server.endpoint, plant_tags(), user={"username": "operator", "password_file": str(pw_file)}, **common
        )
        async with running(right):
            assert (await right.read(["Y1"]))["Y1"].quality is Quality.GOOD
            assert (await right.write({"U1": 0.1, "U2": 0.1}))["U1"].accepted
    finally:
        await server.close()


async def test_none_client_against_secure_only_server_is_refused(tmp_path: Path) -> None:
    server = await secure_server(tmp_path, "Basic256Sha256,SignAndEncrypt")
    try:
        driver = driver_for(server.endpoint, plant_tags(), input="read", security="none")
        with pytest.raises(DriverError, match="security none"):
            await driver.activate()
        await driver.close()
    finally:
        await server.close()


async def test_x509_user_identity(tmp_path: Path) -> None:
    """An X.509 user certificate as the session's identity: the accepted one works, another
    user certificate is refused with a clear error."""
    user_ok = (tmp_path / "users" / "op.der", tmp_path / "users" / "op.pem")
    user_other = (tmp_path / "users" / "other.der", tmp_path / "users" / "other.pem")
    for cert, key in (user_ok, user_other):
        create_certificate(cert, key, f"urn:edge-controller:test:{cert.stem}", common_name=cert.stem)
    server = await secure_server(tmp_path, SECURE, user_certificates=[user_ok[0]])
    try:
        pki = client_pki(tmp_path)
        assert server.pki is not None
        trust(pki.own_pair(CLIENT_NAME)[0], server.pki)
        trust(server_cert(server), pki)
        common = {"input": "read", "security": SECURE, "pki": str(pki.root)}
        other = driver_for(
            server.endpoint,
            plant_tags(),
            user={"certificate": str(user_other[0]), "private_key": str(user_other[1])},
            **common,
        )
        with pytest.raises(DriverError, match=r"refused the user identity \(certificate\)"):
            await other.activate()
        await other.close()
        ok = driver_for(
            server.endpoint,
            plant_tags(),
            user={"certificate": str(user_ok[0]), "private_key": str(user_ok[1])},
            **common,
        )
        async with running(ok):
            assert (await ok.read(["Y1"]))["Y1"].quality is Quality.GOOD
            assert (await ok.write({"U1": 0.1, "U2": 0.1}))["U1"].accepted
    finally:
        await server.close()
