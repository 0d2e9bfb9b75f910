"""The multi-loop controller: one PID per loop, per-loop fail-safe, and an optional
neural augmentation whose share Un is handed to and from the PI without a bump.

Pure logic. The runtime gives it one ``Frame`` per sample (values already checked for
quality) and writes back what ``update`` returns. Everything it returns is finite and
within each loop's output limits: a non-finite or out-of-limit result is replaced by
the loop's fail-safe output before it leaves this module.

Per-loop state, as an operator sees it:

* ``AUTO``      the PID law (plus Un when the network is on) drives the output;
* ``MAN``       the output is the operator's manual value; the PID tracks it;
* ``FAILSAFE``  an input the loop needs is bad or stale: the output holds its last
  value or goes to the configured safe value, the integrator is frozen, and the loop
  returns to AUTO bumplessly (from the output it holds) when the input is good again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol

import numpy as np

from edge.pid import PID, Mode


class LoopState(str, Enum):
    AUTO = "AUTO"
    MAN = "MAN"
    FAILSAFE = "FAILSAFE"


class FailSafeAction(str, Enum):
    HOLD = "hold"
    VALUE = "value"


@dataclass(frozen=True)
class FailSafe:
    """What a loop writes while an input it needs is bad: hold the last output, or a value."""

    action: FailSafeAction = FailSafeAction.HOLD
    value: float = 0.0

    def output(self, last: float) -> float:
        return last if self.action is FailSafeAction.HOLD else self.value


@dataclass
class Frame:
    """Everything the controller sees at sample k (arrays indexed by loop / disturbance).

    ``y_good[i]`` / ``r_good[i]`` say whether loop i's measurement and setpoint are usable;
    ``d_good`` whether every disturbance is. ``manual[i]`` is the operator's requested
    mode for loop i (True: MAN) and ``manual_output[i]`` the MAN output (NaN: hold).
    ``out_ok[i]`` False: the plant keeps refusing loop i's output, so it fails safe.
    """

    y: np.ndarray
    r: np.ndarray
    r_next: np.ndarray
    d: np.ndarray
    y_good: np.ndarray
    r_good: np.ndarray
    d_good: bool = True
    manual: np.ndarray | None = None
    manual_output: np.ndarray | None = None
    out_ok: np.ndarray | None = None


@dataclass
class NeuralInputs:
    """What the neural augmentation needs each sample (Lee & Park's BPP inputs + target).

    The arrays are the controller's buffers, valid during ``step`` only: copy what you keep.
    """

    y: np.ndarray
    r: np.ndarray
    r_next: np.ndarray
    d: np.ndarray
    u_prev: np.ndarray  # U(k-1) as applied
    up_prev: np.ndarray  # Up(k-1) of each PID
    ud_prev: np.ndarray  # Ud(k-1) of each PID
    un_prev: np.ndarray  # Un(k-1) as applied (zeros when the network was off)
    inputs_good: bool  # every signal the network reads is usable this sample
    all_auto: bool  # every loop was in AUTO at k-1 and is now: the target signal means something


class NeuralAugment(Protocol):
    """The interface the neural controller implements (see ``edge.neural``)."""

    def step(self, inputs: NeuralInputs) -> np.ndarray | None:
        """Learn from the last sample, then return Un(k); None when the network is off."""
        ...


@dataclass
class ControllerOutput:
    u: np.ndarray
    up: np.ndarray
    ui: np.ndarray
    ud: np.ndarray
    un: np.ndarray
    states: list[LoopState] = field(default_factory=list)
    network_on: bool = False


class MultiLoopController:
    """Decentralised PID loops (loop i: y_i -> u_i) with optional neural feed-forward Un."""

    def __init__(
        self,
        pids: Sequence[PID],
        failsafes: Sequence[FailSafe],
        neural: NeuralAugment | None = None,
    ) -> None:
        if len(pids) != len(failsafes):
            raise ValueError("one fail-safe per loop")
        self.pids = list(pids)
        self.failsafes = list(failsafes)
        self.neural = neural
        n = len(self.pids)
        self.states = [LoopState.MAN if p.mode is Mode.MAN else LoopState.AUTO for p in self.pids]
        self._un = np.zeros(n)
        self._network_on = False
        self._was_all_auto = False
        # reused each sample for NeuralInputs (valid during the neural step only)
        self._u_prev = np.zeros(n)
        self._up_prev = np.zeros(n)
        self._ud_prev = np.zeros(n)
        self._un_prev = np.zeros(n)

    def update(self, frame: Frame) -> ControllerOutput:
        # The hot path of training (10^5 samples): per-loop scalars stay Python floats
        # and arrays are built once, at the boundaries.
        pids = self.pids
        n = len(pids)
        u_prev = [p.output for p in pids]
        manual = [False] * n if frame.manual is None else np.asarray(frame.manual).tolist()
        y_good = np.asarray(frame.y_good).tolist()
        r_good = np.asarray(frame.r_good).tolist()
        out_ok = [True] * n if frame.out_ok is None else np.asarray(frame.out_ok).tolist()
        new_states = [
            LoopState.FAILSAFE
            if not (y_good[i] and r_good[i] and out_ok[i])
            else LoopState.MAN
            if manual[i]
            else LoopState.AUTO
            for i in range(n)
        ]
        all_auto = all(s is LoopState.AUTO for s in new_states)
        un = [0.0] * n
        network_on = False
        if self.neural is not None:
            for i, p in enumerate(pids):
                self._u_prev[i] = u_prev[i]
                self._up_prev[i] = p.up
                self._ud_prev[i] = p.ud
            self._un_prev[:] = self._un
            inputs = NeuralInputs(
                y=frame.y,
                r=frame.r,
                r_next=frame.r_next,
                d=frame.d,
                u_prev=self._u_prev,
                up_prev=self._up_prev,
                ud_prev=self._ud_prev,
                un_prev=self._un_prev,
                inputs_good=bool(all(s is not LoopState.FAILSAFE for s in new_states) and frame.d_good),
                all_auto=all_auto and self._was_all_auto,
            )
            result = self.neural.step(inputs)
            if result is not None:
                values = result.tolist() if isinstance(result, np.ndarray) else [float(v) for v in result]
                if len(values) == n and math.isfinite(sum(values)):
                    un = values
                    network_on = True
        # bumpless hand-over of the network's share to / from the PI integrators
        if self._network_on and not network_on:
            for pid, held in zip(pids, self._un.tolist()):
                pid.shift_integral(held)
        elif network_on and not self._network_on:
            for pid, share in zip(pids, un):
                pid.shift_integral(-share)
        y, r = np.asarray(frame.y, dtype=float).tolist(), np.asarray(frame.r, dtype=float).tolist()
        u = [0.0] * n
        for i, pid in enumerate(pids):
            state = new_states[i]
            if state is LoopState.FAILSAFE:
                ui = pid.track(self.failsafes[i].output(pid.output))
            elif state is LoopState.MAN:
                if pid.mode is not Mode.MAN:
                    pid.set_manual()
                requested = None if frame.manual_output is None else frame.manual_output[i]
                if requested is not None and math.isfinite(requested):
                    pid.set_manual(float(requested))
                ui = pid.update(r[i], y[i], un[i])
            else:
                if pid.mode is not Mode.AUTO:
                    pid.set_auto()
                ui = pid.update(r[i], y[i], un[i])
            if not (math.isfinite(ui) and pid.out_min <= ui <= pid.out_max):
                # last line of defence: never let a non-finite or out-of-limit value out
                ui = pid.track(self.failsafes[i].output(u_prev[i]))
                new_states[i] = LoopState.FAILSAFE
            u[i] = ui
        self.states = new_states
        self._was_all_auto = all_auto
        self._network_on = network_on
        if not network_on:
            un = [0.0] * n
        self._un = np.array(un)
        return ControllerOutput(
            u=np.array(u),
            up=np.array([p.up for p in pids]),
            ui=np.array([p.ui for p in pids]),
            ud=np.array([p.ud for p in pids]),
            un=self._un.copy(),
            states=new_states,
            network_on=network_on,
        )
