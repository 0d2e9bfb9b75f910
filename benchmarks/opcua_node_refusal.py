"""The OPC UA driver against a node-opcua server that does not trust its certificate.

Not part of the test suite: node-opcua is a Node.js stack and no dependency of this project.
Install it by hand in a folder of your choice and run::

    npm install --prefix /tmp/nodeopcua node-opcua-server node-opcua-certificate-manager
    python benchmarks/opcua_node_refusal.py --node-modules /tmp/nodeopcua/node_modules

node-opcua refuses an untrusted client certificate by answering OpenSecureChannel with a
ServiceFault (BadSecurityChecksFailed), which asyncua 2.1.0 cannot read (it fails an
``assert``). The check: the driver's ``activate()`` does not raise, every tag is BAD with the
one-line reason naming the client certificate, no traceback is logged, the driver keeps
retrying; once the certificate is moved from the server's ``rejected`` folder to its
``trusted`` one, the driver connects and reads GOOD. Everything on 127.0.0.1. Each line
printed starts with ``PASS``, ``FAIL`` or ``INFO``; docs/OPCUA.md records a run.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cryptography import x509  # noqa: E402
from cryptography.hazmat.primitives import serialization  # noqa: E402

from drivers.base import Quality, TagBinding  # noqa: E402
from drivers.opcua import CLIENT_NAME, OpcUaDriver, OpcUaOptions  # noqa: E402
from drivers.opcua_security import Pki  # noqa: E402
from edge.clock import WallClock  # noqa: E402

SERVER_JS = """
const { OPCUACertificateManager } = require("node-opcua-certificate-manager");
const { OPCUAServer } = require("node-opcua-server");
const { MessageSecurityMode, SecurityPolicy } = require("node-opcua-secure-channel");
(async () => {
  const port = parseInt(process.argv[2]);
  const serverCertificateManager = new OPCUACertificateManager({
    rootFolder: process.argv[3], automaticallyAcceptUnknownCertificate: false });
  await serverCertificateManager.initialize();
  const server = new OPCUAServer({
    port, hostname: "127.0.0.1", serverCertificateManager,
    securityModes: [MessageSecurityMode.SignAndEncrypt], securityPolicies: [SecurityPolicy.Basic256Sha256],
    allowAnonymous: true });
  await server.initialize();
  const ns = server.engine.addressSpace.getOwnNamespace();
  ns.addVariable({ organizedBy: server.engine.addressSpace.rootFolder.objects, browseName: "X",
    nodeId: "s=X", dataType: "Double", value: { dataType: "Double", value: 1.5 } });
  await server.start();
  console.log("READY " + ns.namespaceUri);
})();
"""


def report(ok: bool, what: str) -> bool:
    print(f"{'PASS' if ok else 'FAIL'} {what}", flush=True)
    return ok


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Lines(logging.Handler):
    """Every log record at WARNING and above, as the console would show it."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


async def until(cond: object, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if callable(cond) and cond():
            return True
        await asyncio.sleep(0.05)
    return False


async def check(node_modules: Path, tmp: Path) -> bool:
    port, srv_pki = free_port(), tmp / "node-pki"
    script = tmp / "server.js"
    script.write_text(SERVER_JS)
    env = {**os.environ, "NODE_PATH": str(node_modules)}
    proc = subprocess.Popen(
        ["node", str(script), str(port), str(srv_pki)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env
    )
    try:
        assert proc.stdout is not None
        ready = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 120)
        if not ready.startswith(b"READY"):
            return report(False, f"node-opcua server did not start: {ready!r}")
        namespace = ready.split()[1].decode()
        pki = Pki(tmp / "client-pki")
        pki.create()
        server_cert = x509.load_pem_x509_certificate((srv_pki / "own/certs/certificate.pem").read_bytes())
        (pki.trusted / "node-opcua.der").write_bytes(server_cert.public_bytes(serialization.Encoding.DER))
        opts = OpcUaOptions.model_validate(
            {
                "endpoint": f"opc.tcp://127.0.0.1:{port}",
                "pki": str(pki.root),
                "input": "read",
                "reconnect_min": "0.2 s",
                "reconnect_max": "1 s",
            }
        )
        tags = [TagBinding("x", OpcUaDriver.validate_address(f"nsu={namespace};s=X"))]
        driver = OpcUaDriver("plant", opts, tags, WallClock(), 1.0)
        driver.configure()
        lines = Lines()
        logging.getLogger().addHandler(lines)
        ok = True
        try:
            try:
                await driver.activate()
            except Exception as exc:
                return report(False, f"activate() raised {type(exc).__name__}: {exc}")
            cert = pki.own_pair(CLIENT_NAME)[0]
            got = (await driver.read(["x"]))["x"]
            ok &= report(
                got.quality is Quality.BAD
                and "refused this client's certificate" in got.status
                and str(cert) in got.status,
                f"tag BAD with the reason: {got.status}",
            )
            attempts = driver.health().counters["failed_connects"]
            ok &= report(
                await until(lambda: driver.health().counters["failed_connects"] >= attempts + 2, 20), "still retrying"
            )
            rejected = list((srv_pki / "rejected").glob("*"))
            print(f"INFO the server rejected {[p.name for p in rejected]}", flush=True)
            (srv_pki / "trusted/certs").mkdir(parents=True, exist_ok=True)
            for path in rejected:
                shutil.move(path, srv_pki / "trusted/certs" / path.name)
            ok &= report(await until(lambda: driver.health().connected, 30), "connected once the server trusts it")
            got = (await driver.read(["x"]))["x"]
            ok &= report(got.quality is Quality.GOOD and got.value == 1.5, f"then x is GOOD: {got}")
        finally:
            await driver.close()
            logging.getLogger().removeHandler(lines)
        tracebacks = [r for r in lines.records if r.exc_info]
        ok &= report(not tracebacks, f"no traceback logged ({len(lines.records)} warning or error lines)")
        for r in lines.records:
            print(f"INFO log {r.levelname} {r.name}: {r.getMessage()[:240]}", flush=True)
        return ok
    finally:
        proc.terminate()
        proc.wait(10)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--node-modules", type=Path, required=True, help="folder holding node-opcua-server")
    args = parser.parse_args()
    if shutil.which("node") is None:
        print("FAIL node is not installed", flush=True)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        return 0 if asyncio.run(check(args.node_modules.resolve(), Path(tmp))) else 1


if __name__ == "__main__":
    sys.exit(main())
