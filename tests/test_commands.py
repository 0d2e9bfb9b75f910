"""The command inbox: validation against limits, audit lines, operator tags as a source."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import pytest

from drivers.base import Quality, Reading
from edge.commands import (
    MAX_PENDING,
    Command,
    CommandInbox,
    Kind,
    LoopLimits,
    NetworkControl,
    OperatorState,
    TagCommandSource,
)

LOOPS = [LoopLimits("top", (-1.9, 1.9), "r1"), LoopLimits("bottom", (-1.7, 1.7), None)]


class FakeNetwork(NetworkControl):
    """A stand-in for the neural wiring: records the switches (no protocol stack involved)."""

    def __init__(self) -> None:
        self.value = "OFF"
        self.calls: list[tuple[str, object, str]] = []

    def state(self) -> str:
        return self.value

    def set_network(self, value: str, reason: str) -> None:
        self.calls.append(("network", value, reason))
        self.value = {"on": "LEARNING", "frozen": "FROZEN", "off": "OFF"}[value]

    def set_learning(self, learning: bool, reason: str) -> None:
        self.calls.append(("learning", learning, reason))
        self.value = "LEARNING" if learning else "FROZEN"


def _state(tmp_path: Path | None = None, network: NetworkControl | None = None) -> OperatorState:
    audit = None if tmp_path is None else tmp_path / "audit.jsonl"
    return OperatorState(LOOPS, [False, False], [None, None], network=network, audit_file=audit)


def test_mode_output_and_setpoint_commands_are_validated(tmp_path: Path) -> None:
    st = _state(tmp_path)
    outcomes = st.apply(
        [
            Command(Kind.MODE, "top", "MAN", "face", "alice"),
            Command(Kind.OUTPUT, "top", 0.4, "face", "alice"),
            Command(Kind.OUTPUT, "top", 5.0, "face", "alice"),  # outside the output limits
            Command(Kind.OUTPUT, "top", math.nan, "face", "alice"),
            Command(Kind.SETPOINT, "top", 1.0, "face", "alice"),  # remote SP: refused
            Command(Kind.SETPOINT, "bottom", 0.3, "face", "alice"),
            Command(Kind.MODE, "nowhere", "MAN", "face", "alice"),
            Command(Kind.MODE, "bottom", "CASCADE", "face", "alice"),
        ],
        t=60.0,
    )
    assert [o.accepted for o in outcomes] == [True, True, False, False, False, True, False, False]
    assert "outside the output limits" in outcomes[2].reason
    assert "comes from tag 'r1'" in outcomes[4].reason
    assert st.manual == [True, False] and st.manual_output[0] == 0.4 and st.local_sp == [None, 0.3]
    records = [json.loads(line) for line in (tmp_path / "audit.jsonl").read_text().splitlines()]
    assert len(records) == 8 and records[0]["user"] == "alice" and records[0]["old"] == "AUTO"
    assert records[2]["accepted"] is False and "outside" in records[2]["reason"]


def test_back_to_auto_clears_the_manual_output_so_the_next_man_holds() -> None:
    st = _state()
    st.apply([Command(Kind.MODE, "top", "MAN", "cli"), Command(Kind.OUTPUT, "top", 0.4, "cli")], 0.0)
    st.apply([Command(Kind.MODE, "top", "AUTO", "cli")], 60.0)
    assert math.isnan(st.manual_output[0])


def test_audit_line_is_logged(caplog: pytest.LogCaptureFixture) -> None:
    st = _state()
    with caplog.at_level(logging.INFO, logger="edge.audit"):
        st.apply([Command(Kind.OUTPUT, "bottom", 9.0, "tag man_bottom")], 0.0)
    (line,) = [r.getMessage() for r in caplog.records if r.name == "edge.audit"]
    assert "source=tag man_bottom" in line and "bottom output" in line and "refused: outside" in line


def test_network_commands_go_to_the_network_control() -> None:
    net = FakeNetwork()
    st = _state(network=net)
    outcomes = st.apply(
        [
            Command(Kind.NETWORK, "network", "on", "face", "bob"),
            Command(Kind.LEARNING, "network", False, "face", "bob"),
            Command(Kind.NETWORK, "network", "maybe", "face", "bob"),
        ],
        0.0,
    )
    assert [o.accepted for o in outcomes] == [True, True, False]
    assert outcomes[0].old == "OFF" and outcomes[0].new == "LEARNING" and outcomes[1].new == "FROZEN"
    assert net.calls[0] == ("network", "on", "face (bob)")


def test_network_command_without_a_network_is_refused() -> None:
    (outcome,) = _state().apply([Command(Kind.NETWORK, "network", "on", "cli")], 0.0)
    assert not outcome.accepted and "no neural controller" in outcome.reason


def test_inbox_is_bounded() -> None:
    inbox = CommandInbox()
    for _ in range(MAX_PENDING):
        assert inbox.submit(Command(Kind.MODE, "top", "MAN", "x"))
    assert not inbox.submit(Command(Kind.MODE, "top", "MAN", "x")) and inbox.dropped == 1
    assert len(inbox.drain()) == MAX_PENDING and inbox.drain() == []


def _r(value: float) -> Reading:
    return Reading(value, Quality.GOOD, 0.0)


def test_operator_tags_become_commands_on_change() -> None:
    inbox = CommandInbox()
    src = TagCommandSource(inbox.submit, {"top": "mode1"}, {"top": "man1"}, enable_tag="net_on", learn_tag="learn")
    base = {"mode1": _r(1.0), "man1": _r(0.2), "net_on": _r(1.0), "learn": _r(1.0)}
    src.poll(base)
    first = inbox.drain()
    # the DCS's mode and manual output are taken at start; the network tags act on changes only
    assert [(c.kind, c.value) for c in first] == [(Kind.MODE, "AUTO"), (Kind.OUTPUT, 0.2)]
    src.poll(base)
    assert inbox.drain() == []
    src.poll({**base, "mode1": _r(0.0), "net_on": _r(0.0)})
    assert [(c.kind, c.value, c.source) for c in inbox.drain()] == [
        (Kind.MODE, "MAN", "tag mode1"),
        (Kind.NETWORK, "off", "tag net_on"),
    ]
    src.poll({**base, "mode1": Reading(1.0, Quality.BAD, 0.0)})  # an unusable tag commands nothing
    assert [c.kind for c in inbox.drain()] == [Kind.NETWORK]  # net_on back to 1
