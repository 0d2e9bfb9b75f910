"""The face's channel and login security with real asyncua clients over 127.0.0.1:
a client that forces a SecurityPolicy#None channel gets discovery only (no session, no
read, no write, audited); a viewer's tuning write is refused on a secure channel and the
value stays; the face's own write and call handling checks the role again where asyncua's
ruleset is not asked; the UserName token policy encrypts the password; refused logins are
audit lines with the client's address and the channel. Plus the asyncua behaviour the
face's channel hook exists for (a plain asyncua server serves sessions on #None)."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, Server, ua
from asyncua.crypto.permission_rules import UserRole
from asyncua.crypto.security_policies import (
    SecurityPolicyAes128Sha256RsaOaep,
    SecurityPolicyAes256Sha256RsaPss,
    SecurityPolicyBasic256Sha256,
)
from asyncua.ua.uaerrors import UaStatusCodeError
from face_fixtures import CLIENT_URI, PASSWORDS, Rig, client_for, face_rig, node, secure_client

from drivers.opcua_security import Pki, create_certificate
from edge.face.access import FaceUser, Users
from edge.face.channel import LoginAttempt
from edge.face.server import ROOT

NONE_URI = "http://opcfoundation.org/UA/SecurityPolicy#None"
B256 = SecurityPolicyBasic256Sha256.URI
Kc = "Edge.Loops.top.Kc"


@asynccontextmanager
async def none_channel(url: str) -> AsyncIterator[Client]:
    """A client that opens a #None secure channel whatever the server offers (asyncua's
    default without ``set_security``) and does not check the endpoints: what a client
    with its endpoint check bypassed sends."""
    client = Client(url, timeout=5)
    client.application_uri = CLIENT_URI
    await client.connect_sessionless()
    try:
        yield client
    finally:
        await client.disconnect_sessionless()


def session_request(url: str) -> ua.CreateSessionParameters:
    params = ua.CreateSessionParameters()
    params.ClientDescription = ua.ApplicationDescription(
        ApplicationUri=CLIENT_URI, ApplicationType=ua.ApplicationType.Client
    )
    params.ClientNonce = b"\x01" * 32
    params.EndpointUrl = url
    params.SessionName = "forced none"
    params.RequestedSessionTimeout = 60000
    return params


def plain_login(user: str) -> ua.ActivateSessionParameters:
    """ActivateSession with a UserName token whose password is in clear (a #None token policy)."""
    params = ua.ActivateSessionParameters()
    token = ua.UserNameIdentityToken(PolicyId="username", UserName=user, Password=PASSWORDS[user].encode())
    params.UserIdentityToken = token
    return params


def read_request(nodeid: ua.NodeId) -> ua.ReadParameters:
    params = ua.ReadParameters()
    params.NodesToRead = [ua.ReadValueId(NodeId=nodeid, AttributeId=ua.AttributeIds.Value)]
    return params


def write_request(nodeid: ua.NodeId, value: float) -> ua.WriteParameters:
    params = ua.WriteParameters()
    dv = ua.DataValue(ua.Variant(value, ua.VariantType.Double))
    params.NodesToWrite = [ua.WriteValue(NodeId=nodeid, AttributeId=ua.AttributeIds.Value, Value=dv)]
    return params


async def refused(coro: Any) -> str:
    """The StatusCode name of a request that must fail."""
    with pytest.raises(UaStatusCodeError) as err:
        await coro
    return ua.StatusCode(err.value.code).name


def logins(rig: Rig) -> list[dict[str, Any]]:
    return [r for r in rig.audit() if r.get("what") == "login"]


# ------------------------------------------------------------ the asyncua behaviour behind the hook


async def test_plain_asyncua_serves_a_session_on_a_none_channel(tmp_path: Path) -> None:
    """asyncua 2.1 with secure policies only still creates, activates and serves a session on
    a #None channel (its built-in fallback policy, no permission ruleset): the reason for
    edge.face.channel. When asyncua stops doing this, this test fails: the hook may go."""
    pki = Pki(tmp_path / "pki")
    pki.create()
    cert, key = pki.own_pair("server")
    create_certificate(cert, key, "urn:test:plain", common_name="plain", server=True)
    server = Server()
    await server.init()
    server.set_endpoint("opc.tcp://127.0.0.1:0/plain")
    server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
    await server.load_certificate(str(cert))
    await server.load_private_key(str(key))
    await server.start()
    try:
        assert server.bserver is not None
        url = f"opc.tcp://127.0.0.1:{server.bserver.port}/plain"
        endpoints = await server.get_endpoints()
        assert {e.SecurityMode for e in endpoints} == {ua.MessageSecurityMode.SignAndEncrypt}
        async with none_channel(url) as client:
            result = await client.uaclient.create_session(session_request(url))
            client.uaclient.session.authentication_token = result.AuthenticationToken
            activate = ua.ActivateSessionParameters(UserIdentityToken=ua.AnonymousIdentityToken())
            await client.uaclient.activate_session(activate)
            status = ua.NodeId(ua.ObjectIds.Server_ServerStatus_State)  # type: ignore[arg-type]
            (value,) = await client.uaclient.read(read_request(status))
            assert value.StatusCode.is_good() and value.Value.Value == ua.ServerState.Running
    finally:
        await server.stop()


# ------------------------------------------------------------ the face on a forced #None channel


async def test_a_forced_none_channel_gets_discovery_only(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig:
        await rig.step(1)
        url = rig.face.endpoint
        kc_before = rig.app.last_snapshot.loops[0].kc  # type: ignore[union-attr]
        async with none_channel(url) as client:
            endpoints = await client.get_endpoints()  # discovery is served
            assert endpoints and all(e.SecurityPolicyUri != NONE_URI for e in endpoints)
            assert [s.ApplicationUri for s in await client.find_servers()] == ["urn:edge-controller:face:server"]
            assert await refused(client.uaclient.create_session(session_request(url))) == "BadSecurityPolicyRejected"
            assert await refused(client.uaclient.activate_session(plain_login("vera"))) == "BadSecurityPolicyRejected"
            kc = ua.NodeId(Kc, rig.face.ns)  # type: ignore[arg-type]
            assert await refused(client.uaclient.read(read_request(kc))) == "BadSecurityPolicyRejected"
            assert await refused(client.uaclient.write(write_request(kc, 0.21))) == "BadSecurityPolicyRejected"
            assert await client.get_endpoints()  # the channel stays usable for discovery
            port = client.uaclient.protocol.transport.get_extra_info("sockname")[1]  # type: ignore[union-attr]
        await rig.step(1)
        assert rig.app.last_snapshot.loops[0].kc == kc_before  # type: ignore[union-attr]
        lines = logins(rig)
        assert [(r["user"], r["channel"], r["client"]) for r in lines] == [
            (None, "None", f"127.0.0.1:{port}"),
            ("vera", "None", f"127.0.0.1:{port}"),
        ]
        assert all(r["reason"].startswith("BadSecurityPolicyRejected") and r["endpoint"] == url for r in lines)
        assert not any(r.get("node") == Kc for r in rig.audit())  # the write never reached the face


async def test_a_live_session_cannot_be_taken_over_on_a_none_channel(tmp_path: Path) -> None:
    """asyncua re-binds a live session to any channel that activates it with its token
    (Part 4 reconnect); on a #None channel the face refuses that too."""
    async with face_rig(tmp_path) as rig, client_for(rig, "otto") as otto:
        await rig.step(1)
        token = otto.uaclient.session.authentication_token
        async with none_channel(rig.face.endpoint) as client:
            client.uaclient.session.authentication_token = token
            assert await refused(client.uaclient.activate_session(plain_login("otto"))) == "BadSecurityPolicyRejected"
        assert await (await node(otto, "Edge.Health.Sample")).read_value() == 1  # the owner's session goes on


async def test_register_server_is_refused_on_a_secure_channel_too(tmp_path: Path) -> None:
    """The face is no discovery server: nobody adds servers to its FindServers answer (asyncua
    would take a RegisterServer on any channel, without a session)."""
    async with face_rig(tmp_path) as rig:
        client = Client(rig.face.endpoint, timeout=5)
        client.application_uri = CLIENT_URI
        cert, key = rig.client_pki.own_pair("dcs")
        await client.set_security(
            SecurityPolicyBasic256Sha256, str(cert), str(key), mode=ua.MessageSecurityMode.SignAndEncrypt
        )
        await client.connect_sessionless()
        try:
            rogue = ua.RegisteredServer(ServerUri="urn:rogue", ServerNames=[ua.LocalizedText("rogue")])
            rogue.DiscoveryUrls = ["opc.tcp://127.0.0.1:1/rogue"]
            rogue.IsOnline = True
            assert await refused(client.uaclient.register_server(rogue)) == "BadServiceUnsupported"
            servers = await client.find_servers()
            assert [s.ApplicationUri for s in servers] == ["urn:edge-controller:face:server"]
        finally:
            await client.disconnect_sessionless()


async def test_none_when_configured_still_serves_sessions(tmp_path: Path) -> None:
    """``security: [none]`` is an explicit choice (warned at start): its channel is served."""
    async with face_rig(tmp_path, face_extra="security: [none]", trust=False) as rig:
        await rig.step(1)
        client = Client(rig.face.endpoint, timeout=5)
        client.set_user("vera")
        client.set_password(PASSWORDS["vera"])
        async with client:
            assert await (await node(client, "Edge.Health.Sample")).read_value() == 1


# ------------------------------------------------------------ roles on a secure channel and without the ruleset


async def test_viewer_tuning_write_refused_on_a_secure_channel(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig, client_for(rig, "vera") as vera, client_for(rig, "erin") as erin:
        await rig.step(1)
        before = rig.app.last_snapshot.loops[0].kc  # type: ignore[union-attr]
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await (await node(vera, Kc)).write_value(ua.Variant(0.21, ua.VariantType.Double))
        await rig.step(1)
        assert rig.app.last_snapshot.loops[0].kc == before  # type: ignore[union-attr]
        assert await (await node(vera, Kc)).read_value() == pytest.approx(before)
        await (await node(erin, Kc)).write_value(ua.Variant(0.21, ua.VariantType.Double))
        await rig.step(1)
        assert rig.app.last_snapshot.loops[0].kc == 0.21  # type: ignore[union-attr]
        kc_lines = [(r["user"], r["accepted"], r["reason"].split(":")[0]) for r in rig.audit() if r.get("node") == Kc]
        assert kc_lines == [("vera", False, "BadUserAccessDenied"), ("erin", True, "")]


async def test_the_face_checks_the_role_where_asyncua_skips_the_ruleset(tmp_path: Path) -> None:
    """A session that asyncua serves without asking the permission ruleset (its internal
    sessions; before edge.face.channel, a #None channel) still cannot write or call beyond
    its role: the face's own write and call handling checks it again."""
    async with face_rig(tmp_path) as rig:
        await rig.step(1)
        before = rig.app.last_snapshot.loops[0].kc  # type: ignore[union-attr]
        iserver = rig.face.asyncua_server.iserver
        viewer = FaceUser(role=UserRole.User, name="vera", face_role="viewer")
        session = iserver.create_session("no ruleset", user=viewer)
        kc = ua.NodeId(Kc, rig.face.ns)  # type: ignore[arg-type]
        (status,) = await session.write(write_request(kc, 0.21))
        assert status.name == "BadUserAccessDenied"
        call = ua.CallMethodRequest(
            ObjectId=ua.NodeId(f"{ROOT}.Network", rig.face.ns),  # type: ignore[arg-type]
            MethodId=ua.NodeId(f"{ROOT}.Network.SaveCheckpoint", rig.face.ns),  # type: ignore[arg-type]
        )
        (result,) = await session.call([call])  # no request user in this task: nobody's role allows it
        assert result.StatusCode.name == "BadUserAccessDenied"
        await rig.step(1)
        assert rig.app.last_snapshot.loops[0].kc == before  # type: ignore[union-attr]
        refusals = [(r["user"], r["node"], r["accepted"]) for r in rig.audit() if r.get("what") != "login"]
        assert refusals == [("vera", Kc, False), (None, f"{ROOT}.Network.SaveCheckpoint", False)]


# ------------------------------------------------------------ the password's encryption, refused logins


@pytest.mark.parametrize(
    "policy", [SecurityPolicyBasic256Sha256, SecurityPolicyAes128Sha256RsaOaep, SecurityPolicyAes256Sha256RsaPss]
)
async def test_user_token_policy_encrypts_the_password(tmp_path: Path, policy: Any) -> None:
    async with face_rig(tmp_path) as rig:
        await rig.step(1)
        async with none_channel(rig.face.endpoint) as discovery:
            endpoints = await discovery.get_endpoints()
        assert len(endpoints) == 3
        for edp in endpoints:
            (token,) = edp.UserIdentityTokens
            assert token.TokenType == ua.UserTokenType.UserName and token.SecurityPolicyUri == edp.SecurityPolicyUri
        client = Client(rig.face.endpoint, timeout=5)
        client.application_uri = CLIENT_URI
        cert, key = rig.client_pki.own_pair("dcs")
        await client.set_security(policy, str(cert), str(key), mode=ua.MessageSecurityMode.SignAndEncrypt)
        client.set_user("otto")
        client.set_password(PASSWORDS["otto"])
        async with client:  # asyncua's client encrypts the password with the token's policy
            assert client.server_policy(ua.UserTokenType.UserName).SecurityPolicyUri == policy.URI
            assert await (await node(client, "Edge.Health.Sample")).read_value() == 1


async def _login(rig: Rig, user: str | None, password: str | None) -> str:
    return await refused((await secure_client(rig, user, password)).connect())


async def test_refused_logins_are_audited_with_client_and_channel(tmp_path: Path) -> None:
    async with face_rig(tmp_path) as rig:
        await rig.step(1)
        assert await _login(rig, "vera", "not-her-password") == "BadUserAccessDenied"
        assert await _login(rig, "nobody", "whatever") == "BadUserAccessDenied"
        assert await _login(rig, None, None) == "BadIdentityTokenRejected"  # anonymous: the face takes user names
        lines = logins(rig)
        assert [(r["user"], r["token"], r["reason"]) for r in lines] == [
            ("vera", "UserName", "BadUserAccessDenied: wrong password"),
            ("nobody", "UserName", "BadUserAccessDenied: unknown user"),
            (None, "Anonymous", "BadIdentityTokenRejected: the face does not accept Anonymous tokens"),
        ]
        for r in lines:
            assert r["channel"] == "Basic256Sha256 SignAndEncrypt" and r["endpoint"] == rig.face.endpoint
            assert r["client"].startswith("127.0.0.1:") and r["accepted"] is False
        assert "not-her-password" not in (tmp_path / "audit.jsonl").read_text()


def test_users_refuse_a_login_without_a_channel_certificate(tmp_path: Path) -> None:
    """The user manager's own line of defence: no client certificate on the channel (only
    an insecure channel has none) is refused unless the face serves ``none``."""
    from edge.face.users import add_user

    add_user(tmp_path / "users.txt", "otto", "operator", "pw")
    seen: list[tuple[LoginAttempt, str]] = []
    strict = Users(str(tmp_path / "users.txt"), refused=lambda a, why: seen.append((a, why)))
    assert strict.get_user(None, "otto", "pw", certificate=b"cert") is not None
    assert strict.get_user(None, "otto", "pw", certificate=None) is None
    assert [(a.user, why) for a, why in seen] == [
        ("otto", "BadUserAccessDenied: no client certificate on the channel (an insecure channel)")
    ]
    lenient = Users(str(tmp_path / "users.txt"), insecure_ok=True)
    assert lenient.get_user(None, "otto", "pw", certificate=None) is not None
