"""Interoperability of the face with another OPC UA stack: open62541, through the ``o6`` package.

Not part of the test suite (``o6`` runs in a free "script mode" that stops the process
after 10 minutes and is no dependency of this project). ``pip install o6``, then::

    python benchmarks/face_interop.py

An open62541 client, Basic256Sha256 + SignAndEncrypt with a user name, against the face of
a controller on the in-process simulator (the test rig of tests/face_fixtures.py): read by
``nsu=`` NodeId, the standard EURange and EngineeringUnits, the enumeration's EnumStrings,
a Double array of NaN (the guard's level without a network), the re-commissioning's String and UInt64 nodes; an operator's SP and MODE writes applied at the next sample; an OUT outside the limits
refused (BadOutOfRange); a viewer's write refused (BadUserAccessDenied). Each line starts
with PASS or FAIL; docs/FACE.md records a run.
"""

from __future__ import annotations

import asyncio
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import o6  # noqa: E402
from face_fixtures import PASSWORDS, face_rig  # noqa: E402

from edge.face.server import NAMESPACE_URI  # noqa: E402

B256 = "http://opcfoundation.org/UA/SecurityPolicy#Basic256Sha256"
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


async def main() -> int:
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
            await vera.disconnect()
            audit = [(r["user"], r["node"], r["accepted"]) for r in rig.audit()]
            report(len(audit) == 4, f"  audit lines: {audit}")
    print("all PASS" if not FAILED else f"{len(FAILED)} FAIL")
    return 1 if FAILED else 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
