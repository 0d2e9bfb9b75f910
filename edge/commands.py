"""The command inbox: the one way an operator's request reaches the controller.

Set-points, MAN/AUTO, manual outputs, the release of a loop waiting in INIT, the network
on / frozen / off and learning on / off arrive from several sources (a DCS tag, the command line, a server face with a
user name). Each is a ``Command``; the inbox queues them and the runtime applies them
at the start of the next sample, in arrival order, through ``OperatorState.apply``:
each is validated (known loop, value finite and within limits, allowed in this state),
applied or refused, and logged as one audit line (source, user, what, old, new,
accepted or why not) on the ``edge.audit`` logger and, when configured, as a JSON line
in the audit file.

Operator tags are turned into commands by ``TagCommandSource``: on a *change* of the
tag's value (and once at the first good reading for MAN/AUTO and the manual output, so
the DCS's state is taken at start). The network tags act on changes only, so an
automatic switch-off on a fault is not undone by a tag that merely stays at 1.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from drivers.base import Reading

log = logging.getLogger("edge.commands")
audit_log = logging.getLogger("edge.audit")

MAX_PENDING = 1000  # commands queued between two samples; more are refused (a runaway source)


class Kind(str, Enum):
    SETPOINT = "setpoint"  # value: float
    MODE = "mode"  # value: "AUTO" | "MAN"
    OUTPUT = "output"  # value: float, the MAN output
    NETWORK = "network"  # value: "on" | "frozen" | "off"
    LEARNING = "learning"  # value: True | False
    TUNING = "tuning"  # value: (name, float), name kc | ti | td (ti, td in seconds)
    RELEASE = "release"  # value: None (start from initial_output / the last output) | float (start from it)


@dataclass(frozen=True)
class Command:
    kind: Kind
    target: str  # a loop name; "network" for NETWORK and LEARNING
    value: Any
    source: str  # "tag mode_top", "command line", "face"
    user: str | None = None
    node: str | None = None  # the server node written, when the command came from a face


@dataclass(frozen=True)
class Outcome:
    command: Command
    accepted: bool
    old: Any
    new: Any
    reason: str = ""


@dataclass(frozen=True)
class LoopLimits:
    name: str
    out_limits: tuple[float, float]
    sp_tag: str | None  # the loop's setpoint comes from this tag (remote); None: a local constant


class NetworkControl:
    """What the inbox may do to the neural controller (implemented by the runtime's wiring)."""

    def state(self) -> str:  # OFF | FROZEN | LEARNING
        raise NotImplementedError

    def set_network(self, value: str, reason: str) -> None:
        raise NotImplementedError

    def set_learning(self, learning: bool, reason: str) -> None:
        raise NotImplementedError


class TuningControl:
    """What the inbox may do to a loop's PID tunings (implemented by the runtime's wiring)."""

    def get(self, loop: int) -> dict[str, float]:  # kc, ti, td
        raise NotImplementedError

    def set(self, loop: int, name: str, value: float) -> None:
        """Change one tuning bumplessly (edge.pid: the integral absorbs the change)."""
        raise NotImplementedError


class StartupControl:
    """What the inbox may do to a loop waiting in INIT (implemented by the runtime's wiring)."""

    def waiting(self, loop: int) -> bool:
        """The loop is in INIT: it writes nothing until initialised."""
        raise NotImplementedError

    def release(self, loop: int, output: float | None) -> None:
        """Start the loop at the next sample from ``output``, or None: from its PID's output."""
        raise NotImplementedError


class CommandInbox:
    """A bounded queue of commands, drained once per sample by the runtime."""

    def __init__(self) -> None:
        self._queue: deque[Command] = deque()
        self.dropped = 0

    def submit(self, command: Command) -> bool:
        """Queue a command for the next sample; False (and logged) when the queue is full."""
        if len(self._queue) >= MAX_PENDING:
            self.dropped += 1
            log.error("command inbox full: %s from %s dropped", command.kind.value, command.source)
            return False
        self._queue.append(command)
        return True

    def drain(self) -> list[Command]:
        out = list(self._queue)
        self._queue.clear()
        return out


class OperatorState:
    """Per-loop operator state (requested mode, manual output, local setpoint) and the
    rules commands are checked against."""

    def __init__(
        self,
        loops: Sequence[LoopLimits],
        initial_manual: Sequence[bool],
        initial_sp: Sequence[float | None],
        network: NetworkControl | None = None,
        audit_file: str | Path | None = None,
        tunings: TuningControl | None = None,
        startup: StartupControl | None = None,
    ) -> None:
        self.loops = list(loops)
        self.index = {lp.name: i for i, lp in enumerate(self.loops)}
        self.manual = list(initial_manual)
        self.manual_output = [math.nan] * len(self.loops)
        self.local_sp: list[float | None] = list(initial_sp)
        self.network = network
        self.tunings = tunings
        self.startup = startup
        self.audit_file = Path(audit_file) if audit_file is not None else None
        self.history: deque[Outcome] = deque(maxlen=100)  # the last outcomes, for a face or a test

    def apply(self, commands: Sequence[Command], t: float) -> list[Outcome]:
        outcomes = [self._apply(c) for c in commands]
        self.record(outcomes, t)
        return outcomes

    def record(self, outcomes: Sequence[Outcome], t: float) -> None:
        """Audit outcomes decided elsewhere too (a face refusing a write at write time)."""
        for outcome in outcomes:
            self._audit(outcome, t)
            self.history.append(outcome)

    def record_login(
        self, user: str | None, client: str, channel: str, token: str, reason: str, t: float, *, endpoint: str = ""
    ) -> None:
        """A refused login or session of a face (bad password, unknown user, a token type it
        does not take, an insecure channel): one audit line, like a refused command."""
        audit_log.info(
            "source=face user=%s login client=%s endpoint=%s channel=%s token=%s: refused: %s",
            user or "-",
            client,
            endpoint or "-",
            channel,
            token,
            reason,
        )
        record = {
            "time": time.time(),
            "run_time_s": t,
            "source": "face",
            "user": user,
            "what": "login",
            "client": client,
            "endpoint": endpoint,
            "channel": channel,
            "token": token,
            "accepted": False,
            "reason": reason,
        }
        self._append(record)

    def _apply(self, c: Command) -> Outcome:
        if c.kind in (Kind.NETWORK, Kind.LEARNING):
            return self._apply_network(c)
        i = self.index.get(c.target)
        if i is None:
            return Outcome(c, False, None, c.value, f"no loop named {c.target!r}")
        loop = self.loops[i]
        if c.kind is Kind.MODE:
            old = "MAN" if self.manual[i] else "AUTO"
            if c.value not in ("AUTO", "MAN"):
                return Outcome(c, False, old, c.value, "mode must be AUTO or MAN")
            self.manual[i] = c.value == "MAN"
            if not self.manual[i]:
                self.manual_output[i] = math.nan  # the next MAN starts by holding the output (bumpless)
            return Outcome(c, True, old, c.value)
        if c.kind is Kind.TUNING:
            return self._apply_tuning(c, i)
        if c.kind is Kind.RELEASE:
            return self._apply_release(c, i)
        value = _number(c.value)
        if c.kind is Kind.OUTPUT:
            old_out = self.manual_output[i]
            lo, hi = loop.out_limits
            if value is None:
                return Outcome(c, False, old_out, c.value, "not a finite number")
            if not lo <= value <= hi:
                return Outcome(c, False, old_out, value, f"outside the output limits [{lo:g}, {hi:g}]")
            self.manual_output[i] = value
            return Outcome(c, True, old_out, value, "" if self.manual[i] else "stored: applies in MAN")
        if c.kind is Kind.SETPOINT:
            old_sp = self.local_sp[i]
            if loop.sp_tag is not None:
                return Outcome(c, False, None, c.value, f"the setpoint comes from tag {loop.sp_tag!r} (remote)")
            if value is None:
                return Outcome(c, False, old_sp, c.value, "not a finite number")
            self.local_sp[i] = value
            return Outcome(c, True, old_sp, value)
        return Outcome(c, False, None, c.value, f"unknown command {c.kind!r}")

    def _apply_tuning(self, c: Command, i: int) -> Outcome:
        if self.tunings is None:
            return Outcome(c, False, None, c.value, "tunings cannot be changed here")
        try:
            name, raw = c.value
        except (TypeError, ValueError):
            return Outcome(c, False, None, c.value, "a tuning is (kc | ti | td, value)")
        current = self.tunings.get(i)
        if name not in current:
            return Outcome(c, False, None, raw, f"unknown tuning {name!r}; use kc, ti or td")
        old, value = current[name], _number(raw)
        problem = tuning_problem(name, value, current["kc"])
        if problem:
            return Outcome(c, False, old, raw, problem)
        assert value is not None
        self.tunings.set(i, name, value)
        return Outcome(c, True, old, value)

    def _apply_release(self, c: Command, i: int) -> Outcome:
        if self.startup is None or not self.startup.waiting(i):
            return Outcome(c, False, None, c.value, f"loop {c.target!r} is not waiting in INIT")
        value = None if c.value is None else _number(c.value)
        if c.value is not None:
            lo, hi = self.loops[i].out_limits
            if value is None:
                return Outcome(c, False, "INIT", c.value, "not a finite number")
            if not lo <= value <= hi:
                return Outcome(c, False, "INIT", value, f"outside the output limits [{lo:g}, {hi:g}]")
        self.startup.release(i, value)
        return Outcome(c, True, "INIT", "released" if value is None else value)

    def _apply_network(self, c: Command) -> Outcome:
        if self.network is None:
            return Outcome(c, False, None, c.value, "no neural controller is configured")
        old = self.network.state()
        reason = c.source if c.user is None else f"{c.source} ({c.user})"
        if c.kind is Kind.NETWORK:
            if c.value not in ("on", "frozen", "off"):
                return Outcome(c, False, old, c.value, "network must be on, frozen or off")
            self.network.set_network(c.value, reason)
        else:
            if not isinstance(c.value, bool):
                return Outcome(c, False, old, c.value, "learning must be true or false")
            self.network.set_learning(c.value, reason)
        new = self.network.state()
        return Outcome(c, True, old, new)

    def _audit(self, o: Outcome, t: float) -> None:
        c = o.command
        result = "accepted" if o.accepted else f"refused: {o.reason}"
        if o.accepted and o.reason:
            result += f" ({o.reason})"
        audit_log.info(
            "source=%s user=%s %s%s %s: %s -> %s %s",
            c.source,
            c.user or "-",
            f"node={c.node} " if c.node else "",
            c.target,
            c.kind.value,
            _show(o.old),
            _show(o.new),
            result,
            extra={  # the JSON log's fields (edge/logs.py); "network" is no loop
                "event": "command",
                "run_time_s": t,
                "command": c.kind.value,
                "source": c.source,
                "user": c.user,
                "target": c.target,
                "accepted": o.accepted,
                "reason": o.reason,
                **({} if c.target == "network" else {"loop": c.target}),
            },
        )
        if self.audit_file is None:
            return
        record = {
            "time": time.time(),
            "run_time_s": t,
            "source": c.source,
            "user": c.user,
            "target": c.target,
            "node": c.node,
            "what": c.kind.value,
            "old": _plain(o.old),
            "new": _plain(o.new),
            "accepted": o.accepted,
            "reason": o.reason,
        }
        self._append(record)

    def _append(self, record: dict[str, Any]) -> None:
        """One JSON line in the audit file, when there is one."""
        if self.audit_file is None:
            return
        try:
            with self.audit_file.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps(record) + "\n")
        except OSError as exc:  # the audit file must not stop the control loop; the log line stands
            log.error("cannot append to audit file %s: %s", self.audit_file, exc)


