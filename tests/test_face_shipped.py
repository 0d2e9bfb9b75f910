"""config/woodberry-face.yaml and docs/FACE.md's "Step by step", run as a new user would:
the shipped config validates; in an empty folder, `edge face adduser` (password on stdin)
makes the users file, `edge certs create` a client certificate, `edge run` serves the face;
the client's first connection is refused and its certificate lands in the rejected folder,
moved to trusted it connects over Basic256Sha256 SignAndEncrypt with the user and reads the
loop's values, writes a setpoint; SIGINT ends the run cleanly. Only the port differs from
the shipped file (0: any free port, read from the log line), so tests never collide on 4840."""

from __future__ import annotations

import asyncio
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from conftest import ROOT

from edge.face.server import NAMESPACE_URI
from edge.face.users import read_users, verify_password

FACE_CFG = ROOT / "config" / "woodberry-face.yaml"
#: the application URI asyncua's client (and its uaread / uawrite tools) announces; docs/FACE.md
#: gives it to `edge certs create --uri`
ASYNCUA_URI = "urn:example.org:FreeOpcUa:opcua-asyncio"
PASSWORD = "alice's pass phrase"


def _edge() -> list[str]:
    script = Path(sys.executable).parent / "edge"
    return [str(script)] if script.exists() else [sys.executable, "-m", "edge.cli"]


def _edge_run(args: Sequence[str], cwd: Path, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*_edge(), *args], cwd=cwd, input=stdin, capture_output=True, text=True, timeout=120, check=False
    )


