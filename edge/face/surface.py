"""What the face needs of a running controller (``edge.runtime.ControlApp`` has it all).

A Protocol, so the face does not import the runtime that starts it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from edge.commands import CommandInbox, OperatorState
from edge.config import AppConfig, LoopConfig
from edge.snapshot import Observer


class Observers(Protocol):
    def add(self, observer: Observer) -> None: ...


class ControlSurface(Protocol):
    cfg: AppConfig
    inbox: CommandInbox
    operator: OperatorState
    handed_back: set[str]  # output tags the runtime does not write
    extra_outputs: dict[str, float]  # tags the runtime writes with the loops' outputs

    @property
    def loops(self) -> Sequence[LoopConfig]: ...

    @property
    def drivers(self) -> Mapping[str, Any]: ...

    @property
    def wiring(self) -> Any:  # NeuralWiring | None: last_save, rt.checkpoint, maybe_save(t, final), controller.status
        ...

    @property
    def observers(self) -> Observers: ...
