"""The plant node's python-can-remote bridge when a client vanishes (killed with frames
still unread in its socket, so the kernel resets the connection): the node prints no
traceback, says in one INFO line that the client left, drops the client's session and
its bus, and keeps serving the next client."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

import can
import can.interfaces.virtual
import yaml
from can_helpers import WB_DBC, wait_for
from procs import stop_process

from drivers.simulator import SimulatorOptions
from edge.config import driver_options, parse_config
from sim.can_node import PlantCanNode
from sim.plant_host import PlantHost

ROOT = Path(__file__).resolve().parents[1]
SIM_CFG = ROOT / "config" / "woodberry-sim.yaml"
NOISE = ("Traceback", "BrokenPipe", "ConnectionReset", "Exception in thread", "Exception occurred")

#: a client that takes one frame, then stops reading: the node's next frames stay unread in
#: its socket, so when it dies the kernel resets the connection (what a stalled or suspended
#: can.logger, or one writing into a full pipe, does when it is killed). It prints its own
#: port, which the node's log names.
STALLED_CLIENT = """
import select, sys, time
import can
bus = can.Bus(interface="remote", channel=sys.argv[1])
if bus.recv(20) is None:
    sys.exit("no frame from the node")
unread = bool(select.select([bus.socket], [], [], 20)[0])
print("stalled", bus.socket.getsockname()[1], unread, flush=True)
time.sleep(120)
"""


class Proc:
    """A subprocess whose stdout and stderr lines are collected by threads; waited on by
    its lines (bounded), stopped by PID."""

    def __init__(self, *cmd: str) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            list(cmd), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self._changed = threading.Condition()
        for stream, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            threading.Thread(target=self._pump, args=(stream, lines), daemon=True).start()

    def _pump(self, stream: IO[str], lines: list[str]) -> None:
        for line in stream:
            with self._changed:
                lines.append(line.rstrip())
                self._changed.notify_all()

    def wait_line(self, lines: list[str], match: Callable[[str], bool], what: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                found = next((line for line in lines if match(line)), None)
                if found is not None:
                    return found
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"no {what} (rc {self.proc.poll()}):\n" + "\n".join(self.out + self.err))
                self._changed.wait(min(left, 0.2))

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> int:
        return stop_process(self.proc)


def stalled_client(url: str) -> tuple[Proc, int]:
    """The stalled client on the bridge, once it holds unread frames; it and its port."""
    client = Proc(sys.executable, "-c", STALLED_CLIENT, url)
    try:
        line = client.wait_line(client.out, lambda s: s.startswith("stalled "), "stalled client")
    except BaseException:
        client.stop()
        raise
    _, port, unread = line.split()
    assert unread == "True", line  # frames are waiting in its socket: its death resets the connection
    return client, int(port)


def frames_from(url: str, n: int = 5, timeout: float = 20.0) -> list[can.Message]:
    """``n`` frames taken by a new python-can client on the bridge."""
    bus = can.Bus(interface="remote", channel=url)
    frames: list[can.Message] = []
    try:
        deadline = time.monotonic() + timeout
        while len(frames) < n and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is not None:
                frames.append(msg)
    finally:
        bus.shutdown()
    return frames


def about_leaving(port: int) -> Callable[[str], bool]:
    """A node log line naming the client on ``port``, other than its 'joined' line."""
    return lambda line: re.search(rf"\b{port}\b", line) is not None and "joined" not in line


def test_client_killed_with_unread_frames_leaves_quietly_and_the_node_keeps_serving() -> None:
    """The node in its own process, as a user runs it (``--log-level INFO``): two clients
    killed with SIGKILL, each followed by a new client that takes frames; the node's
    stderr has one 'left' line per client and no traceback."""
    node = Proc(
        sys.executable, "-m", "edge.cli", "--log-level", "INFO", "sim", "serve", "--protocol", "can",
        "--config", str(SIM_CFG), "--port", "0", "--idle-exit", "60",
    )  # fmt: skip
    clients: list[Proc] = []
    try:
        ready = node.wait_line(node.out, lambda s: s.startswith("ready:"), "ready line")
        found = re.search(r"ws://127\.0\.0\.1:\d+/", ready)
        assert found, ready
        url = found.group(0)
        ports = []
        for _ in range(2):
            client, port = stalled_client(url)
            clients.append(client)
            ports.append(port)
            client.kill()
            # the node's reaction names the client's port (the 'left' line; without the fix,
            # socketserver's "Exception occurred during processing of request from (..., port)")
            node.wait_line(node.err, about_leaving(port), f"word of the killed client {port}")
            assert len(frames_from(url)) == 5  # a new client is served
    finally:
        for c in clients:
            c.stop()
        rc = node.stop()
    assert rc == 0, node.out + node.err
    noise = [line for line in node.err if any(word in line for word in NOISE)]
    assert not noise, "\n".join(node.err)
    for port in ports:
        assert sum(f"client 127.0.0.1:{port} left" in line for line in node.err) == 1, node.err


async def test_a_vanished_client_s_session_and_bus_are_dropped() -> None:
    """In-process node: after the kill the bridge holds no session for the client and the
    node's virtual channel no bus for it (an unread bus there queues every frame for the
    life of the node)."""
    sim = parse_config(yaml.safe_load(SIM_CFG.read_text(encoding="utf-8")), source=str(SIM_CFG))
    opts = driver_options(sim)["plant"]
    assert isinstance(opts, SimulatorOptions)
    host = PlantHost(opts.plant, opts.scenario, sim.sample_period, setpoints=opts.setpoints, step=opts.step)
    node = PlantCanNode(host, str(WB_DBC), bridge=("127.0.0.1", 0), speed=1.0)
    await node.start()
    clients: list[Proc] = []
    try:
        buses = can.interfaces.virtual.channels[node.channel]
        assert len(buses) == 1 and node.bridge_clients == 0  # the node's own bus
        client, _ = await asyncio.to_thread(stalled_client, node.url or "")
        clients.append(client)
        assert node.bridge_clients == 1 and len(buses) == 2
        client.kill()
        await wait_for(
            lambda: node.bridge_clients == 0 and len(buses) == 1, timeout=10, what="the session and its bus dropped"
        )
        assert len(await asyncio.to_thread(frames_from, node.url or "")) == 5
    finally:
        for client in clients:
            client.stop()
        await node.close()