def test_shipped_face_config_validates() -> None:
    done = _edge_run(["validate", str(FACE_CFG)], cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert "woodberry-face.yaml: OK (2 loops, 5 tags, 1 driver(s), sample period 1 min)" in done.stdout


def test_generated_face_files_are_not_tracked() -> None:
    """The users file, the face's private key and certificates and the run's files are made
    on first use and ignored by git (docs/FACE.md: never commit them)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    paths = ["face-users.txt", "pki/face/own/private/face.pem", "pki/face/trusted/certs/x.der", "runs/face/audit.jsonl"]
    done = subprocess.run(["git", "check-ignore", *paths], cwd=ROOT, capture_output=True, text=True, check=False)
    assert sorted(done.stdout.split()) == sorted(paths), done.stdout + done.stderr


async def _connect(endpoint: str, cert: Path, key: Path, user: str, password: str) -> Client:
    client = Client(endpoint, timeout=10)
    assert client.application_uri == ASYNCUA_URI  # what docs/FACE.md tells `edge certs create --uri`
    await client.set_security(
        SecurityPolicyBasic256Sha256, str(cert), str(key), mode=ua.MessageSecurityMode.SignAndEncrypt
    )
    client.set_user(user)
    client.set_password(password)
    await client.connect()
    return client


async def _serving_port(proc: asyncio.subprocess.Process, log: list[str], timeout: float) -> int:
    """Read the run's log until the face says where it listens (readiness, not a guessed wait)."""
    assert proc.stderr is not None

    async def scan() -> int:
        assert proc.stderr is not None
        while True:
            raw = await proc.stderr.readline()
            if not raw:
                raise AssertionError("edge run ended before the face listened:\n" + "".join(log))
            line = raw.decode()
            log.append(line)
            match = re.search(r"face: serving opc\.tcp://127\.0\.0\.1:(\d+)/edge/face", line)
            if match:
                return int(match.group(1))

    return await asyncio.wait_for(scan(), timeout)


async def _drain(stream: asyncio.StreamReader, log: list[str]) -> None:
    while raw := await stream.readline():
        log.append(raw.decode())


async def test_face_docs_steps_run_as_written(tmp_path: Path) -> None:
    # a fresh checkout: the config folder, nothing generated yet; only the port differs
    (tmp_path / "config").mkdir()
    text = FACE_CFG.read_text(encoding="utf-8")
    assert "\n  port: 4840\n" in text
    (tmp_path / "config" / "woodberry-face.yaml").write_text(text.replace("\n  port: 4840\n", "\n  port: 0\n"))

    # step 2: the users, the password from stdin
    done = _edge_run(["face", "adduser", "face-users.txt", "alice", "--role", "operator"], tmp_path, PASSWORD + "\n")
    assert done.returncode == 0, done.stderr
    users = tmp_path / "face-users.txt"
    assert PASSWORD not in users.read_text() and verify_password(PASSWORD, read_users(users)["alice"].hash)
    assert users.stat().st_mode & 0o077 == 0

    # a client certificate for the try-out client (docs/FACE.md, step 4)
    done = _edge_run(["certs", "create", "--pki", "pki-client", "--name", "client", "--uri", ASYNCUA_URI], tmp_path)
    assert done.returncode == 0, done.stderr
    cert, key = tmp_path / "pki-client/own/certs/client.der", tmp_path / "pki-client/own/private/client.pem"
    assert cert.is_file() and key.is_file()

    # step 3: edge run (its log says where the face listens)
    proc = await asyncio.create_subprocess_exec(
        *_edge(),
        "--log-level",
        "INFO",
        "run",
        "config/woodberry-face.yaml",
        cwd=tmp_path,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    log: list[str] = []
    drain: asyncio.Task[None] | None = None
    try:
        # the start makes the server's key pair: seconds of CPU, more on a loaded machine
        port = await _serving_port(proc, log, timeout=120.0)
        assert proc.stderr is not None
        drain = asyncio.create_task(_drain(proc.stderr, log))
        endpoint = f"opc.tcp://127.0.0.1:{port}/edge/face"
        face_pki = tmp_path / "pki" / "face"
        assert (face_pki / "own/certs/face.der").is_file()

        # step 4: the first connection is refused; the certificate waits in rejected/
        with pytest.raises((ua.UaError, OSError, asyncio.TimeoutError)):
            client = await _connect(endpoint, cert, key, "alice", PASSWORD)
            await client.disconnect()
        rejected = list((face_pki / "rejected/certs").iterdir())  # "<CN> [<sha1>].der"
        assert len(rejected) == 1 and re.fullmatch(r"client \[[0-9A-F]{40}\]\.der", rejected[0].name), rejected
        rejected[0].rename(face_pki / "trusted/certs" / rejected[0].name)

        # step 5: connect with the user; read the loop, see the samples go by, write a setpoint
        client = await _connect(endpoint, cert, key, "alice", PASSWORD)
        try:
            ns = await client.get_namespace_index(NAMESPACE_URI)
            pv = await client.get_node(ua.NodeId("Edge.Loops.top.PV", ns)).read_data_value()
            assert pv.StatusCode is not None and pv.StatusCode.is_good() and pv.Value is not None
            assert pv.Value.Value == pytest.approx(0.0, abs=1e-9)  # scenario none: the plant at rest
            sample = client.get_node(ua.NodeId("Edge.Health.Sample", ns))
            first = await sample.read_value()
            for _ in range(600):  # one sample a second (speed 60); bounded, polls the value
                if await sample.read_value() > first:
                    break
                await asyncio.sleep(0.1)
            assert await sample.read_value() > first
            await client.get_node(ua.NodeId("Edge.Loops.top.SP", ns)).write_value(
                ua.Variant(1.0, ua.VariantType.Double)
            )
            sp = client.get_node(ua.NodeId("Edge.Loops.top.SP", ns))
            for _ in range(600):
                if await sp.read_value() == 1.0:
                    break
                await asyncio.sleep(0.1)
            assert await sp.read_value() == 1.0
        finally:
            await client.disconnect()
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)  # the documented stop: safe outputs, summary
        try:
            code = await asyncio.wait_for(proc.wait(), 60)
        except TimeoutError:
            proc.kill()
            code = await proc.wait()
        if drain is not None:
            await asyncio.wait_for(drain, 10)
    out = (await proc.stdout.read()).decode() if proc.stdout is not None else ""
    assert code == 0, "".join(log)
    assert "samples at 1 min" in out and "Traceback" not in "".join(log)
    audit = (tmp_path / "runs/face/audit.jsonl").read_text()
    assert '"user": "alice"' in audit and '"what": "setpoint"' in audit
    assert (tmp_path / "runs/face/summary.json").is_file()
