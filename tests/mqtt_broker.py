"""A real Mosquitto broker for the Sparkplug tests, and a plain paho subscriber decoding every payload.

The broker listens on 127.0.0.1 on a free port with a generated config (anonymous,
persistence off); ``start`` returns once it accepts connections, ``stop`` ends it by PID
(``kill=True``: SIGKILL, a crash). The subscriber parses each payload from its bytes with
the generated protobuf class, a different path from the encoder's field-by-field filling.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from procs import stop_process

MOSQUITTO = shutil.which("mosquitto") or next(
    (p for p in ("/usr/sbin/mosquitto", "/usr/bin/mosquitto") if Path(p).exists()), None
)
needs_mosquitto = pytest.mark.skipif(
    MOSQUITTO is None, reason="mosquitto is not installed (apt-get install mosquitto; .ci/run installs it)"
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(condition: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``condition`` until true, at most ``timeout`` seconds (then fail naming ``what``)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.01)


class Broker:
    def __init__(self, folder: Path, port: int | None = None, extra: str = "", anonymous: bool = True) -> None:
        """``extra``: more config lines for the listener (password_file, cafile, certfile, ...)."""
        assert MOSQUITTO is not None
        self.port = port or free_port()
        self.conf = folder / "mosquitto.conf"
        allow = "true" if anonymous else "false"
        if extra and os.geteuid() == 0:  # as root mosquitto drops to user mosquitto, who cannot read tmp_path
            extra = "user root\n" + extra
        self.conf.write_text(
            f"listener {self.port} 127.0.0.1\nallow_anonymous {allow}\npersistence false\n{extra}",
            encoding="utf-8",
        )
        self.log = folder / "mosquitto.log"
        self.proc: subprocess.Popen[str] | None = None

    def start(self, timeout: float = 10.0) -> None:
        with self.log.open("a") as log:
            self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=log, stderr=log, text=True)
        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"mosquitto exited: {self.log.read_text()[-2000:]}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                if time.monotonic() > deadline:
                    raise AssertionError(f"mosquitto not accepting on {self.port} after {timeout:g} s") from None
                time.sleep(0.02)

    def stop(self, kill: bool = False) -> None:
        if self.proc is None:
            return
        if kill:
            self.proc.kill()
            self.proc.wait(timeout=10)
        else:
            stop_process(self.proc)
        self.proc = None


@dataclass
class Message:
    topic: str
    kind: str  # NBIRTH, DDATA, ...
    payload: Any  # the decoded Payload, or the raw bytes of a STATE message
    raw: bytes = b""  # the bytes as received


class Subscriber:
    """Subscribes to ``spBv1.0/#`` and decodes each payload; optionally acts as the primary host."""

    def __init__(self, port: int, primary_host: str | None = None) -> None:
        import paho.mqtt.client as mqtt

        self.messages: list[Message] = []
        self.lock = threading.Lock()
        self.subscribed = threading.Event()
        self.primary_host = primary_host
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"test-host-{port}")
        self.client.on_connect = self._on_connect
        self.client.on_subscribe = self._on_subscribe
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(1, 1)
        self.client.connect_async("127.0.0.1", port, keepalive=5)
        self.client.loop_start()

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any, properties: Any) -> None:
        self.subscribed.clear()
        client.subscribe("spBv1.0/#", qos=1)

    def _on_subscribe(self, client: Any, userdata: Any, mid: Any, reasons: Any, properties: Any) -> None:
        if self.primary_host is not None:
            client.publish(
                f"spBv1.0/STATE/{self.primary_host}", b'{"online": true, "timestamp": 0}', qos=1, retain=True
            )
        self.subscribed.set()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        from edge.sparkplug.sparkplug_b_pb2 import Payload

        parts = msg.topic.split("/")
        kind = parts[2] if parts[1] != "STATE" else "STATE"
        raw = bytes(msg.payload)
        decoded: Any = raw if kind == "STATE" else Payload.FromString(raw)
        with self.lock:
            self.messages.append(Message(msg.topic, kind, decoded, raw))

    def of(self, *kinds: str) -> list[Message]:
        with self.lock:
            return [m for m in self.messages if m.kind in kinds]

    def publish(self, topic: str, data: bytes) -> None:
        self.client.publish(topic, data, qos=0).wait_for_publish(timeout=5)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
