"""A fast closed loop without scheduler or drivers: plant -> controller -> plant.

Used for training (hundreds of 900-minute cycles), benchmarks and tests of control
quality, where the asyncio scheduler and the driver layer would only add overhead.
The loop is the same one the runtime runs: read y(k), r(k), d(k) at the start of the
sample, compute u(k), hold u(k) and d(k) over the sample. ISE is the sum of e(k)^2
times the period in minutes (the process-control convention: mol%^2 min).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from edge.controller import ControllerOutput, Frame, MultiLoopController
from sim.plant import FOPDTMatrix
from sim.scenarios import Scenario


class LoopController(Protocol):
    def update(self, frame: Frame) -> ControllerOutput: ...


@dataclass
class Trajectory:
    """Sampled signals of one closed-loop run (rows are samples k = 0..n-1)."""

    t: np.ndarray
    y: np.ndarray
    r: np.ndarray
    d: np.ndarray
    u: np.ndarray
    up: np.ndarray
    ui: np.ndarray
    ud: np.ndarray
    un: np.ndarray
    network_on: np.ndarray

    @property
    def ise(self) -> np.ndarray:
        """ISE per output, e in output units, time in minutes."""
        dt_min = (self.t[1] - self.t[0]) / 60.0 if len(self.t) > 1 else 0.0
        return ((self.r - self.y) ** 2).sum(axis=0) * dt_min


def simulate(
    plant: FOPDTMatrix,
    controller: LoopController | MultiLoopController,
    scenario: Scenario,
    n_steps: int,
    *,
    t0: float = 0.0,
) -> Trajectory:
    """Run ``n_steps`` samples of period ``plant.dt``; the scenario is read at t0 + k dt.

    The plant is not reset, so consecutive calls continue one run (training cycles).
    Inputs to the plant are the controller's outputs followed by the disturbances.
    """
    dt = plant.dt
    n_loops = len(scenario.setpoint_names)
    ny = plant.n_outputs
    nd = len(scenario.disturbance_names)
    good = np.ones(n_loops, dtype=bool)
    shape = (n_steps,)
    t_log = np.zeros(shape)
    logs = {
        k: np.zeros(shape + (w,))
        for k, w in (
            ("y", ny),
            ("r", n_loops),
            ("d", nd),
            ("u", n_loops),
            ("up", n_loops),
            ("ui", n_loops),
            ("ud", n_loops),
            ("un", n_loops),
        )
    }
    on_log = np.zeros(shape, dtype=bool)
    times = t0 + dt * np.arange(n_steps + 1)
    r_all, d_all = scenario.table(times)  # the scenario read once, not per sample
    t_log[:] = times[:n_steps]
    logs["r"][:] = r_all[:n_steps]
    logs["d"][:] = d_all[:n_steps]
    y_log, u_log, up_log, ui_log, ud_log, un_log = (logs[k] for k in ("y", "u", "up", "ui", "ud", "un"))
    inputs = np.zeros(plant.n_inputs)
    y = plant.outputs
    for k in range(n_steps):
        d = d_all[k]
        out = controller.update(Frame(y=y[:n_loops], r=r_all[k], r_next=r_all[k + 1], d=d, y_good=good, r_good=good))
        y_log[k] = y
        u_log[k] = out.u
        up_log[k] = out.up
        ui_log[k] = out.ui
        ud_log[k] = out.ud
        un_log[k] = out.un
        on_log[k] = out.network_on
        inputs[:n_loops] = out.u
        inputs[n_loops:] = d
        y = plant.step(inputs)
    return Trajectory(t=t_log, network_on=on_log, **logs)