class TagCommandSource:
    """Operator tags on the DCS, turned into commands on change."""

    def __init__(
        self,
        submit: Callable[[Command], bool],
        mode_tags: Mapping[str, str],
        manual_tags: Mapping[str, str],
        enable_tag: str | None = None,
        learn_tag: str | None = None,
    ) -> None:
        """``mode_tags`` / ``manual_tags``: loop name -> tag."""
        self.submit = submit
        self.mode_tags = dict(mode_tags)
        self.manual_tags = dict(manual_tags)
        self.enable_tag = enable_tag
        self.learn_tag = learn_tag
        self._last: dict[str, Any] = {}

    @property
    def tags(self) -> list[str]:
        names = [*self.mode_tags.values(), *self.manual_tags.values()]
        return names + [t for t in (self.enable_tag, self.learn_tag) if t is not None]

    def _changed(self, tag: str, value: Any, first_counts: bool) -> bool:
        first = tag not in self._last
        changed = first or self._last[tag] != value
        self._last[tag] = value
        return changed and (first_counts or not first)

    def poll(self, readings: Mapping[str, Reading]) -> None:
        for loop, tag in self.mode_tags.items():
            r = readings[tag]
            if r.usable:
                mode = "AUTO" if r.value >= 0.5 else "MAN"
                if self._changed(tag, mode, True):
                    self.submit(Command(Kind.MODE, loop, mode, f"tag {tag}"))
        for loop, tag in self.manual_tags.items():
            r = readings[tag]
            if r.usable and self._changed(tag, r.value, True):
                self.submit(Command(Kind.OUTPUT, loop, r.value, f"tag {tag}"))
        if self.enable_tag is not None and readings[self.enable_tag].usable:
            on = readings[self.enable_tag].value >= 0.5
            if self._changed(self.enable_tag, on, False):
                self.submit(Command(Kind.NETWORK, "network", "on" if on else "off", f"tag {self.enable_tag}"))
        if self.learn_tag is not None and readings[self.learn_tag].usable:
            learn = readings[self.learn_tag].value >= 0.5
            if self._changed(self.learn_tag, learn, False):
                self.submit(Command(Kind.LEARNING, "network", learn, f"tag {self.learn_tag}"))


def tuning_problem(name: str, value: float | None, kc_now: float) -> str:
    """'' or why ``value`` is not a valid new ``name`` (kc keeps its sign: the sign sets the action)."""
    if value is None:
        return "not a finite number"
    if name == "kc" and (value == 0 or (value > 0) != (kc_now > 0)):
        return "kc must be non-zero and keep its sign (the sign sets the action)"
    if name == "ti" and value <= 0:
        return "ti must be > 0"
    if name == "td" and value < 0:
        return "td must be >= 0"
    return ""


def _number(value: Any) -> float | None:
    if isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _show(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
