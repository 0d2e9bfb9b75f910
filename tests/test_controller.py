"""MultiLoopController: modes through the Frame, and the bumpless network hand-over."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import MIN, paper_pi

from edge.controller import (
    FailSafe,
    FailSafeAction,
    Frame,
    LoopState,
    MultiLoopController,
    NeuralInputs,
    Startup,
    StartupPolicy,
)
from edge.pid import PID, Tunings

KI = np.array([0.2 / 4.44, -0.04 / 2.67])  # Kc*T/tauI at 1 min


def frame(y, r, manual=(False, False), manual_output=(math.nan, math.nan), good=(True, True), held=None) -> Frame:  # type: ignore[no-untyped-def]
    return Frame(
        out_held=None if held is None else np.array(held, float),
        y=np.array(y, float),
        r=np.array(r, float),
        r_next=np.array(r, float),
        d=np.zeros(1),
        y_good=np.array(good),
        r_good=np.array([True, True]),
        manual=np.array(manual),
        manual_output=np.array(manual_output, float),
    )


def test_manual_and_back_through_frame() -> None:
    ctl = paper_pi()
    for _ in range(5):
        auto = ctl.update(frame([0.2, -0.1], [1.0, 0.0]))
    held = ctl.update(frame([0.5, -0.1], [1.0, 0.0], manual=(True, False)))
    assert held.u[0] == auto.u[0] and held.states[0] is LoopState.MAN  # AUTO -> MAN: continuous
    moved = ctl.update(frame([0.5, -0.1], [1.0, 0.0], manual=(True, False), manual_output=(0.05, math.nan)))
    assert moved.u[0] == 0.05  # the operator's value
    back = ctl.update(frame([0.6, -0.1], [1.0, 0.0]))
    assert back.u[0] - 0.05 == pytest.approx(KI[0] * 0.4)  # MAN -> AUTO: one integral step
    assert back.states == [LoopState.AUTO, LoopState.AUTO]


class ScriptedNetwork:
    """A stand-in for the neural augmentation: returns Un from a script (None = off)."""

    def __init__(self, script: list[np.ndarray | None]) -> None:
        self.script = script
        self.seen: list[NeuralInputs] = []

    def step(self, inputs: NeuralInputs) -> np.ndarray | None:
        # the arrays are the controller's buffers: keep copies, as the contract says
        self.seen.append(
            replace(inputs, **{k: getattr(inputs, k).copy() for k in ("u_prev", "up_prev", "ud_prev", "un_prev")})
        )
        return self.script[len(self.seen) - 1]


def test_network_share_handed_over_bumplessly() -> None:
    on = np.array([0.08, -0.03])
    script = [on] * 10 + [None] * 10 + [on * 2] * 10
    ctl = paper_pi()
    ctl.neural = ScriptedNetwork(script)
    us, errors = [], []
    y = np.array([0.3, 0.1])
    for k in range(30):
        out = ctl.update(frame(y, [1.0, 0.0]))
        us.append(out.u.copy())
        errors.append(np.array([1.0, 0.0]) - y)
        assert out.network_on == (script[k] is not None)
    for k in (10, 20):  # off at 10, on again at 20: only one sample of integral action
        assert np.allclose(us[k] - us[k - 1], KI * errors[k], atol=1e-12)
    # the learner sees the applied Un of the previous sample, zeros while off
    seen = ctl.neural.seen  # type: ignore[union-attr]
    assert np.allclose(seen[5].un_prev, on) and np.allclose(seen[15].un_prev, 0.0)


def test_network_fault_value_is_treated_as_off() -> None:
    ctl = paper_pi()
    ctl.neural = ScriptedNetwork([np.array([0.05, 0.0])] * 3 + [np.array([math.nan, 0.0])] * 3)
    outs = [ctl.update(frame([0.0, 0.0], [1.0, 0.0])) for _ in range(6)]
    assert [o.network_on for o in outs] == [True] * 3 + [False] * 3
    assert all(np.all(np.isfinite(o.u)) for o in outs)


def test_bad_pv_tells_the_learner_not_to_learn() -> None:
    net = ScriptedNetwork([np.zeros(2)] * 4)
    ctl = paper_pi()
    ctl.neural = net
    ctl.update(frame([0, 0], [1, 0]))
    ctl.update(frame([0, 0], [1, 0]))
    ctl.update(frame([0, 0], [1, 0], good=(False, True)))
    ctl.update(frame([0, 0], [1, 0]))
    assert [s.inputs_good for s in net.seen] == [True, True, False, True]
    assert [s.all_auto for s in net.seen] == [False, True, False, False]  # needs two AUTO samples in a row
    assert net.seen[1].up_prev[0] == pytest.approx(0.2)  # Up(k-1) of loop 1 handed to the learner


def test_outputs_never_leave_limits_even_with_wild_network() -> None:
    ctl = paper_pi(MIN, out_min=-0.5, out_max=0.5)
    ctl.neural = ScriptedNetwork([np.array([1e6, -1e6])] * 20)
    for _ in range(20):
        out = ctl.update(frame([5.0, -5.0], [0.0, 0.0]))
        assert np.all(np.abs(out.u) <= 0.5)


# ---------------------------------------------------------------- start and restart (issue 21)

NAN2 = (math.nan, math.nan)


def started(policy: StartupPolicy = StartupPolicy.HOLD, neural=None, **kwargs) -> MultiLoopController:  # type: ignore[no-untyped-def]
    """paper_pi with limits and startup rules: every loop starts uninitialised."""
    pids = [
        PID(Tunings(0.2, 4.44 * MIN), MIN, out_min=-1.9, out_max=1.9, **kwargs),
        PID(Tunings(-0.04, 2.67 * MIN), MIN, out_min=-1.7, out_max=1.7, **kwargs),
    ]
    return MultiLoopController(pids, [FailSafe(), FailSafe()], neural, [Startup(policy, 1e-4)] * 2)


def test_start_takes_the_held_outputs_bumplessly() -> None:
    ctl = started()
    out = ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=(0.8, -0.3)))
    e = np.array([0.8, 0.1])
    assert out.u == pytest.approx(np.array([0.8, -0.3]) + KI * e)  # one integral step, no P kick
    assert out.states == [LoopState.AUTO, LoopState.AUTO] and out.write == [True, True]
    assert out.initialised == ["readback", "readback"]
    again = ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=(0.0, 0.0)))  # initialised: the readback is only checked
    assert again.u == pytest.approx(out.u + KI * e) and again.initialised == ["", ""]


def test_start_with_a_rate_limit_moves_one_step_from_the_held_output() -> None:
    ctl = started(rate_limit=0.01 / MIN)
    out = ctl.update(frame([-3.0, 2.0], [1.0, 0.0], held=(1.5, -1.2)))
    assert out.u == pytest.approx([1.51, -1.19])  # the rate limit applies from the held value, not from 0


def test_held_output_equal_to_the_initial_output_changes_nothing() -> None:
    """The simulator's start: the plant holds initial_output, the loops start at rest as
    configured (the first sample acts fully), exactly as without startup rules."""
    ref, ctl = paper_pi(), started()
    for k in range(5):
        y = [0.1 * k, -0.05 * k]
        a = ref.update(frame(y, [1.0, 0.0]))
        b = ctl.update(frame(y, [1.0, 0.0], held=(0.0, 0.0) if k == 0 else (7.0, 7.0)))
        assert b.u.tolist() == a.u.tolist()
    assert b.initialised == ["", ""]


def test_the_network_share_does_not_bump_the_start() -> None:
    on = np.array([0.08, -0.03])
    net = ScriptedNetwork([on] * 3)
    ctl = started(neural=net)
    out = ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=(0.8, -0.3)))
    assert out.network_on and out.un == pytest.approx(on)
    assert out.u == pytest.approx(
        np.array([0.8, -0.3]) + KI * np.array([0.8, 0.1])
    )  # the total starts at the held value
    assert net.seen[0].u_prev.tolist() == [0.8, -0.3]  # the network learns from U(k-1) as the device held it


def test_without_readback_hold_writes_nothing_until_released() -> None:
    ctl = started()
    out = ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=NAN2))
    assert out.states == [LoopState.INIT, LoopState.INIT] and out.write == [False, False]
    out = ctl.update(frame([0.2, -0.1], [1.0, 0.0], good=(False, True), held=NAN2))
    assert out.states == [LoopState.FAILSAFE, LoopState.INIT]  # a bad PV: fail-safe, holding by writing nothing
    assert out.write == [False, False] and np.all(np.isfinite(out.u))
    assert [p.output for p in ctl.pids] == [0.0, 0.0]
    ctl.release(0)  # from its own output (initial_output), bumplessly: the PID had waited
    ctl.release(1, 0.4)
    out = ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=NAN2))
    assert out.states == [LoopState.AUTO, LoopState.AUTO] and out.initialised == ["release", "release"]
    assert out.u == pytest.approx(np.array([0.0, 0.4]) + KI * np.array([0.8, 0.1]))


def test_a_readback_that_turns_good_later_initialises_the_loop() -> None:
    ctl = started()
    assert ctl.update(frame([0.0, 0.0], [0.0, 0.0], held=NAN2)).write == [False, False]
    out = ctl.update(frame([0.0, 0.0], [1.0, 0.0], held=(math.nan, 0.5)))
    assert out.write == [False, True] and out.u[1] == pytest.approx(0.5)
    out = ctl.update(frame([0.0, 0.0], [1.0, 0.0], held=(0.0, 0.5)))  # equal to its output, but it had waited
    assert out.write == [True, True] and out.u[0] == pytest.approx(KI[0] * 1.0)  # bumpless: no P kick


def test_manual_with_an_output_releases_a_loop_in_init() -> None:
    ctl = started()
    out = ctl.update(frame([0.2, 0.0], [1.0, 0.0], manual=(True, False), manual_output=(0.3, math.nan), held=NAN2))
    assert out.states == [LoopState.MAN, LoopState.INIT] and out.u[0] == 0.3 and out.initialised[0] == "manual"
    held = ctl.update(frame([0.2, 0.0], [1.0, 0.0], manual=(True, False), held=NAN2))  # MAN without a value: INIT
    assert held.states[1] is LoopState.INIT


def test_policy_initial_output_starts_as_before() -> None:
    ref, ctl = paper_pi(), started(StartupPolicy.INITIAL_OUTPUT)
    for k in range(4):
        a = ref.update(frame([0.1 * k, 0.0], [1.0, 0.0]))
        b = ctl.update(frame([0.1 * k, 0.0], [1.0, 0.0], held=NAN2))
        assert b.u.tolist() == a.u.tolist() and b.write == [True, True]


def test_reconnect_takes_the_output_from_the_device_again() -> None:
    ctl = started()
    for _ in range(3):
        before = ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=(0.0, 0.0)))
    ctl.reinitialise(0)  # its driver connected again: the device may hold another value
    out = ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=(0.5, before.u[1] + 1.0)))
    assert out.initialised == ["readback", ""]
    assert out.u[0] == pytest.approx(0.5 + KI[0] * 0.8)  # from the device's value, bumplessly
    assert out.u[1] == pytest.approx(before.u[1] + KI[1] * 0.1)  # the other loop carries on
    ctl.reinitialise(1)
    assert ctl.update(frame([0.2, -0.1], [1.0, 0.0], held=NAN2)).states[1] is LoopState.INIT  # no readback: hold


def test_a_failsafe_value_is_written_before_the_loop_is_initialised() -> None:
    pids = [PID(Tunings(0.2, 4.44 * MIN), MIN, out_min=-1.9, out_max=1.9) for _ in range(2)]
    ctl = MultiLoopController(pids, [FailSafe(FailSafeAction.VALUE, -0.5), FailSafe()], None, [Startup()] * 2)
    out = ctl.update(frame([0.2, -0.1], [1.0, 0.0], good=(False, False), held=NAN2))
    assert out.states == [LoopState.FAILSAFE, LoopState.FAILSAFE]
    assert out.write == [True, False] and out.u[0] == -0.5  # the configured safe value; no hold of an unknown output
    assert ctl.initialised == [False, False]
