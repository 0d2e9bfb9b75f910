"""MultiLoopController: modes through the Frame, and the bumpless network hand-over."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import MIN, paper_pi

from edge.controller import Frame, LoopState, NeuralInputs

KI = np.array([0.2 / 4.44, -0.04 / 2.67])  # Kc*T/tauI at 1 min


def frame(y, r, manual=(False, False), manual_output=(math.nan, math.nan), good=(True, True)) -> Frame:  # type: ignore[no-untyped-def]
    return Frame(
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
