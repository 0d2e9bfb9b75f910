"""The MQTT session of the edge node: its own threads, so a dead or slow broker costs the
control loop nothing.

Two threads beside the control task: paho's network loop (``loop_start``: connect,
reconnect with back-off, keep-alive, callbacks) and the publisher (``Session._run``),
which owns every publish and the Sparkplug state (bdSeq, seq, what was last reported,
the store-and-forward buffer). The control task only calls ``offer(snapshot)``: a
``put_nowait`` into a bounded queue, counted as dropped when full, never a wait.

Sparkplug rules kept here (specification 3.0):

* bdSeq: 0 at start, +1 (mod 256) for every new MQTT connection; the will (NDEATH) is set
  before each connect with the bdSeq that connection's NBIRTH carries.
* seq: NBIRTH 0, then +1 (mod 256) for each DBIRTH, NDATA, DDATA of the node.
* births only when connected and (with ``primary_host``) the host's
  ``spBv1.0/STATE/<host>`` says online; until then samples go to the buffer.
* after a birth the buffer is replayed in order, oldest first, as DDATA with
  ``is_historical`` and the samples' own timestamps; samples beyond ``max_messages`` (the
  oldest) or older than ``max_age`` are dropped and counted (``Store/Dropped``).
* NCMD ``Node Control/Rebirth`` true: NBIRTH + DBIRTH again (same bdSeq, seq from 0).
* DCMD: decoded here, handed to ``on_dcmd`` (the observer applies it in the control task).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from edge.errors import EdgeError
from edge.snapshot import Snapshot
from edge.sparkplug import payload
from edge.sparkplug.config import SparkplugConfig
from edge.sparkplug.metrics import Exceptions, MetricDef, Value, sample_values

log = logging.getLogger("edge.sparkplug")

NAMESPACE = "spBv1.0"
_EVENTS_MAX = 1000  # commands waiting for the publisher; more are dropped (a runaway host)
_CLOSE_BUDGET = 3.0  # seconds close() may take: flush, DDEATH / NDEATH, disconnect


@dataclass
class SessionStatus:
    """What the session has done, for tests, the benchmark and NDATA ``Store/*``."""

    connected: bool = False
    host_online: bool = False
    born: bool = False  # births published on this connection (data flows)
    bd_seq: int = 0
    connects: int = 0
    births: int = 0
    published: int = 0  # DDATA published live
    replayed: int = 0  # DDATA published from the buffer
    buffered: int = 0  # samples in the buffer now
    dropped: int = 0  # buffer full, too old, or the publisher's queue full
    queue_dropped: int = 0


def read_password(cfg: SparkplugConfig) -> str | None:
    """The broker password from ``password_file`` (first line) or ``password_env``."""
    if cfg.password_file is not None:
        try:
            with open(cfg.password_file, encoding="utf-8") as fh:
                return fh.readline().rstrip("\r\n")
        except OSError as exc:
            raise EdgeError(f"sparkplug.password_file {cfg.password_file}: {exc.strerror or exc}") from None
    if cfg.password_env is not None:
        value = os.environ.get(cfg.password_env)
        if value is None:
            raise EdgeError(f"sparkplug.password_env: environment variable {cfg.password_env} is not set")
        return value
    return None


class Session:
    """One edge node's MQTT session and publisher thread (see the module doc)."""

    def __init__(
        self,
        cfg: SparkplugConfig,
        node_defs: Sequence[MetricDef],
        device_defs: Sequence[MetricDef],
        deadbands: Sequence[float],
        drivers: Sequence[str],
        on_dcmd: Callable[[list[payload.Written]], None],
    ) -> None:
        try:
            import paho.mqtt.client as mqtt
        except ImportError:
            raise EdgeError(
                "the sparkplug block needs paho-mqtt and protobuf: pip install -c constraints.txt -e '.[sparkplug]'"
            ) from None

        self.cfg = cfg
        self.node_defs, self.device_defs = list(node_defs), list(device_defs)
        self.drivers = list(drivers)
        self.on_dcmd = on_dcmd
        g, n, d = cfg.group_id, cfg.edge_node_id, cfg.device_id
        self.topic = {kind: f"{NAMESPACE}/{g}/{kind}/{n}" for kind in ("NBIRTH", "NDEATH", "NDATA", "NCMD")} | {
            kind: f"{NAMESPACE}/{g}/{kind}/{n}/{d}" for kind in ("DBIRTH", "DDEATH", "DDATA", "DCMD")
        }
        self.state_topic = f"{NAMESPACE}/STATE/{cfg.primary_host}" if cfg.primary_host else None
        self.by_alias = {m.alias: m for m in [*self.node_defs, *self.device_defs]}
        self.by_name = {m.name: m for m in [*self.node_defs, *self.device_defs]}
        self.status = SessionStatus(host_online=cfg.primary_host is None)
        self._lock = threading.Lock()  # status, shared by paho's thread, the publisher and readers
        self._samples: queue.Queue[Snapshot | None] = queue.Queue(maxsize=cfg.queue)
        self._events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._exceptions = Exceptions(deadbands)
        self._latest: list[Value] | None = None
        # store-and-forward: (sample time ms, the DDATA already encoded as historical, seq set at replay);
        # bytes rather than objects, so a long outage adds little for the garbage collector
        self._store: deque[tuple[int, bytes]] = deque()
        self._seq = 0
        self._node_reported: tuple[int, int] | None = None
        self._stopping = False
        self._thread: threading.Thread | None = None

        client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=cfg.client_id or f"edge-{g}-{n}",
            protocol=mqtt.MQTTv311,
            clean_session=True,
        )
        if cfg.username is not None:
            client.username_pw_set(cfg.username, read_password(cfg))
        if cfg.tls is not None:
            import ssl

            try:
                client.tls_set(
                    ca_certs=cfg.tls.ca_file,
                    certfile=cfg.tls.cert_file,
                    keyfile=cfg.tls.key_file,
                    cert_reqs=ssl.CERT_REQUIRED,
                )
            except (OSError, ssl.SSLError, ValueError) as exc:
                raise EdgeError(f"sparkplug.tls: {exc}") from None
            client.tls_insecure_set(cfg.tls.insecure)
        client.reconnect_delay_set(1, max(1, int(cfg.reconnect_max)))
        # a broker that stops reading (frozen, a full link) must not grow paho's own queue without bound:
        # past this many messages publish() refuses and the sample goes to the store-and-forward buffer
        client.max_queued_messages_set(cfg.queue)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        self._set_will(client, 0)
        self.client = client

    # ------------------------------------------------------------ the control task's side

    def start(self) -> None:
        """Connect in the background (a broker that is down is not an error: the buffer fills)."""
        self._thread = threading.Thread(target=self._run, name="edge-sparkplug", daemon=True)
        self._thread.start()
        self.client.connect_async(self.cfg.host, self.cfg.port, keepalive=int(self.cfg.keepalive))
        self.client.loop_start()
        log.info(
            "sparkplug edge node %s/%s (device %s) -> %s:%d",
            self.cfg.group_id,
            self.cfg.edge_node_id,
            self.cfg.device_id,
            self.cfg.host,
            self.cfg.port,
        )

    def offer(self, snap: Snapshot) -> None:
        """Hand a sample to the publisher; never blocks (a full queue drops it, counted)."""
        try:
            self._samples.put_nowait(snap)
        except queue.Full:
            with self._lock:
                self.status.queue_dropped += 1
                self.status.dropped += 1

    def snapshot_status(self) -> SessionStatus:
        with self._lock:
            return SessionStatus(**vars(self.status))

    def close(self) -> None:
        """Flush what is queued (bounded in time), publish DDEATH and NDEATH, disconnect."""
        if self._thread is None:
            return
        self._stopping = True
        try:
            self._samples.put(None, timeout=_CLOSE_BUDGET)
        except queue.Full:
            pass
        self._thread.join(timeout=_CLOSE_BUDGET)
        self._thread = None
        try:
            if self.snapshot_status().connected:
                ms = _now_ms()
                self.client.publish(self.topic["DDEATH"], payload.data([], self._next_seq(), ms), qos=0)
                info = self.client.publish(self.topic["NDEATH"], payload.death(self.status.bd_seq, ms), qos=1)
                info.wait_for_publish(timeout=1.0)
            self.client.disconnect()
        finally:
            self.client.loop_stop()

    # ------------------------------------------------------------ paho's thread

    def _set_will(self, client: Any, bd_seq: int) -> None:
        client.will_set(self.topic["NDEATH"], payload.death(bd_seq, _now_ms()), qos=1, retain=False)

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        if reason.is_failure:
            log.warning("sparkplug: broker %s:%d refused the connection: %s", self.cfg.host, self.cfg.port, reason)
            return
        subs = [(self.topic["NCMD"], 0), (self.topic["DCMD"], 0)]
        if self.state_topic is not None:
            subs.append((self.state_topic, 1))
        client.subscribe(subs)
        with self._lock:
            self.status.connected = True
            self.status.connects += 1
            self.status.host_online = self.state_topic is None
        log.info("sparkplug: connected to %s:%d (bdSeq %d)", self.cfg.host, self.cfg.port, self.status.bd_seq)
        self._events.put(("connected", None))

    def _on_disconnect(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        with self._lock:
            was = self.status.connected
            self.status.connected = False
            self.status.born = False
            if was:  # the next connection is a new session: its will carries the next bdSeq
                self.status.bd_seq = (self.status.bd_seq + 1) % 256
            bd_seq = self.status.bd_seq
        if was:
            self._set_will(client, bd_seq)
            if not self._stopping:
                log.warning("sparkplug: lost the broker (%s); buffering", reason)

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        if self._events.qsize() >= _EVENTS_MAX:
            log.error("sparkplug: %d commands waiting; %s dropped", _EVENTS_MAX, msg.topic)
            return
        if msg.topic == self.state_topic:
            try:
                online = bool(json.loads(msg.payload.decode("utf-8")).get("online"))
            except (ValueError, AttributeError):
                log.warning("sparkplug: unreadable STATE from %s: %r", self.cfg.primary_host, msg.payload[:80])
                return
            self._events.put(("state", online))
        elif msg.topic == self.topic["NCMD"]:
            self._events.put(("ncmd", bytes(msg.payload)))
        elif msg.topic == self.topic["DCMD"]:
            self._events.put(("dcmd", bytes(msg.payload)))

    # ------------------------------------------------------------ the publisher thread

    def _run(self) -> None:
        while True:
            self._handle_events()
            try:
                snap = self._samples.get(timeout=0.05)
            except queue.Empty:
                continue
            if snap is None:
                self._handle_events()
                return
            self._sample(snap)
            self._report_node()

    def _handle_events(self) -> None:
        while True:
            try:
                kind, arg = self._events.get_nowait()
            except queue.Empty:
                break
            if kind == "connected":
                if not self.snapshot_status().born:  # the first sample may have birthed already
                    self._maybe_birth()
            elif kind == "state":
                with self._lock:
                    self.status.host_online = arg
                    born = self.status.born
                if arg and not born:
                    self._maybe_birth()
                elif not arg and born:
                    log.warning("sparkplug: primary host %s offline: holding data", self.cfg.primary_host)
                    with self._lock:
                        self.status.born = False
            elif kind == "ncmd":
                self._ncmd(arg)
            elif kind == "dcmd":
                try:
                    written = payload.commands(arg, self.by_alias, self.by_name)
                except ValueError as exc:
                    log.warning("sparkplug: DCMD refused: %s", exc)
                    continue
                self.on_dcmd(written)

    def _ncmd(self, raw: bytes) -> None:
        try:
            written = payload.commands(raw, self.by_alias, self.by_name)
        except ValueError as exc:
            log.warning("sparkplug: NCMD refused: %s", exc)
            return
        for w in written:
            if w.name == "Node Control/Rebirth" and w.value is True:
                log.info("sparkplug: rebirth asked by NCMD")
                with self._lock:
                    self.status.born = False
                self._maybe_birth()
            else:
                log.warning("sparkplug: NCMD %s not supported (%s)", w.name, w.problem or "not writable")

    def _next_seq(self) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) % 256
        return seq

    def _publish(self, kind: str, data: bytes) -> bool:
        info = self.client.publish(self.topic[kind], data, qos=0)
        return bool(info.rc == 0)

    def _ready(self) -> bool:
        with self._lock:
            return self.status.connected and self.status.host_online

    def _maybe_birth(self) -> None:
        """NBIRTH, DBIRTH with the latest values, then the buffer replayed as historical DDATA."""
        if not self._ready() or self._latest is None:
            return  # no sample yet: the first sample births
        ms = _now_ms()
        with self._lock:
            bd_seq, st = self.status.bd_seq, self.status
            node_values: list[Value] = [bd_seq, False, st.buffered, st.dropped]
        self._seq = 0
        ok = self._publish("NBIRTH", payload.birth(self.node_defs, node_values, self._next_seq(), ms))
        ok = ok and self._publish("DBIRTH", payload.birth(self.device_defs, self._latest, self._next_seq(), ms))
        if not ok:
            return
        self._exceptions.reset(self._latest)
        self._node_reported = (st.buffered, st.dropped)
        with self._lock:
            self.status.born = True
            self.status.births += 1
        self._replay()

    def _replay(self) -> None:
        oldest = _now_ms() - int(self.cfg.buffer.max_age * 1000)
        while self._store:
            ms, data = self._store[0]
            if ms < oldest:
                self._store.popleft()
                with self._lock:
                    self.status.dropped += 1
                    self.status.buffered = len(self._store)
                continue
            if not self._publish("DDATA", payload.with_seq(data, self._next_seq())):
                with self._lock:
                    self.status.born = False
                return  # lost the broker again: the rest stays buffered
            self._store.popleft()
            with self._lock:
                self.status.replayed += 1
                self.status.buffered = len(self._store)

    def _sample(self, snap: Snapshot) -> None:
        values = sample_values(snap, self.drivers)
        self._latest = values
        ms = int(snap.wall_time * 1000) if snap.wall_time else _now_ms()
        with self._lock:
            born = self.status.born
        if not born and self._ready():
            self._maybe_birth()  # the first sample, or a birth the connection could not make yet
            with self._lock:
                born = self.status.born
            if born:
                return  # the DBIRTH carried this sample
        changes = [payload.Change(self.device_defs[i], values[i]) for i in self._exceptions.changes(values)]
        if born and self._publish("DDATA", payload.data(changes, self._next_seq(), ms)):
            with self._lock:
                self.status.published += 1
            return
        self._store.append((ms, payload.data(changes, 0, ms, historical=True)))
        dropped = 0
        while len(self._store) > self.cfg.buffer.max_messages:
            self._store.popleft()
            dropped += 1
        with self._lock:
            self.status.born = False if born else self.status.born
            self.status.dropped += dropped
            self.status.buffered = len(self._store)

    def _report_node(self) -> None:
        """NDATA ``Store/Buffered`` and ``Store/Dropped`` when they changed since last reported."""
        with self._lock:
            born, now = self.status.born, (self.status.buffered, self.status.dropped)
        if not born or now == self._node_reported:
            return
        defs = {m.name: m for m in self.node_defs}
        changes = [
            payload.Change(defs["Store/Buffered"], now[0]),
            payload.Change(defs["Store/Dropped"], now[1]),
        ]
        if self._publish("NDATA", payload.data(changes, self._next_seq(), _now_ms())):
            self._node_reported = now


def _now_ms() -> int:
    return int(time.time() * 1000)
