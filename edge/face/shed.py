"""The DCS heartbeat and what the loops do when it stops (``face.heartbeat``, ``face.shed``).

The DCS proves it is alive by changing a counter: the face node ``Health.DcsHeartbeat``
(source ``node``) or a tag read through any driver (source ``tag``). The watch runs in
the control task on each Snapshot, on the run's clock (``snap.t``): unchanged for
``shed_after`` (counted from the start of the run until a first change) -> every loop
sheds with its ``on_shed``: ``hold`` (MAN at the last output), ``value`` (MAN at the
configured value) or ``handback`` (MAN, and the edge stops writing the output: the DCS
owns it, as a DCS block sheds from remote cascade). The first change afterwards
restores: handed-back outputs are written again, and with ``on_restore: auto`` a loop
that was in AUTO goes back to AUTO (bumpless: the PID starts from the held output);
``wait`` leaves it in MAN for an operator. Every mode change is an inbox command (source
``face shed``), so it is applied at the next sample and audited like any other.
"""

from __future__ import annotations

import logging
from typing import Any

from edge.commands import Command, Kind
from edge.face.config import FaceConfig, ShedConfig
from edge.face.surface import ControlSurface
from edge.snapshot import Snapshot

log = logging.getLogger("edge.face")
SOURCE = "face shed"


class ShedWatch:
    def __init__(self, app: ControlSurface, cfg: FaceConfig) -> None:
        assert cfg.heartbeat is not None
        self.app = app
        self.hb = cfg.heartbeat
        self.rules = {lp.name: cfg.shed.get(lp.name, ShedConfig()) for lp in app.loops}
        self.shed = False
        self.sheds = 0  # how many times the heartbeat was lost
        self._value: Any = None
        self.written: Any = None  # the latest value the DCS wrote on the face node (published back)
        self._since: float | None = None  # run time of the last change
        self._before: dict[str, str] = {}  # loop -> requested mode before the shed
        limits = app.cfg.tags[self.hb.write_tag].limits if self.hb.write_tag is not None else None
        # the counter wraps below the tag's upper limit (and below 2**15: any register holds it)
        self._wrap = max(2, min(2**15, int(limits[1]) + 1 if limits is not None else 2**15))

    def dcs_wrote(self, value: Any) -> None:
        """The DCS wrote the face's heartbeat node (the server task)."""
        self.written = value

    def is_shed(self, loop: str) -> bool:
        return self.shed

    def observe(self, snap: Snapshot) -> None:
        if self.hb.write_tag is not None:  # the edge's own counter, written with the next sample's outputs
            self.app.extra_outputs[self.hb.write_tag] = float((snap.k + 1) % self._wrap)
        if self.hb.source == "tag":
            assert self.hb.tag is not None
            state = snap.tags.get(self.hb.tag)
            value = state.value if state is not None and state.quality.value == "GOOD" else None
        else:
            value = self.written
        changed = value is not None and value != self._value
        if self._since is None or changed:
            self._since = snap.t
        self._value = value if value is not None else self._value
        if changed and self.shed:
            self._restore(snap)
        elif not self.shed and snap.t - self._since >= self.hb.shed_after:
            self._shed(snap)

    def _submit(self, kind: Kind, loop: str, value: Any) -> None:
        self.app.inbox.submit(Command(kind, loop, value, SOURCE, None, "Health.DcsHeartbeat"))

    def _shed(self, snap: Snapshot) -> None:
        self.shed = True
        self.sheds += 1
        log.warning("face: DCS heartbeat unchanged for %.6g s: the loops shed", snap.t - (self._since or 0.0))
        for lp, lc in zip(snap.loops, self.app.loops):
            rule = self.rules[lp.name]
            self._before[lp.name] = lp.requested_mode
            self._submit(Kind.MODE, lp.name, "MAN")
            if rule.on_shed == "value":
                self._submit(Kind.OUTPUT, lp.name, rule.value)
            elif rule.on_shed == "handback":
                self.app.handed_back.add(lc.out)

    def _restore(self, snap: Snapshot) -> None:
        self.shed = False
        log.warning("face: DCS heartbeat back: the loops restore")
        for lc in self.app.loops:
            self.app.handed_back.discard(lc.out)
            if self.rules[lc.name].on_restore == "auto" and self._before.get(lc.name) == "AUTO":
                self._submit(Kind.MODE, lc.name, "AUTO")
        self._before.clear()
