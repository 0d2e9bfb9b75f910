"""The simulated plant as a CAN node on a signal database (``edge sim serve --protocol can``).

It holds a ``sim.plant_host.PlantHost`` (the same plant and scenario as the in-process
simulator driver) and speaks the database's messages: it sends every message whose
sender is its node (``Plant`` in config/woodberry.dbc) and receives every message that
lists it as a receiver. A database signal serves the plant signal of the same name,
case-insensitively, with ``_Next`` for ``.next`` (``Y1`` is ``y1``, ``R1_Next`` is
``r1.next``, ``K`` the sample counter); a signal named ``State`` carries 0 waiting,
1 running, 2 finished; one named ``CmdAlive`` the alive counter of the last command the
plant took (in lockstep: the command this sample answers, so the driver's ``sync.echo``
tells a late answer from the current one); signals named ``Alive`` and ``CRC`` are the end-to-end counter and
CRC-8 SAE J1850 (``drivers.can_e2e``, the same code as the controller's driver).

Timing: every sent message repeats at its ``GenMsgCycleTime`` (in lockstep the message
with ``K`` repeats with the whole sample before it, so a controller that joins late
also gets a complete first sample). In scaled real time the
plant advances one sample every ``period / speed`` wall seconds and the repeats carry
the latest values. In **lockstep** it advances each time a command frame arrives (all
manipulated inputs in it) and at once sends every message, the one with ``K`` last, so
a controller that waits for ``K`` to change (the driver's ``sync`` option) sees exactly
that sample. All frames leave from the event loop, so a repeat and an answer never
race and the alive counters stay in order.

One writer: CAN frames carry no sender, so a second node sending the command message
is told from the controller only by the command's alive counter. A command whose counter
does not follow the last accepted one (a repeat, a jump) is refused and logged, so a
stray frame neither moves the plant's inputs nor, in lockstep, advances the plant a
sample; two commands in sequence from a new counter (a writer that restarted, a frame
lost on the bus) or the first after ``RESYNC_IDLE`` without commands are accepted again.
A command with an input outside the plant's declared limits is refused whole (the
database's range is wider than the plant's), before its counter is looked at, so it
does not take the writer's place in the sequence.

In lockstep, once the scenario is served (``max_samples``), the node sends its last
sample once (``State`` finished) and then falls silent: the plant will never advance
again, so a controller that joins then gets no frame, its receive timeouts make the
values BAD at its first samples and its loops fail safe, rather than control a frozen
plant. Commands are still taken (the safe outputs of the controller that ran the
scenario); ``edge sim serve`` exits ``--linger`` seconds after the last sample.

Across processes: python-can's ``virtual`` bus lives in one process. With
``bridge=(host, port)`` the node also runs a python-can-remote server (a websocket
bridge; loopback addresses only) that puts every client on the node's virtual channel,
so a controller in another process uses ``interface: remote, channel:
ws://127.0.0.1:PORT/``; so can ``python -m can.logger -i remote -c ws://...``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from typing import Any

from drivers.can_db import E2EOptions, MessageCodec, Recorder, load_database
from edge.errors import ConfigError
from sim.plant_host import Lockstep, PlantHost

log = logging.getLogger("edge.sim.can")

STATE_WAITING, STATE_RUNNING, STATE_FINISHED = 0, 1, 2

#: seconds without an accepted command after which any counter starts a new writer session
RESYNC_IDLE = 1.0
#: the plant name of the signal that echoes the last command's alive counter
CMD_ALIVE = "cmdalive"


class CommandSequence:
    """One command message's alive counter at the receiving node: which frames to accept.

    Accepted: the first frame, the successor of the last accepted counter (or one further
    for each frame lost on the way: ``lost`` is told of a frame that did not decode), the
    first frame after ``idle`` seconds without an accepted one, and the second of two
    frames in sequence from a new counter. Everything else (a repeat, a jump) is refused;
    unlike ``AliveCheck`` a refused frame does not move the expected counter, so one stray
    frame costs exactly one refusal and the writer's next frame is accepted."""

    def __init__(self, modulus: int, idle: float = RESYNC_IDLE) -> None:
        self.modulus = modulus
        self.idle = idle
        self.last: int | None = None  # the last accepted counter
        self.last_time = -math.inf
        self.pending: int | None = None  # the last refused counter (a possible new sequence)
        self.missing = 0  # frames that failed to decode since the last accepted one

    def lost(self) -> None:
        """A frame that did not decode (bad CRC, wrong length): its counter is unknown."""
        self.missing = min(self.missing + 1, self.modulus - 2)

    def accept(self, counter: int, now: float) -> tuple[bool, str]:
        """Whether to accept a frame with this counter; the reason if not."""
        last, pending = self.last, self.pending
        ahead = None if last is None else (counter - last) % self.modulus
        if last is None or now - self.last_time > self.idle or (ahead is not None and 1 <= ahead <= 1 + self.missing):
            ok = True
        elif pending is not None and counter == (pending + 1) % self.modulus:
            ok = True  # a new sequence confirmed by its second frame
        else:
            ok = False
        if ok:
            self.last, self.last_time, self.pending, self.missing = counter, now, None, 0
            return True, ""
        self.pending = counter
        assert last is not None  # a first frame is always accepted
        expected = (last + 1) % self.modulus
        what = "repeated" if counter == last else f"jumped {last} -> {counter} (expected {expected})"
        return False, f"alive counter {what}: a second writer, or a frame lost"

    def reset(self) -> None:
        self.last, self.pending, self.last_time, self.missing = None, None, -math.inf, 0


