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
  returns to AUTO bumplessly (from the output it holds) when the input is good again;
* ``INIT``      the loop does not know the output the device holds (at start, or after
  its driver reconnected, without a usable readback) and writes nothing until it does.
  An uninitialised loop whose inputs are bad is in FAILSAFE as any other, but holds by
  writing nothing (a fail-safe ``value`` is written); it is initialised all the same.

Start and restart (``Startup``, one per loop; without them every loop starts initialised
at its PID's ``initial_output``, as the training loop and the benchmarks do). A loop is
*uninitialised* at start and after ``reinitialise`` (its driver reconnected). Its first
sample with a usable readback of its output (``Frame.out_held``) initialises it: a held
value that differs from the PID's output by more than the tolerance is tracked (the
integrator is back-calculated from it, so the first AUTO output is the held value plus
one sample of integral action, no proportional or derivative kick, rate limited from the
held value, and the network's share is taken out of the integrator); a held value equal
to it changes nothing at the first sample (the PID starts at rest, as configured) and is
tracked like any other later. Without a usable readback the policy decides:
``initial_output`` initialises at once from the PID's output (``initial_output`` at start,
the last output after a reconnect); ``hold`` keeps the loop in INIT, writing nothing, until
a readback arrives, an operator releases it (``release``), or puts it in MAN with a manual
output.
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
    INIT = "INIT"  # waiting for the output the device holds: nothing written


class StartupPolicy(str, Enum):
    """What an uninitialised loop does without a usable readback of its output."""

    HOLD = "hold"  # write nothing (INIT) until a readback or an operator's release
    INITIAL_OUTPUT = "initial_output"  # start from the PID's output (initial_output; after a reconnect the last one)


@dataclass(frozen=True)
class Startup:
    """One loop's start rule: the policy without a readback, and how far a held value may
    lie from the PID's output and still count as equal (the tag's readback tolerance)."""

    policy: StartupPolicy = StartupPolicy.HOLD
    tolerance: float = 0.0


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
    ``out_held[i]``: the value the device holds for loop i's output, read back this sample
    (NaN: no readback, or not usable); it initialises an uninitialised loop.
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
    out_held: np.ndarray | None = None  # per loop: the device's value of the output (usable readback), else NaN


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
    # per loop: u[i] is to be written; False while the loop does not know its output (INIT, or
    # FAILSAFE before it was initialised, unless its fail-safe is a configured value)
    write: list[bool] = field(default_factory=list)
    # per loop, how it was initialised this sample ('' if it was not): readback (from the held
    # value), readback equal (held = the PID's output), release, manual, policy
    initialised: list[str] = field(default_factory=list)


class MultiLoopController:
    """Decentralised PID loops (loop i: y_i -> u_i) with optional neural feed-forward Un."""

    def __init__(
        self,
        pids: Sequence[PID],
        failsafes: Sequence[FailSafe],
        neural: NeuralAugment | None = None,
        startup: Sequence[Startup] | None = None,
    ) -> None:
        if len(pids) != len(failsafes):
            raise ValueError("one fail-safe per loop")
        if startup is not None and len(startup) != len(pids):
            raise ValueError("one startup rule per loop")
        self.pids = list(pids)
        self.failsafes = list(failsafes)
        self.neural = neural
        n = len(self.pids)
        self.startup = list(startup) if startup is not None else None
        #: per loop: the output the device holds is known (False: INIT until a readback or a release)
        self.initialised = [startup is None] * n
        self._release: list[float | None] = [None] * n
        self._updates = 0
        self.states = [LoopState.MAN if p.mode is Mode.MAN else LoopState.AUTO for p in self.pids]
        self._un = np.zeros(n)
        self._network_on = False
        self._was_all_auto = False
        # reused each sample for NeuralInputs (valid during the neural step only)
        self._u_prev = np.zeros(n)
        self._up_prev = np.zeros(n)
        self._ud_prev = np.zeros(n)
        self._un_prev = np.zeros(n)

    # -- start and restart ------------------------------------------------------------
    def reinitialise(self, loop: int) -> None:
        """The output's driver reconnected: the device may hold another value now, so the
        loop writes nothing more until it is initialised again (readback, policy, release)."""
        if self.startup is not None:
            self.initialised[loop] = False
            self._release[loop] = None

    def release(self, loop: int, output: float | None = None) -> None:
        """An operator's release of a loop in INIT, at the next update: from ``output``
        (within the limits), or None: from the PID's output (its initial_output at start)."""
        if not self.initialised[loop]:
            self._release[loop] = math.nan if output is None else float(output)

    def _initialise(self, frame: Frame, manual: list[bool]) -> list[str]:
        """Initialise the loops that can be; per loop how ('' if it was not this sample)."""
        how = [""] * len(self.pids)
        if self.startup is None or all(self.initialised):
            return how
        held = [math.nan] * len(self.pids) if frame.out_held is None else np.asarray(frame.out_held).tolist()
        mo = frame.manual_output
        for i, pid in enumerate(self.pids):
            if self.initialised[i]:
                continue
            rule, h, released = self.startup[i], held[i], self._release[i]
            operator_value = math.nan if mo is None or not manual[i] else float(mo[i])
            if math.isfinite(h):
                differs = abs(h - pid.output) > rule.tolerance
                how[i] = "readback" if differs else "readback equal"
                value: float | None = h if differs else None
            elif released is not None:
                how[i] = "release"
                value = released if math.isfinite(released) else None
            elif math.isfinite(operator_value):
                how[i], value = "manual", operator_value
            elif rule.policy is StartupPolicy.INITIAL_OUTPUT:
                how[i], value = "policy", None
            else:
                continue
            if value is None and self._updates:
                value = pid.output  # the PID has run (INIT, a reconnect): restart it bumplessly from its output
            if value is not None:  # bumpless from this value: the integrator is back-calculated from it
                pid.track(value)
            self.initialised[i] = True
            self._release[i] = None
        return how

    def update(self, frame: Frame) -> ControllerOutput:
        # The hot path of training (10^5 samples): per-loop scalars stay Python floats
        # and arrays are built once, at the boundaries.
        pids = self.pids
        n = len(pids)
        manual = [False] * n if frame.manual is None else np.asarray(frame.manual).tolist()
        initialised_how = self._initialise(frame, manual)
        u_prev = [p.output for p in pids]
        y_good = np.asarray(frame.y_good).tolist()
        r_good = np.asarray(frame.r_good).tolist()
        out_ok = [True] * n if frame.out_ok is None else np.asarray(frame.out_ok).tolist()
        init = self.initialised
        new_states = [
            LoopState.FAILSAFE
            if not (y_good[i] and r_good[i] and out_ok[i])
            else LoopState.INIT
            if not init[i]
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
        write = [True] * n
        for i, pid in enumerate(pids):
            state = new_states[i]
            if not init[i]:  # the output the device holds is not known: no hold, no law
                fs = self.failsafes[i]
                if state is LoopState.FAILSAFE and fs.action is FailSafeAction.VALUE:
                    u[i] = pid.track(fs.value)  # a configured safe value is written all the same
                else:
                    u[i], write[i] = pid.output, False  # left as it is until initialised
                continue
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
        self._updates += 1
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
            write=write,
            initialised=initialised_how,
        )
