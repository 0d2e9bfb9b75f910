"""The Sparkplug B edge node as an observer of the run (``start_sparkplug``).

Each sample ``on_snapshot`` (in the control task) hands the Snapshot to the session's
publisher thread (``Session.offer``: a non-blocking put) and applies the DCMDs that
arrived since the last sample: each becomes an inbox command, validated, applied at the
next sample and audited like a DCS tag or a face write (``edge.commands``); a DCMD of a
metric not listed in ``sparkplug.commands`` is refused and audited. The runtime starts
it as it starts the face, through ``ControlSurface`` (no import of the runtime here).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from collections import deque

from edge.commands import Command, Kind, Outcome
from edge.config import AppConfig
from edge.face.surface import ControlSurface
from edge.snapshot import Snapshot
from edge.sparkplug.config import SparkplugConfig
from edge.sparkplug.metrics import LoopInfo, deadband_list, device_metrics, node_metrics
from edge.sparkplug.payload import Written
from edge.sparkplug.session import Session, SessionStatus

log = logging.getLogger("edge.sparkplug")

SOURCE = "sparkplug"
_KINDS = {"SP": Kind.SETPOINT, "MODE": Kind.MODE, "OUT": Kind.OUTPUT}
_MAX_WAITING = 1000  # DCMD metrics kept between two samples; more are dropped (a runaway host)


def loop_infos(cfg: AppConfig) -> list[LoopInfo]:
    """The loops as the metrics need them (units and limits from their tags)."""
    out = []
    for lp in cfg.loops:
        pv, o = cfg.tags.get(lp.pv), cfg.tags.get(lp.out)
        out.append(
            LoopInfo(
                lp.name,
                lp.pv,
                lp.sp if isinstance(lp.sp, str) else None,
                lp.out,
                pv.unit if pv is not None else None,
                pv.limits if pv is not None else None,
                o.unit if o is not None else None,
                lp.out_limits or (o.limits if o is not None and o.limits is not None else (math.nan, math.nan)),
            )
        )
    return out


class SparkplugNode:
    """The observer: see the module doc. ``status()`` is the session's, for tests and benchmarks."""

    def __init__(self, app: ControlSurface, cfg: SparkplugConfig) -> None:
        self.app = app
        self.cfg = cfg
        self.allowed = set(cfg.commands)
        loops = loop_infos(app.cfg)
        defs = device_metrics(loops, app.cfg.drivers)
        self._waiting: deque[Written] = deque()
        self._lock = threading.Lock()
        self.session = Session(
            cfg,
            node_metrics(),
            defs,
            deadband_list(defs, loops, cfg.deadband, cfg.deadbands),
            list(app.cfg.drivers),
            self._on_dcmd,
        )

    def start(self) -> None:
        self.session.start()

    def status(self) -> SessionStatus:
        return self.session.snapshot_status()

    # the publisher thread hands DCMDs over; the control task applies them
    def _on_dcmd(self, written: list[Written]) -> None:
        with self._lock:
            if len(self._waiting) + len(written) > _MAX_WAITING:
                log.error("sparkplug: %d DCMD metrics waiting; %d dropped", _MAX_WAITING, len(written))
                return
            self._waiting.extend(written)

    def on_snapshot(self, snap: Snapshot) -> None:
        # handed over when the control task next yields (after the other observers, when it
        # waits for the next deadline), so the publisher thread wakes while the sample is idle
        # and not while it runs (a woken thread takes the GIL at the sample's next blocking call)
        try:
            asyncio.get_running_loop().call_soon(self.session.offer, snap)
        except RuntimeError:  # no event loop (a test feeding Snapshots): at once
            self.session.offer(snap)
        if self._waiting:
            with self._lock:
                written, self._waiting = list(self._waiting), deque()
            self._commands(written, snap.t)

    def _commands(self, written: list[Written], t: float) -> None:
        refused: list[Outcome] = []
        for w in written:
            parts = w.name.split("/")
            kind = _KINDS.get(parts[-1]) if len(parts) == 3 and parts[0] == "Loops" else None
            if kind is None:
                log.warning(
                    "sparkplug: DCMD of %s refused: not a writable metric (%s)", w.name, w.problem or "read only"
                )
                continue
            value = w.value
            if kind is Kind.MODE and isinstance(value, str):
                value = value.upper()
            command = Command(kind, parts[1], value, SOURCE, user=self.cfg.primary_host, node=w.name)
            if w.name not in self.allowed:
                refused.append(
                    Outcome(command, False, None, value, f"DCMD of {w.name} is not enabled (sparkplug.commands)")
                )
            elif w.problem:
                refused.append(Outcome(command, False, None, value, w.problem))
            else:
                self.app.inbox.submit(command)
        if refused:
            self.app.operator.record(refused, t)

    def close(self) -> None:
        self.session.close()


def start_sparkplug(app: ControlSurface) -> SparkplugNode:
    """The edge node of ``app`` (its ``cfg.sparkplug``), connecting in the background and
    added to its observers. Bad credentials files are an EdgeError now, not later."""
    cfg = app.cfg.sparkplug
    assert cfg is not None
    node = SparkplugNode(app, cfg)
    node.start()
    app.observers.add(node)
    return node