def plant_name(signal: str) -> str:
    """The plant signal a database signal serves: ``R1_Next`` -> ``r1.next``."""
    name = signal.lower()
    return name[:-5] + ".next" if name.endswith("_next") else name


def _e2e(message: Any) -> E2EOptions | None:
    names = {s.name for s in message.signals}
    counter = "Alive" if "Alive" in names else None
    crc = "CRC" if "CRC" in names else None
    return E2EOptions(counter=counter, crc=crc) if counter or crc else None


def check_loopback_host(host: str) -> str:
    import ipaddress

    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(f"host {host!r}: give a literal loopback address such as 127.0.0.1") from None
    if not ip.is_loopback:
        raise ConfigError(f"host {host!r} is not a loopback address; the bridge serves 127.0.0.1 only")
    return str(ip)


class PlantCanNode:
    """A PlantHost on a CAN bus (see the module docstring)."""

    def __init__(
        self,
        host: PlantHost,
        database: str,
        *,
        node: str = "Plant",
        interface: str = "virtual",
        channel: str | None = None,
        bus_options: dict[str, Any] | None = None,
        bridge: tuple[str, int] | None = None,
        lockstep: bool = False,
        speed: float = 1.0,
        record: str | None = None,
    ) -> None:
        try:
            db = load_database(database)
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self.host = host
        self.lockstep = Lockstep(host) if lockstep else None
        self.speed = float(speed)
        if not self.speed > 0:
            raise ConfigError("speed must be > 0")
        self.node = node
        self.interface = interface
        # a private virtual channel; the name ends in "can0" because recorders (BLF) read a
        # channel number from its trailing digits
        self.channel = channel or f"edge-plant-{id(self):x}-can0"
        self.bus_options = dict(bus_options or {})
        self.bridge = None if bridge is None else (check_loopback_host(bridge[0]), int(bridge[1]))
        self.record = record
        self.tx: list[MessageCodec] = []
        self.rx: dict[int, MessageCodec] = {}
        known = {*host.readable, "k", "state", CMD_ALIVE}
        for m in db.messages:
            if node in m.senders:
                codec = MessageCodec(m, _e2e(m))
                for s in m.signals:
                    if s.name not in (codec.counter, codec.crc) and plant_name(s.name) not in known:
                        raise ConfigError(
                            f"{database}: {m.name}.{s.name} matches no plant signal ({', '.join(sorted(known))})"
                        )
                self.tx.append(codec)
            elif node in m.receivers:
                codec = MessageCodec(m, _e2e(m))
                self.rx[m.frame_id] = codec
        if not self.tx:
            raise ConfigError(f"{database}: no message is sent by node {node!r}")
        inputs = {plant_name(s) for c in self.rx.values() for s in c.signals if s not in (c.counter, c.crc)}
        missing = set(host.manipulated) - inputs
        if missing:
            raise ConfigError(f"{database}: no message to node {node!r} carries {', '.join(sorted(missing))}")
        # the message with the sample counter goes last, so its arrival means the sample is complete
        self.tx.sort(key=lambda c: "K" in c.signals)
        self._alive = {fid: CommandSequence(c.modulus) for fid, c in self.rx.items() if c.counter}
        self.state = STATE_WAITING
        self.commands = 0
        self.command_alive = 0  # the alive counter of the last command taken (echoed as CmdAlive)
        self.rejected = 0
        self.frames_sent = 0
        self.last_command = time.monotonic()
        self._bus: Any = None
        self._notifier: Any = None
        self._writer: Any = None
        self._server: Any = None
        self._server_thread: threading.Thread | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self.port: int | None = None

    # ------------------------------------------------------------ values

    @property
    def k(self) -> int:
        return self.host.k

    @property
    def finished(self) -> bool:
        return self.host.finished

    def _value(self, signal: str) -> float:
        name = plant_name(signal)
        if name == "state":
            return float(self.state)
        if name == CMD_ALIVE:
            return float(self.command_alive)
        return self.host.value(name)

    def _send(self, codec: MessageCodec) -> None:
        import can

        values = {s: self._value(s) for s in codec.signals if s not in (codec.counter, codec.crc)}
        for s, v in values.items():  # a value outside its signal's range is sent clipped (logged once)
            sig = codec.signals[s]
            lo, hi = sig.minimum, sig.maximum
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                log.warning("%s.%s = %g outside [%s, %s]: clipped", codec.name, s, v, lo, hi)
                values[s] = min(max(v, lo if lo is not None else v), hi if hi is not None else v)
        frame = can.Message(
            arbitration_id=codec.frame_id,
            data=codec.encode(values),
            is_extended_id=codec.is_extended,
            is_fd=codec.is_fd,
        )
        try:
            self._bus.send(frame)
            self.frames_sent += 1
        except Exception as exc:
            log.warning("send %s: %s", codec.name, exc)

    def send_all(self) -> None:
        for codec in self.tx:
            self._send(codec)

    # ------------------------------------------------------------ receive

    def _on_frame(self, msg: Any) -> None:
        codec = self.rx.get(msg.arbitration_id)
        if codec is None or not msg.is_rx or msg.is_extended_id != codec.is_extended:
            return  # not a command (an extended 0x200 is not the standard 0x200)
        alive = self._alive.get(msg.arbitration_id)
        try:
            values = codec.decode(msg.data)
        except ValueError as exc:
            self.rejected += 1
            if alive is not None:
                alive.lost()
            log.warning("command %s refused: %s", codec.name, exc)
            return
        inputs = {plant_name(s): v for s, v in values.items() if plant_name(s) in self.host.manipulated}
        try:
            for name, v in inputs.items():  # the plant's declared limits (the database's range is wider)
                self.host.check_input(name, v)
        except ValueError as exc:
            self.rejected += 1
            log.warning("command %s refused: %s", codec.name, exc)
            return
        if alive is not None and codec.counter is not None:
            ok, detail = alive.accept(int(values[codec.counter]), time.monotonic())
            if not ok:
                self.rejected += 1
                log.warning("command %s refused: %s", codec.name, detail)
                return
        for name, v in inputs.items():
            self.host.set_input(name, v)
        written = list(inputs)
        self.commands += 1
        if codec.counter is not None:
            self.command_alive = int(values[codec.counter])
        self.last_command = time.monotonic()
        if self.state == STATE_WAITING:
            self.state = STATE_RUNNING
        if self.lockstep is not None and not self.host.finished and self.lockstep.written(written):
            if self.host.finished:
                self.state = STATE_FINISHED
            self.send_all()

    # ------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Open the bus (and the bridge), start the repeats and, in real time, the plant clock."""
        import can

        loop = asyncio.get_running_loop()
        for seq in self._alive.values():  # a node that comes back takes any writer's next command
            seq.reset()
        kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel, **self.bus_options}
        if self.record:
            kwargs["receive_own_messages"] = True
        try:
            self._bus = can.Bus(**kwargs)
        except Exception as exc:
            raise ConfigError(f"cannot open {self.interface} bus {self.channel!r}: {exc}") from exc
        listeners: list[Any] = [lambda msg: loop.call_soon_threadsafe(self._on_frame, msg)]
        if self.record:
            try:
                self._writer = Recorder(self.record)
            except Exception as exc:
                self._bus.shutdown()
                raise ConfigError(f"cannot record to {self.record!r}: {exc}") from exc
            listeners.append(self._writer)
        self._notifier = can.Notifier(self._bus, listeners, timeout=0.2)
        if self.bridge is not None:
            self._start_bridge()
        self.send_all()
        for codec in self.tx:
            if codec.cycle_time:
                self._tasks.append(asyncio.create_task(self._repeat(codec)))
        if self.lockstep is None:
            self._tasks.append(asyncio.create_task(self._real_time()))

    def _start_bridge(self) -> None:
        """python-can-remote's server on a loopback address: each client gets a bus on the
        node's virtual channel (its own bus settings cannot override the server's); a
        client that vanishes just leaves (``sim.can_bridge``)."""
        from sim.can_bridge import BridgeServer

        assert self.bridge is not None
        logging.getLogger("can_remote").setLevel(logging.WARNING)
        host, port = self.bridge
        port = self.port or port  # a restart listens where the first start did
        try:
            self._server = BridgeServer(host, port, interface=self.interface, channel=self.channel, **self.bus_options)
        except OSError as exc:
            raise ConfigError(f"cannot listen on {host}:{port}: {exc}") from exc
        self.port = int(self._server.server_port)
        self._server_thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True
        )
        self._server_thread.start()

    @property
    def bridge_clients(self) -> int:
        """How many clients the bridge is serving now (0 without a bridge)."""
        return 0 if self._server is None else len(self._server.clients)

    @property
    def url(self) -> str | None:
        return None if self.bridge is None else f"ws://{self.bridge[0]}:{self.port}/"

    async def _repeat(self, codec: MessageCodec) -> None:
        assert codec.cycle_time
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            due += codec.cycle_time
            await asyncio.sleep(max(0.0, due - loop.time()))
            if self.lockstep is not None and self.host.finished:
                return  # the scenario is served: silent, so a late controller times out at once
            if self.lockstep is not None and "K" in codec.signals:
                self.send_all()  # in lockstep a K frame always follows its whole sample
            else:
                self._send(codec)

    async def _real_time(self) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time()
        while not self.host.finished:
            due += self.host.period / self.speed
            await asyncio.sleep(max(0.0, due - loop.time()))
            self.host.advance()
        self.state = STATE_FINISHED

    async def close(self) -> None:
        """Close the bus and the bridge; the plant is kept, so ``start`` brings the same
        plant back (on the same port), as a node that was power-cycled with its process."""
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        if self._server is not None:
            server, self._server = self._server, None
            await asyncio.to_thread(server.shutdown)
            server.server_close()
            for client in list(server.clients):  # end the clients' sessions: they see the bus go
                try:
                    client.close()
                except Exception:
                    pass
        if self._notifier is not None:
            notifier, self._notifier = self._notifier, None
            await asyncio.to_thread(notifier.stop, 1.0)
        if self._bus is not None:
            bus, self._bus = self._bus, None
            bus.shutdown()
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()


def describe(node: PlantCanNode) -> str:
    """The served messages, for the console and the docs."""
    lines = ["dir  id     cycle   message            signals"]
    for c in node.tx:
        lines.append(f"tx   0x{c.frame_id:03X}  {_cycle(c)}  {c.name:<18} {', '.join(c.signals)}")
    for c in node.rx.values():
        lines.append(f"rx   0x{c.frame_id:03X}  {_cycle(c)}  {c.name:<18} {', '.join(c.signals)}")
    return "\n".join(lines)


def _cycle(c: MessageCodec) -> str:
    return f"{c.cycle_time * 1000:>4.0f} ms" if c.cycle_time else "  event"
