"""Active alarms: raised and cleared by key, logged on each transition (never every sample).

The runtime raises an alarm when a loop enters fail-safe, when a tag's writes keep
being refused, when a read-back output differs from what was written, and when a
driver loses its device; it clears it when the condition goes. The active list is in
every Snapshot, so the face, the metrics and the log all show the same alarms.
"""

from __future__ import annotations

import logging

from edge.snapshot import Alarm

log = logging.getLogger("edge.alarms")

#: what the runtime's alarm keys name ("failsafe.top" is loop top's), a field of the JSON log
_SUBJECT = {"failsafe": "loop", "write": "tag", "readback": "tag", "driver": "driver"}


def _fields(key: str, event: str, t: float | None) -> dict[str, object]:
    """The log record's fields of an alarm (edge/logs.py EXTRA_FIELDS)."""
    kind, _, name = key.partition(".")
    fields: dict[str, object] = {"event": event, "alarm": key}
    if kind in _SUBJECT and name:
        fields[_SUBJECT[kind]] = name
    if t is not None:
        fields["run_time_s"] = t
    return fields


class AlarmSet:
    def __init__(self) -> None:
        self._active: dict[str, Alarm] = {}
        self.raised_total = 0

    def set(self, key: str, text: str, t: float, when: str = "") -> None:
        """Raise the alarm ``key`` (logged), or keep it with its text brought up to date
        (not logged again: one line per raise and one per clear)."""
        current = self._active.get(key)
        if current is not None:
            if current.text != text:
                self._active[key] = Alarm(key, text, current.since)
            return
        self._active[key] = Alarm(key, text, t)
        self.raised_total += 1
        log.warning("ALARM %s%s", f"{when} " if when else "", text, extra=_fields(key, "alarm_raised", t))

    def clear(self, key: str, when: str = "", t: float | None = None) -> None:
        alarm = self._active.pop(key, None)
        if alarm is not None:
            log.info(
                "alarm cleared %s%s", f"{when} " if when else "", alarm.text, extra=_fields(key, "alarm_cleared", t)
            )

    def update(self, key: str, condition: bool, text: str, t: float, when: str = "") -> None:
        if condition:
            self.set(key, text, t, when)
        else:
            self.clear(key, when, t)

    @property
    def active(self) -> tuple[Alarm, ...]:
        return tuple(self._active.values())
