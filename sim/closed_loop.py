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
    logs = {k: np.zeros(shape + (w,)) for k, w in
            (("y", ny), ("r", n_loops), ("d", nd), ("u", n_loops), ("up", n_loops), ("ui", n_loops),
             ("ud", n_loops), ("un", n_loops))}
    on_log = np.zeros(shape, dtype=bool)
    y = plant.outputs
    for k in range(n_steps):
        t = t0 + k * dt
        r = scenario.setpoints(t)
        r_next = scenario.setpoints(t + dt)
        d = scenario.disturbances(t)
        out = controller.update(Frame(y=y[:n_loops], r=r, r_next=r_next, d=d, y_good=good, r_good=good))
        t_log[k] = t
        for name, value in (("y", y), ("r", r), ("d", d), ("u", out.u), ("up", out.up),
                            ("ui", out.ui), ("ud", out.ud), ("un", out.un)):
            logs[name][k] = value
        on_log[k] = out.network_on
        y = plant.step(np.concatenate([out.u, d]))
    return Trajectory(t=t_log, network_on=on_log, **logs)
