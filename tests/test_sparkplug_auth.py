"""The edge node's user name / password and TLS against a real Mosquitto that requires them
(a password file made by mosquitto_passwd; a CA and server certificate made here with
cryptography): the right credentials connect and birth, a wrong password is refused."""

from __future__ import annotations

import datetime
import ipaddress
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("paho.mqtt.client")

from mqtt_broker import Broker, needs_mosquitto, wait_for
from snapshots import make_snapshot
from test_sparkplug import app_for

from edge.sparkplug.node import SparkplugNode

pytestmark = needs_mosquitto
PASSWD = shutil.which("mosquitto_passwd")


def _password_broker(tmp_path: Path) -> Broker:
    if PASSWD is None:
        pytest.skip("mosquitto_passwd is not installed (Debian's mosquitto package has it)")
    users = tmp_path / "users"
    subprocess.run([PASSWD, "-c", "-b", str(users), "edge1", "s3cret"], check=True, timeout=30, capture_output=True)
    return Broker(tmp_path, extra=f"password_file {users}\n", anonymous=False)


def _node(app: Any) -> SparkplugNode:
    node = SparkplugNode(app, app.cfg.sparkplug)
    node.start()
    return node


def test_username_and_password(tmp_path: Path) -> None:
    broker = _password_broker(tmp_path)
    broker.start()
    (tmp_path / "pw").write_text("s3cret\n")
    (tmp_path / "bad").write_text("wrong\n")
    good = bad = None
    try:
        good = _node(app_for(broker.port, tmp_path, username="edge1", password_file=str(tmp_path / "pw")))
        bad = _node(
            app_for(broker.port, tmp_path, username="edge1", password_file=str(tmp_path / "bad"), client_id="bad")
        )
        good.on_snapshot(make_snapshot(0))
        wait_for(lambda: good.status().born, 10, "the edge node with the right password to birth")
        bad.on_snapshot(make_snapshot(0))
        deadline = time.monotonic() + 3  # the refused one keeps trying; after 3 s it has tried and failed
        while time.monotonic() < deadline:
            assert not bad.status().connected
            time.sleep(0.05)
        assert bad.status().buffered == 1
    finally:
        for node in (good, bad):
            if node is not None:
                node.close()
        broker.stop()


def _ca_and_server(folder: Path) -> tuple[Path, Path, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "test CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
        .sign(ca_key, hashes.SHA256())
    )
    paths = folder / "ca.pem", folder / "server.pem", folder / "server.key"
    paths[0].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths[1].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths[2].write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.TraditionalOpenSSL, serialization.NoEncryption()
        )
    )
    return paths


def test_tls_with_the_brokers_ca(tmp_path: Path) -> None:
    ca, cert, key = _ca_and_server(tmp_path)
    broker = Broker(tmp_path, extra=f"cafile {ca}\ncertfile {cert}\nkeyfile {key}\n")
    broker.start()
    node = None
    try:
        node = _node(app_for(broker.port, tmp_path, tls={"ca_file": str(ca)}))
        node.on_snapshot(make_snapshot(0))
        wait_for(lambda: node.status().born, 10, "births over TLS")
    finally:
        if node is not None:
            node.close()
        broker.stop()
