"""Benchmark: one OPC UA sample's I/O over loopback, the driver against a raw asyncua client.

An asyncua server in another process on 127.0.0.1 serves N Double inputs and 2 Double
outputs (N = 7, the Wood-Berry set, then 100 and 1000). Per configuration (security none
or Basic256Sha256 + SignAndEncrypt; input by batched Read or by subscription) one cycle is:

* driver, ``input: read``: ``read(N tags)`` + ``write(2 tags)`` (one Read, one Write request);
* driver, ``input: subscription``: ``read`` answers from the pushed cache, + ``write(2)``;
* raw client, the same requests without the driver: ``read_attributes(N nodes)`` (or, for
  subscription, a dict lookup of values a handler stored) + ``write_values(2 nodes)``.

Driver and raw cycles alternate in blocks of 20 within one run, so both see the same load.
Reported: median and p99 of each, and the ratio of the medians (goal <= 1.2x).

    python benchmarks/opcua_cycle.py [--cycles 600]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import asyncua  # noqa: E402
from asyncua import Client, Server, ua  # noqa: E402

from drivers.base import Quality, TagBinding  # noqa: E402
from drivers.opcua import CLIENT_NAME, OpcUaDriver, OpcUaOptions  # noqa: E402
from drivers.opcua_security import Pki, create_certificate, parse_security  # noqa: E402
from edge.clock import WallClock  # noqa: E402
from sim.opcua_server import node_id  # noqa: E402

URI = "urn:edge-controller:bench"
SECURE = "Basic256Sha256,SignAndEncrypt"
CLIENT_URI = "urn:edge-controller:bench:client"


# ---------------------------------------------------------------- the server process


async def serve(n: int, security: str, pki_dir: str) -> None:
    from drivers.opcua_security import TrustListValidator

    server = Server()
    await server.init()
    server.disable_clock(True)
    server.set_endpoint("opc.tcp://127.0.0.1:0/bench")
    sec = parse_security(security)
    server.set_security_policy([sec.server_type()])
    if not sec.insecure:
        pki = Pki(Path(pki_dir))
        pki.create()
        cert, key = pki.own_pair("server")
        await server.set_application_uri("urn:edge-controller:bench:server")
        create_certificate(cert, key, "urn:edge-controller:bench:server", common_name="bench-server", server=True)
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        validator = TrustListValidator(pki, peer="client")
        await validator.load()
        server.set_certificate_validator(validator)
    idx = await server.register_namespace(URI)
    obj = await server.nodes.objects.add_object(node_id("Bench", idx), ua.QualifiedName("Bench", idx))
    for i in range(n):
        await obj.add_variable(node_id(f"Bench.Y{i}", idx), ua.QualifiedName(f"Y{i}", idx), float(i))
    for j in range(2):
        var = await obj.add_variable(node_id(f"Bench.U{j}", idx), ua.QualifiedName(f"U{j}", idx), 0.0)
        await var.set_writable(True)
    await server.start()
    print(f"ready {server.bserver.port}", flush=True)  # type: ignore[union-attr]
    try:
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)  # until the parent closes stdin
    finally:
        await server.stop()


# ---------------------------------------------------------------- the client side


def start_server(n: int, security: str, pki: Path) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen(
        [sys.executable, __file__, "--serve", str(n), "--security", security, "--pki", str(pki)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith("ready "):
            return proc, int(line.split()[1])
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError("benchmark server did not start")


def stop_server(proc: subprocess.Popen[str]) -> None:
    assert proc.stdin is not None
    proc.stdin.close()
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


class _Store:
    """Raw-client subscription handler: the last value per node, as the driver keeps it."""

    def __init__(self) -> None:
        self.values: dict[ua.NodeId, Any] = {}

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        self.values[node.nodeid] = data.monitored_item.Value


async def raw_client(endpoint: str, security: str, client_pki: Pki, server_cert: Path | None) -> Client:
    client = Client(endpoint, timeout=2.0)
    client.application_uri = CLIENT_URI
    sec = parse_security(security)
    if not sec.insecure:
        cert, key = client_pki.own_pair(CLIENT_NAME)
        await client.set_security(
            sec.policy_class(), str(cert), str(key), server_certificate=str(server_cert), mode=sec.message_mode()
        )
    await client.connect()
    return client


async def bench(n: int, security: str, mode: str, cycles: int, tmp: Path) -> dict[str, Any]:
    server_pki = tmp / f"server-{n}-{security.split(',')[0]}"
    client_pki = Pki(tmp / "client-pki")
    client_pki.create()
    ccert, ckey = client_pki.own_pair(CLIENT_NAME)
    create_certificate(ccert, ckey, CLIENT_URI, common_name=CLIENT_NAME)
    proc, port = start_server(n, security, server_pki)
    endpoint = f"opc.tcp://127.0.0.1:{port}/bench"
    server_cert: Path | None = None
    if not parse_security(security).insecure:
        spki = Pki(server_pki)
        shutil.copy(ccert, spki.trusted / ccert.name)
        server_cert = spki.own_pair("server")[0]
        shutil.copy(server_cert, client_pki.trusted / "server.der")
    try:
        names = [f"Y{i}" for i in range(n)]
        tags = [TagBinding(nm, OpcUaDriver.validate_address(f"nsu={URI};s=Bench.{nm}")) for nm in names]
        tags += [
            TagBinding(f"U{j}", OpcUaDriver.validate_address(f"nsu={URI};s=Bench.U{j}"), writable=True, readable=False)
            for j in range(2)
        ]
        opts = OpcUaOptions.model_validate(
            {
                "endpoint": endpoint,
                "security": security,
                "pki": str(client_pki.root),
                "input": mode,
                "sampling_interval": "50 ms",
                "timeout": "2 s",
                "application_uri": CLIENT_URI,
            }
        )
        driver = OpcUaDriver("bench", opts, tags, WallClock(), 1.0)
        driver.configure()
        await driver.activate()
        raw = await raw_client(endpoint, security, client_pki, server_cert)
        try:
            idx = await raw.get_namespace_index(URI)
            in_nodes = [raw.get_node(node_id(f"Bench.{nm}", idx)) for nm in names]
            out_nodes = [raw.get_node(node_id(f"Bench.U{j}", idx)) for j in range(2)]
            store = _Store()
            if mode == "subscription":
                sub = await raw.create_subscription(50, store)
                await sub.subscribe_data_change(in_nodes, queuesize=1, sampling_interval=ua.Double(50.0))
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # both sides have every value before timing
                got = await driver.read(names)
                if all(r.quality is Quality.GOOD for r in got.values()) and (mode == "read" or len(store.values) == n):
                    break
                await asyncio.sleep(0.02)
            bad = 0
            t_driver: list[float] = []
            t_raw: list[float] = []
            k = 0

            async def driver_cycle() -> None:
                nonlocal bad
                got = await driver.read(names)
                res = await driver.write({"U0": k * 1e-3, "U1": -k * 1e-3})
                bad += sum(r.quality is not Quality.GOOD for r in got.values()) + sum(
                    not r.accepted for r in res.values()
                )

            async def raw_cycle() -> None:
                nonlocal bad
                if mode == "read":
                    dvs = await raw.read_attributes(in_nodes)
                else:
                    dvs = [store.values[nd.nodeid] for nd in in_nodes]
                codes = await raw.write_values(
                    out_nodes,
                    [
                        ua.DataValue(ua.Variant(k * 1e-3, ua.VariantType.Double)),
                        ua.DataValue(ua.Variant(-k * 1e-3, ua.VariantType.Double)),
                    ],
                    raise_on_partial_error=False,
                )
                bad += sum(dv.StatusCode is None or not dv.StatusCode.is_good() for dv in dvs) + sum(
                    not c.is_good() for c in codes
                )

            for _ in range(20):  # warm-up
                await driver_cycle()
                await raw_cycle()
            while len(t_driver) < cycles:
                for fn, times in ((driver_cycle, t_driver), (raw_cycle, t_raw)):
                    for _ in range(20):
                        k += 1
                        t0 = time.perf_counter()
                        await fn()
                        times.append(time.perf_counter() - t0)
        finally:
            await raw.disconnect()
            await driver.close()
    finally:
        stop_server(proc)

    def q(xs: list[float], p: float) -> float:
        return statistics.quantiles(xs, n=100, method="inclusive")[int(p) - 1] if p < 100 else max(xs)

    return {
        "n": n,
        "security": security,
        "mode": mode,
        "cycles": len(t_driver),
        "bad": bad,
        "driver_p50": statistics.median(t_driver),
        "driver_p99": q(t_driver, 99),
        "raw_p50": statistics.median(t_raw),
        "raw_p99": q(t_raw, 99),
    }


async def main_async(cycles: int, out: Path) -> None:
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for security in ("none", SECURE):
            for mode in ("read", "subscription"):
                for n in (7, 100, 1000):
                    c = cycles if n < 1000 else max(100, cycles // 4)
                    row = await bench(n, security, mode, c, Path(td))
                    rows.append(row)
                    print(
                        f"{n:>5} {security:<30} {mode:<12} driver {row['driver_p50'] * 1e3:7.3f} ms "
                        f"raw {row['raw_p50'] * 1e3:7.3f} ms ratio {row['driver_p50'] / row['raw_p50']:.2f}",
                        flush=True,
                    )
    write_results(rows, cycles, out)


def write_results(rows: list[dict[str, Any]], cycles: int, out: Path) -> None:
    ms = lambda s: f"{s * 1e3:.3f} ms"  # noqa: E731
    lines = [
        "# OPC UA sample I/O over loopback: the driver against a raw asyncua client",
        "",
        f"Command: `python benchmarks/opcua_cycle.py --cycles {cycles}` (20 warm-up cycles each; 1000-tag rows "
        f"{max(100, cycles // 4)} cycles).",
        f"Machine: {os.cpu_count()} CPUs, {platform.platform()}, Python {platform.python_version()}, "
        f"asyncua {asyncua.__version__ if hasattr(asyncua, '__version__') else '2.x'}. Server: asyncua in a separate "
        "process on 127.0.0.1.",
        "",
        "One cycle = read N Double inputs + write 2 Double outputs. `read`: one batched Read and one batched",
        "Write request (driver `input: read` vs `Client.read_attributes` + `Client.write_values`). `subscription`:",
        "the inputs come from monitored items (50 ms), so the cycle is a cache lookup + the Write (driver",
        "`input: subscription` vs a handler's dict + `write_values`). Driver and raw cycles alternate in blocks of",
        "20 in one run; ratio = driver median / raw median.",
        "",
        "| tags in | security | input | driver p50 | driver p99 | raw p50 | raw p99 | ratio p50 | bad |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['n']} | {r['security']} | {r['mode']} | {ms(r['driver_p50'])} | {ms(r['driver_p99'])} | "
            f"{ms(r['raw_p50'])} | {ms(r['raw_p99'])} | {r['driver_p50'] / r['raw_p50']:.2f} | {r['bad']} |"
        )
    load = os.getloadavg()
    lines += ["", f"Load average when written: {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f}.", ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=600)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "opcua_cycle.md")
    ap.add_argument("--serve", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--security", default="none", help=argparse.SUPPRESS)
    ap.add_argument("--pki", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve is not None:
        asyncio.run(serve(args.serve, args.security, args.pki))
        return
    asyncio.run(main_async(args.cycles, args.out))


if __name__ == "__main__":
    main()
