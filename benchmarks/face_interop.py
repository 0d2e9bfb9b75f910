"""Interoperability of the face with other OPC UA stacks: open62541 (through the ``o6``
package) and, optionally, node-opcua.

Not part of the test suite (``o6`` runs in a free "script mode" that stops the process
after 10 minutes and is no dependency of this project; node-opcua is a Node.js package).
``pip install o6``, then::

    python benchmarks/face_interop.py
    # with node-opcua too (installed outside the repo: cd DIR && npm install node-opcua)
    python benchmarks/face_interop.py --node-opcua DIR

An open62541 client, Basic256Sha256 + SignAndEncrypt with a user name, against the face of
a controller on the in-process simulator (the test rig of tests/face_fixtures.py): read by
``nsu=`` NodeId, the standard EURange and EngineeringUnits, the enumeration's EnumStrings,
a Double array of NaN (the guard's level without a network), the re-commissioning's String and UInt64 nodes; an operator's SP and MODE writes applied at the next sample; an OUT outside the limits
refused (BadOutOfRange); a viewer's write refused (BadUserAccessDenied). Then the channel
security: open62541 forcing a #None channel (its endpoint and user token policy set, so it
skips the endpoint check) gets no session; a viewer's Kc write on a secure channel is
refused and Kc unchanged. With ``--node-opcua`` (benchmarks/face_interop_node.js): node-opcua
with ``endpointMustExist: false`` on a #None channel gets the endpoints and no session; on
Basic256Sha256 SignAndEncrypt a viewer's Kc write is refused, an engineer's applied, a wrong
password refused. Each line starts with PASS or FAIL; docs/FACE.md records a run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import o6  # noqa: E402
from asyncua import ua  # noqa: E402
from face_fixtures import CLIENT_URI, PASSWORDS, Rig, face_rig  # noqa: E402

from edge.face.server import NAMESPACE_URI  # noqa: E402

B256 = "http://opcfoundation.org/UA/SecurityPolicy#Basic256Sha256"
NONE = "http://opcfoundation.org/UA/SecurityPolicy#None"
UATCP = "http://opcfoundation.org/UA-Profile/Transport/uatcp-uasc-uabinary"
FAILED: list[str] = []


def report(ok: bool, what: str) -> None:
    if not ok:
        FAILED.append(what)
    print(f"{'PASS' if ok else 'FAIL'} {what}", flush=True)


def nid(path: str) -> str:
    return f"nsu={NAMESPACE_URI};s={path}"


async def connect(c: o6.Client) -> None:
    await c.connect()
    updated = c.updateRemoteNamespaces()  # o6 resolves nsu= from the server's namespace table
    if asyncio.iscoroutine(updated):
        await updated


async def main(node_dir: Path | None) -> int:
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        async with face_rig(tmp) as rig:
            await rig.step(1)
            cert, key = rig.client_pki.own_pair("dcs")

            def client(user: str) -> o6.Client:
                return o6.Client(
                    rig.face.endpoint,
                    certificate=cert,
                    privateKey=key,
                    trustList=[rig.face.pki.own_pair("face")[0]],
                    securityMode=3,
                    securityPolicy=B256,
                    applicationUri="urn:edge-controller:test:dcs",
                    username=user,
                    password=PASSWORDS[user],
                )

            otto = client("otto")
            await connect(otto)
            pv = await otto.read(nid("Edge.Loops.top.PV"))
            report(
                isinstance(pv, float), f"o6 (open62541) -> face, Basic256Sha256 SignAndEncrypt, user: read PV = {pv}"
            )
            rng = await otto.read(nid("Edge.Loops.top.PV.EURange"))
            report("20" in str(rng), f"  EURange {rng}")
            units = await otto.read(nid("Edge.Loops.top.PV.EngineeringUnits"))
            report("mol%" in str(units), f"  EngineeringUnits {units}")
            strings = await otto.read(nid("Edge.Types.LoopMode.EnumStrings"))
            report(all(m in str(strings) for m in ("AUTO", "MAN", "FAILSAFE")), f"  LoopMode EnumStrings {strings}")
            # the performance guard's per-loop Double arrays: NaN (no network here) decodes as NaN
            level = await otto.read(nid("Edge.Network.GuardLevel"))
            active = await otto.read(nid("Edge.Network.GuardActive"))
            report(
                len(level) == 2 and all(v != v for v in level) and active is False,
                f"  GuardLevel (Double[]) {[float(v) for v in level]}, GuardActive {active}",
            )
            # re-commissioning: Strings and a UInt64 counter, empty / 0 without one attached
            rc = [await otto.read(nid(f"Edge.Network.Recommission{n}")) for n in ("Phase", "Adoptions", "Last")]
            report(
                rc[0] == "" and int(rc[1]) == 0 and rc[2] == "",
                f"  RecommissionPhase (String) {rc[0]!r}, RecommissionAdoptions (UInt64) {rc[1]!r}, "
                f"RecommissionLast (String) {rc[2]!r}",
            )
            res = str(await otto.write(nid("Edge.Loops.top.SP"), 1.0))
            await rig.step(1)
            sp = await otto.read(nid("Edge.Loops.top.SP"))
            report(res == "GOOD" and sp == 1.0, f"  operator writes SP 1.0: {res}, next sample SP = {sp}")
            res = str(await otto.write(nid("Edge.Loops.top.MODE"), o6.Int32(1)))
            await rig.step(1)
            mode = await otto.read(nid("Edge.Loops.top.MODE"))
            report(
                res == "GOOD" and int(mode) == 1, f"  operator writes MODE 1 (MAN): {res}, next sample MODE = {mode}"
            )
            res = str(await otto.write(nid("Edge.Loops.top.OUT"), 5.0))
            report("OUT_OF_RANGE" in res, f"  OUT 5.0 outside [-1.9, 1.9]: {res}")
            await otto.disconnect()
            vera = client("vera")
            await connect(vera)
            try:
                # ns= here: o6 resolves nsu= for the first session of the process only
                res = str(await vera.write(f"ns={rig.face.ns};s=Edge.Loops.top.SP", 2.0))
            except Exception as exc:  # o6 may raise the service fault instead of returning it
                res = f"{type(exc).__name__}: {exc}"
            report("ACCESS_DENIED" in res.upper().replace(" ", "_"), f"  viewer writes SP: {res}")
            await viewer_tuning(rig, vera)
            await vera.disconnect()
            await forced_none(rig)
            if node_dir is not None:
                await node_opcua(rig, node_dir, tmp)
            audit = [(r["user"], r.get("node") or r.get("channel"), r["accepted"]) for r in rig.audit()]
            expected = [
                ("otto", "Edge.Loops.top.SP", True),
                ("otto", "Edge.Loops.top.MODE", True),
                ("otto", "Edge.Loops.top.OUT", False),
                ("vera", "Edge.Loops.top.SP", False),
                ("vera", "Edge.Loops.top.Kc", False),
                (None, "None", False),  # open62541's CreateSession on the forced #None channel (no user in it)
            ]
            if node_dir is not None:
                expected += [
                    (None, "None", False),  # node-opcua's CreateSession on #None (no user in it)
                    ("vera", "Edge.Loops.top.Kc", False),
                    ("vera", "Basic256Sha256 SignAndEncrypt", False),  # the wrong password
                    ("erin", "Edge.Loops.top.Kc", True),  # applied at the sample after the run
                ]
            report(audit == expected, f"  audit lines: {audit}")
    print("all PASS" if not FAILED else f"{len(FAILED)} FAIL")
    return 1 if FAILED else 0


def kc(rig: Rig) -> float:
    snap = rig.app.last_snapshot
    assert snap is not None
    return snap.loops[0].kc


async def viewer_tuning(rig: Rig, vera: o6.Client) -> None:
    """A viewer's write of the top loop's Kc on a secure channel: refused, Kc unchanged."""
    before = kc(rig)
    try:
        res = str(await vera.write(f"ns={rig.face.ns};s=Edge.Loops.top.Kc", 0.21))
    except Exception as exc:
        res = f"{type(exc).__name__}: {exc}"
    await rig.step(1)
    report(
        "ACCESS_DENIED" in res.upper().replace(" ", "_") and kc(rig) == before,
        f"  viewer writes Kc 0.21 (Basic256Sha256 SignAndEncrypt): {res}; next sample Kc = {kc(rig)}",
    )


async def forced_none(rig: Rig) -> None:
    """open62541 with its endpoint and user token policy set to #None: it opens a #None
    channel and sends CreateSession without looking at the endpoints (the endpoint check
    bypassed). The face must refuse the session."""
    c = o6.Client(
        rig.face.endpoint,
        securityMode=1,
        securityPolicy=NONE,
        applicationUri=CLIENT_URI,
        username="vera",
        password=PASSWORDS["vera"],
        allowNonePolicyPassword=True,
    )
    endpoint_type, token_type = type(c.config.endpoint), type(c.config.userTokenPolicy)
    token = token_type(policyId="username", tokenType=1, securityPolicyUri=NONE)
    c.config.endpoint = endpoint_type(
        endpointUrl=rig.face.endpoint,
        securityMode=1,
        securityPolicyUri=NONE,
        transportProfileUri=UATCP,
        userIdentityTokens=[token],
    )
    c.config.userTokenPolicy = token
    try:
        await connect(c)
        value = await c.read(f"ns={rig.face.ns};s=Edge.Loops.top.Kc")
        res = f"session opened, read Kc = {value}"
        await c.disconnect()
    except Exception as exc:  # o6 names some codes by number: add asyncua's name
        res = f"{type(exc).__name__}: {exc}"
        code = next((int(w) for w in str(exc).split() if w.isdigit()), None)
        res += f" ({ua.StatusCode(ua.UInt32(code)).name})" if code is not None else ""
    report("SECURITYPOLICYREJECTED" in res.upper().replace("_", ""), f"o6 forcing a #None channel, user vera: {res}")


async def node_opcua(rig: Rig, node_dir: Path, tmp: Path) -> None:
    """benchmarks/face_interop_node.js with node-opcua from ``node_dir``; the face's event
    loop serves it meanwhile (an asyncio subprocess)."""
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    node = shutil.which("node")
    if node is None:
        report(False, "node-opcua: no 'node' on PATH")
        return
    cert, key = rig.client_pki.own_pair("dcs")
    pem = tmp / "dcs-cert.pem"
    pem.write_bytes(x509.load_der_x509_certificate(cert.read_bytes()).public_bytes(Encoding.PEM))
    args = {
        "url": rig.face.endpoint,
        "ns": rig.face.ns,
        "clientUri": CLIENT_URI,
        "certPem": str(pem),
        "keyPem": str(key),
        "pkiDir": str(tmp / "node-pki"),
        "passwords": PASSWORDS,
    }
    script = Path(__file__).with_name("face_interop_node.js")
    env = {"NODE_PATH": str(node_dir / "node_modules"), "PATH": str(Path(node).parent)}
    proc = await asyncio.create_subprocess_exec(
        node, str(script), json.dumps(args), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, env=env
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout=120)
    steps: dict[str, Any] = {}
    for line in out.decode().splitlines():
        if line.startswith("{"):
            step = json.loads(line)
            steps[step.pop("step")] = step
    if proc.returncode != 0 or "error" in steps:
        report(False, f"node-opcua run failed ({proc.returncode}): {steps.get('error')} {err.decode()[-500:]}")
        return
    await rig.step(1)
    judge_node(steps, kc(rig))


def judge_node(steps: dict[str, Any], kc_now: float) -> None:
    """PASS / FAIL lines for what node-opcua saw (face_interop_node.js's steps)."""
    eps = steps.get("none-endpoints", {}).get("endpoints", [])
    secure_tokens = all(
        e["mode"] != "None" and all(t.endswith(e["policy"]) for t in e["tokens"] if t.startswith("UserName"))
        for e in eps
    )
    report(bool(eps) and secure_tokens, f"node-opcua #None channel, GetEndpoints: {eps}")
    none = steps.get("none-session", {})
    report(
        none.get("created") is False and "SecurityPolicyRejected" in none.get("error", ""),
        f"node-opcua #None channel (endpointMustExist: false), CreateSession as vera: {none}",
    )
    vera = steps.get("secure-vera", {})
    report(
        vera.get("session") is True and "BadUserAccessDenied" in vera.get("write", ""),
        f"node-opcua Basic256Sha256 SignAndEncrypt, vera writes Kc: {vera}",
    )
    erin = steps.get("secure-erin", {})
    report(
        erin.get("write") == "Good" and kc_now == 0.22 and vera.get("read") == 0.2,
        f"node-opcua Basic256Sha256 SignAndEncrypt, erin writes Kc: {erin}; next sample Kc = {kc_now}",
    )
    wrong = steps.get("secure-wrong-password", {})
    report(wrong.get("session") is False, f"node-opcua vera with a wrong password: {wrong}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--node-opcua", type=Path, metavar="DIR", help="a folder with node_modules/node-opcua")
    ns = parser.parse_args()
    if ns.node_opcua is not None and not (ns.node_opcua / "node_modules" / "node-opcua").is_dir():
        sys.exit(f"--node-opcua {ns.node_opcua}: no node_modules/node-opcua there (npm install node-opcua)")
    sys.exit(asyncio.run(main(ns.node_opcua)))
